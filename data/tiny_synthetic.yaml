# A tiny synthetic scene for smoke tests and demos: python -m lsq_calib --config data/tiny_synthetic.yaml
# (3 frames at quarter resolution; the calibration is cut to one round of one level so that a whole
# run with its pictures takes seconds: it shows the tool working, not its accuracy)
synthetic:
  n_frames: 3
  image_scale: 0.25
  supersample: 1
  lidar_azimuth_step_deg: 0.6
calibration:
  schedule:
    pyramid_scales: [1.0]    # at 0.5 too few textured Gaussians are seen twice (DegenerateError)
    max_rounds: 1
    geometry_iterations: 1
    image_iterations: 5
    max_frames: 3
  image:
    min_views: 2
  map:
    voxel_size_m: 0.3
