# A tiny synthetic scene for smoke tests and demos: python -m lsq_calib --config data/tiny_synthetic.yaml
synthetic:
  n_frames: 3
  image_scale: 0.25
  supersample: 1
  lidar_azimuth_step_deg: 0.6
proxy:
  voxel_size: 0.3
