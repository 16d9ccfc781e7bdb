cam0:
  cam_overlaps: []
  camera_model: omni
  distortion_coeffs: [-0.2, 0.05, 0.0, 0.0]
  distortion_model: radtan
  intrinsics: [1.7, 620.0, 619.0, 376.0, 240.0]
  resolution: [752, 480]
  rostopic: /cam0/image_raw
