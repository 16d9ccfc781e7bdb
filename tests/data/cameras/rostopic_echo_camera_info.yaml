header: 
  seq: 1021
  stamp: 
    secs: 1765878751
    nsecs: 402168064
  frame_id: "camera_color_optical_frame"
height: 480
width: 640
distortion_model: "plumb_bob"
D: [0.102, -0.211, 0.0011, -0.0007, 0.0]
K: [615.2, 0.0, 318.7, 0.0, 615.9, 241.3, 0.0, 0.0, 1.0]
R: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
P: [615.2, 0.0, 318.7, 0.0, 0.0, 615.9, 241.3, 0.0, 0.0, 0.0, 1.0, 0.0]
binning_x: 0
binning_y: 0
roi: 
  x_offset: 0
  y_offset: 0
  height: 0
  width: 0
  do_rectify: False
---
