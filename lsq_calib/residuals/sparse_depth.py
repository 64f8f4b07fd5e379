"""Sparse depth anchoring: the frame's own LiDAR scan against the proxy's rendered inverse depth.

For frame t the proxy is rendered from the virtual camera at the LiDAR origin with the camera
orientation, ``T_cam_world_virtual[t] = [R_cam_lidar | 0] @ inv(T_world_lidar[t])`` (paper,
LiDAR depth anchoring: the uncertain translation stays out of the depth supervision), at the
pixels where the scan projects through the same virtual camera
(:func:`lsq_calib.sampling.lidar_inverse_depth_samples`)::

    r_p = inv_depth_rendered(p) - 1 / z_lidar(p)        (1/m)

The rendered inverse depth is the renderer's unnormalised ``sum_i w_i / z_i`` (see
:class:`~lsq_calib.residuals.base.VirtualInverseDepthResidual` for why). Jacobians: the geometry
blocks from the renderer's sparse Jacobian, and ``T_cam_lidar`` whose translation columns are
exactly zero (a left perturbation ``[rho, phi]`` moves the virtual camera by ``exp([0, phi])``).
"""
from __future__ import annotations

from .base import VirtualInverseDepthResidual


class SparseDepthResidual(VirtualInverseDepthResidual):
    """Rendered minus LiDAR inverse depth at the scan's pixels, from the virtual camera.

    Parameters
    ----------
    template : GaussianProxy (blocks not in ``values`` are taken from it).
    camera : undistorted camera of the samples' resolution.
    T_world_lidar : (N, 4, 4) LiDAR poses.
    samples : per frame, pixels (P, 2) and targets (P,) = LiDAR inverse depth of the frame's own
        scan seen from the virtual camera, 1/m.
    render_config : renderer settings.

    ``parameter_names = ("T_cam_lidar", "means", "log_scales", "rotations", "opacities")``.
    """
