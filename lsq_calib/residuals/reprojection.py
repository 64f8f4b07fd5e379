"""Cross-view reprojection consistency: a pixel warped by the rendered depth into another frame.

For a pixel ``p`` of frame t (target ``I_t(p)``) and a frame ``t + s``::

    D(p)   = depth(p) / alpha(p)                     rendered at T_cam_world[t] = T_cam_lidar @ inv(T_world_lidar[t])
    p_t    = D(p) * [x, y, 1]                         back-projection, (x, y) = K^-1 (u, v, 1)
    q      = T_cam[t+s]_cam[t] @ p_t,   T_cam[t+s]_cam[t] = T_cam_lidar @ T_lidar[t+s]_lidar[t] @ inv(T_cam_lidar)
                                                      T_lidar[t+s]_lidar[t] = inv(T_world_lidar[t+s]) @ T_world_lidar[t]
    p'     = pi(K q)
    r      = I_{t+s}(p') - I_t(p)                     bilinear sample, one row per channel

Samples whose rendered alpha is below ``alpha_threshold``, whose warped point is not in front of
the camera (``z <= render_config.near``) or whose ``p'`` leaves ``[0, W-1] x [0, H-1]`` get
``r = 0`` and zero Jacobian rows; :attr:`ReprojectionResidual.mask` records the valid rows of the
last evaluation (the residual count never changes, as the solver requires).

Jacobians (left perturbation ``xi = [rho, phi]`` of ``T_cam_lidar``, ``M = T_cam[t+s]_cam[t]``)::

    dq/dxi = [I, -[q]x] - R_M [I, -[p_t]x]  +  R_M [x, y, 1]^T dD/dxi      (warp + rendered depth)
    dD/dtheta = (d depth/dtheta - D d alpha/dtheta) / alpha                 (pose and geometry blocks)
    dr/d. = grad I_{t+s}(p') @ dpi/dq @ dq/d.

``grad I`` comes from precomputed central-difference gradient images, bilinearly interpolated
(``gradient="central"``, smooth and the usual choice for direct alignment), or is the exact
derivative of the bilinear interpolant (``gradient="bilinear"``, piecewise constant).
"""
from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from collections.abc import Set as AbstractSet
from typing import Literal

import numpy as np
import scipy.sparse as sp

from ..camera import Camera
from ..errors import ConfigError
from ..geometry import se3_inverse, skew
from ..proxy import GaussianProxy
from ..render import RenderConfig, render
from ..sampling import image_gradients, sample_image_with_gradient
from .base import (
    ALPHA_THRESHOLD,
    EXTRINSIC,
    GEOMETRY_BLOCKS,
    FrameSamples,
    RenderedResidual,
    repeat_rows,
    split_param_jacobian,
    stack_jacobians,
)

log = logging.getLogger(__name__)


def _depth_over_alpha_jacobian(J_depth: sp.csr_matrix, J_alpha: sp.csr_matrix, D: np.ndarray,
                               inv_alpha: np.ndarray) -> sp.csr_matrix:
    """``diag(inv_alpha) @ (J_depth - diag(D) @ J_alpha)`` (P, n)."""
    J_depth, J_alpha = sp.csr_matrix(J_depth), sp.csr_matrix(J_alpha)
    counts = np.diff(J_depth.indptr)
    if np.array_equal(J_depth.indptr, J_alpha.indptr) and np.array_equal(J_depth.indices, J_alpha.indices):
        # the renderer writes every output's rows with the same pattern: combine the data directly
        data = (J_depth.data - np.repeat(D, counts) * J_alpha.data) * np.repeat(inv_alpha, counts)
        return sp.csr_matrix((data, J_depth.indices, J_depth.indptr), shape=J_depth.shape)
    return sp.csr_matrix(sp.diags_array(inv_alpha) @ (J_depth - sp.diags_array(D) @ J_alpha))


