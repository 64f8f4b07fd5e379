# intrinsics.yaml of the generic folder format (see lsq_calib/datasets/folder.py)
# KITTI cam2, rectified (no distortion); pixels, origin at the centre of the top-left pixel
width: 1242
height: 375
fx: 721.5377
fy: 721.5377
cx: 609.5593
cy: 172.854
distortion: [0.0, 0.0, 0.0, 0.0, 0.0]   # k1, k2, p1, p2, k3 (OpenCV order)
