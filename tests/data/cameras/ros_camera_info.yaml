image_width: 640
image_height: 480
camera_name: narrow_stereo
camera_matrix:
  rows: 3
  cols: 3
  data: [615.2, 0.0, 318.7, 0.0, 615.9, 241.3, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.102, -0.211, 0.0011, -0.0007, 0.0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
projection_matrix:
  rows: 3
  cols: 4
  data: [620.1, 0.0, 318.1, 0.0, 0.0, 621.0, 240.9, 0.0, 0.0, 0.0, 1.0, 0.0]
