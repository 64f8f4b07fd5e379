"""Slow, obviously-correct reference splat renderer (test oracle only, never used by the package).

Plain Python loops over pixels and Gaussians, its own numpy EWA projection (not the casadi
kernel), and the same conventions as :func:`lsq_calib.render.render`: a pixel pairs with a
Gaussian iff ``d^T conic d <= min(footprint_sigma^2, 2 ln(o / alpha_min))``; pairs composited front
to back by the depth of the mean; ``a = min(o G, alpha_max)``; stop after the pair that brings the
transmittance below ``transmittance_min``; unnormalised depth sums.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation


def ewa_project(mean_world, log_scale, rotation, T_cam_world, fx, fy, cx, cy, dilation):
    """One Gaussian: ``(u, v, depth, conic (3,), cov2d (3,))`` by the textbook EWA formula."""
    R_cw, t_cw = T_cam_world[:3, :3], T_cam_world[:3, 3]
    X, Y, Z = R_cw @ mean_world + t_cw
    R_g = Rotation.from_rotvec(rotation).as_matrix()
    Sigma_world = R_g @ np.diag(np.exp(2.0 * np.asarray(log_scale))) @ R_g.T
    Sigma_cam = R_cw @ Sigma_world @ R_cw.T
    J = np.array([[fx / Z, 0.0, -fx * X / Z**2], [0.0, fy / Z, -fy * Y / Z**2]])
    S = J @ Sigma_cam @ J.T + dilation * np.eye(2)
    conic = np.linalg.inv(S)
    return fx * X / Z + cx, fy * Y / Z + cy, Z, np.array([conic[0, 0], conic[0, 1], conic[1, 1]]), \
        np.array([S[0, 0], S[0, 1], S[1, 1]])


def reference_render(proxy, camera, T_cam_world, pixels=None, frame_index=None, config=None):
    """Returns a dict with ``color`` (P, C), ``depth``, ``inv_depth``, ``alpha`` (P,)."""
    from lsq_calib.render import RenderConfig

    config = config or RenderConfig()
    T_cam_world = np.asarray(T_cam_world, dtype=float)
    if pixels is None:
        pixels = camera.pixel_grid()
    pixels = np.asarray(pixels, dtype=float)
    gauss = []
    for g in range(proxy.n_gaussians):
        z = (T_cam_world[:3, :3] @ proxy.means[g] + T_cam_world[:3, 3])[2]
        if z <= config.near:
            continue
        o = 1.0 / (1.0 + math.exp(-proxy.opacity_logits[g]))
        if o <= config.alpha_min:
            continue
        u, v, d, conic, _ = ewa_project(proxy.means[g], proxy.log_scales[g], proxy.rotations[g], T_cam_world,
                                        camera.fx, camera.fy, camera.cx, camera.cy, config.dilation)
        r2 = config.footprint_sigma**2
        if config.alpha_min > 0:
            r2 = min(r2, 2.0 * math.log(o / config.alpha_min))
        gauss.append((d, g, u, v, conic, o, r2))
    gauss.sort(key=lambda item: item[0])
    gain, bias = (1.0, 0.0) if frame_index is None else tuple(proxy.exposure[frame_index])
    C = proxy.n_channels
    P = len(pixels)
    color = np.zeros((P, C))
    depth = np.zeros(P)
    inv_depth = np.zeros(P)
    alpha = np.zeros(P)
    for p in range(P):
        x, y = pixels[p]
        T = 1.0
        for d, g, u, v, conic, o, r2 in gauss:
            dx, dy = x - u, y - v
            q = conic[0] * dx * dx + 2.0 * conic[1] * dx * dy + conic[2] * dy * dy
            if q > r2:
                continue
            a = min(o * math.exp(-0.5 * q), config.alpha_max)
            w = T * a
            color[p] += w * proxy.colors[g]
            depth[p] += w * d
            inv_depth[p] += w / d
            T *= 1.0 - a
            if T < config.transmittance_min:
                break
        alpha[p] = 1.0 - T
    return {"color": color * gain + bias, "depth": depth, "inv_depth": inv_depth, "alpha": alpha}