class ReprojectionResidual(RenderedResidual):
    """Intensity of the warped pixel in frame t+s minus the pixel's intensity in frame t.

    Parameters
    ----------
    template : GaussianProxy.
    camera : undistorted camera of the images' resolution (pyramid level).
    T_world_lidar : (N, 4, 4) LiDAR poses.
    pairs : ``(samples, target_frame)``: samples of frame t with targets ``I_t(p)`` (P, C) (or (P,)
        for C = 1) and the frame ``t + s`` whose image is sampled.
    images : frame -> (H, W, C) or (H, W) float image in [0, 1] (pre-smoothed, at the camera's
        resolution); must hold every target frame.
    render_config : renderer settings.
    alpha_threshold : samples with rendered alpha below this are invalid.
    gradient : ``"central"`` (precomputed central differences) or ``"bilinear"`` (exact derivative of
        the interpolant), see the module docstring.

    ``parameter_names = ("T_cam_lidar", "means", "log_scales", "rotations", "opacities")``.

    Attributes
    ----------
    mask : (m,) bool, valid residual rows of the last :meth:`evaluate` (``None`` before).
    """

    parameter_names = (EXTRINSIC,) + GEOMETRY_BLOCKS

    def __init__(self, template: GaussianProxy, camera: Camera, T_world_lidar: np.ndarray,
                 pairs: Sequence[tuple[FrameSamples, int]], images: Mapping[int, np.ndarray],
                 render_config: RenderConfig = RenderConfig(), alpha_threshold: float = ALPHA_THRESHOLD,
                 gradient: Literal["central", "bilinear"] = "central") -> None:
        pairs = [(s, int(t)) for s, t in pairs]
        if gradient not in ("central", "bilinear"):
            raise ConfigError(f"gradient must be 'central' or 'bilinear', got {gradient!r}")
        if not 0 <= alpha_threshold < 1:
            raise ConfigError(f"alpha_threshold must be in [0, 1), got {alpha_threshold}")
        target_frames = sorted({t for _, t in pairs})
        missing = [t for t in target_frames if t not in images]
        if missing:
            raise ConfigError(f"reprojection target frames {missing} have no image")
        self.images: dict[int, np.ndarray] = {}
        for t in target_frames:
            img = np.asarray(images[t], dtype=np.float32)
            img = img[:, :, None] if img.ndim == 2 else img
            if img.ndim != 3 or img.shape[:2] != camera.shape:
                raise ConfigError(f"image of frame {t} has shape {img.shape}, the camera is {camera.shape}")
            self.images[t] = img
        channels = {img.shape[2] for img in self.images.values()}
        if len(channels) != 1:
            raise ConfigError(f"reprojection images differ in channel count: {sorted(channels)}")
        C = channels.pop() if channels else 1
        super().__init__(template, camera, T_world_lidar, [s for s, _ in pairs], render_config, rows_per_sample=C)
        for s, t in pairs:
            if not 0 <= t < len(self.T_world_lidar):
                raise ConfigError(f"reprojection target frame {t} outside the {len(self.T_world_lidar)} poses")
            if s.target.reshape(s.n, -1).shape[1] != C:
                raise ConfigError(f"frame {s.frame}: targets have shape {s.target.shape}, images have {C} channels")
        self.target_frames = [t for _, t in pairs]
        self.alpha_threshold = float(alpha_threshold)
        self.gradient = gradient
        self._grads = {t: image_gradients(img) for t, img in self.images.items()} if gradient == "central" else {}
        self._targets = [s.target.reshape(s.n, C) for s in self.samples]
        self._rays = [np.column_stack([camera.undistort_normalized(s.pixels), np.ones(s.n)]) for s in self.samples]
        self.mask: np.ndarray | None = None

    def evaluate(self, values: Mapping[str, np.ndarray], want_jacobians: bool,
                 active: AbstractSet[str]) -> tuple[np.ndarray, dict[str, object]]:
        """Residuals (m,) ``I_{t+s}(p') - I_t(p)`` (rows ``p * C + c`` per pair) and Jacobians for ``active``."""
        proxy = self._proxy(values)
        T_cam_lidar = self._extrinsic(values)
        T_lidar_cam = se3_inverse(T_cam_lidar)
        blocks = self._render_blocks(active) if want_jacobians else ()
        want = bool(blocks)
        geo = [b for b in GEOMETRY_BLOCKS if b in blocks]
        cam = self.camera
        rs, masks, parts = [], [], []
        for s, t_target, target, ray in zip(self.samples, self.target_frames, self._targets, self._rays):
            t = s.frame
            out = render(proxy, cam, T_cam_lidar @ self.T_lidar_world[t], s.pixels, None, want, self.render_config,
                         blocks, ("depth", "alpha"))
            ok = (out.alpha >= self.alpha_threshold) & (out.alpha > 0)
            inv_alpha = np.where(ok, 1.0 / np.where(ok, out.alpha, 1.0), 0.0)
            D = np.where(ok, out.depth * inv_alpha, 1.0)  # 1 m keeps invalid rows finite; they are masked
            p_t = D[:, None] * ray
            T_M = T_cam_lidar @ self.T_lidar_world[t_target] @ self.T_world_lidar[t] @ T_lidar_cam
            R_M = T_M[:3, :3]
            q = p_t @ R_M.T + T_M[:3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv, z, J_pi = cam.project(q, with_jacobian=True)
            valid = (ok & (z > self.render_config.near) & np.all(np.isfinite(uv), axis=1)
                     & (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1))
            uv = np.where(valid[:, None], uv, 0.0)
            gu, gv = self._grads.get(t_target, (None, None))
            vals, grad = sample_image_with_gradient(self.images[t_target], uv, gu, gv)  # (P, C), (P, C, 2)
            rs.append(np.where(valid[:, None], vals - target, 0.0).ravel())
            masks.append(np.repeat(valid, self.rows_per_sample))
            if not want:
                continue
            J_pi = np.where(valid[:, None, None], J_pi, 0.0)
            g_q = np.einsum("pck,pkj->pcj", grad, J_pi)  # dr/dq (P, C, 3)
            s_D = np.einsum("pcj,pj->pc", g_q, ray @ R_M.T)  # dr/dD (P, C)
            J: dict[str, object] = {}
            if "pose" in blocks:
                dq_dxi = np.zeros((s.n, 3, 6))
                dq_dxi[:, :, :3] = np.eye(3) - R_M
                dq_dxi[:, :, 3:] = -skew(q) + R_M @ skew(p_t)
                dD_dxi = (out.pose_jacobians["depth"] - D[:, None] * out.pose_jacobians["alpha"]) * inv_alpha[:, None]
                J_ext = np.einsum("pcj,pjk->pck", g_q, dq_dxi) + s_D[:, :, None] * dD_dxi[:, None, :]
                J[EXTRINSIC] = J_ext.reshape(-1, 6)
            if geo:
                J_D = _depth_over_alpha_jacobian(out.param_jacobians["depth"], out.param_jacobians["alpha"], D,
                                                 inv_alpha)
                J_r = repeat_rows(J_D, s_D)
                J_r.eliminate_zeros()
                J.update(split_param_jacobian(J_r, self.slices, geo))
            parts.append(J)
        self.mask = np.concatenate(masks)
        log.debug("reprojection: %d of %d rows valid", int(self.mask.sum()), self.mask.size)
        names = ([EXTRINSIC] if "pose" in blocks else []) + geo
        return np.concatenate(rs), (stack_jacobians(parts, names) if want else {})
