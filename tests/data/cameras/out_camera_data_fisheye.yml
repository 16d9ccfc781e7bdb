%YAML:1.0
---
calibration_time: "Wed 16 Dec 2026 09:20:02 UTC"
nr_of_frames: 30
image_width: 1280
image_height: 800
board_width: 9
board_height: 6
square_size: 25.
# flags:  +fix_skew +recompute_extrinsic
flags: 10
fisheye_model: 1
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 4.6121578604562195e+02, 0., 6.4042031416432427e+02, 0.,
       4.6089962740398932e+02, 3.9885215328716862e+02, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 4
   cols: 1
   dt: d
   data: [ -1.4219428384745125e-02, 2.9218093563236513e-02,
       -2.4614201364434003e-02, 5.8016316271669197e-03 ]
avg_reprojection_error: 2.1742350985121117e-01
