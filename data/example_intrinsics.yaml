# intrinsics.yaml of the generic folder format (see lsq_calib/datasets/folder.py)
# KITTI cam2, rectified (no distortion); pixels, origin at the centre of the top-left pixel
width: 1242
height: 375
fx: 721.5377
fy: 721.5377
cx: 609.5593
cy: 172.854
distortion: [0.0, 0.0, 0.0, 0.0, 0.0]   # k1, k2, p1, p2, k3 (OpenCV order)
# a lens with distortion: the images are undistorted to a pinhole as they are read
# distortion_model: plumb_bob   # or rational_polynomial (8 coefficients), equidistant (fisheye k1..k4)
# undistorted_fov_deg: 120      # widest horizontal field of view of the undistorted pinhole
