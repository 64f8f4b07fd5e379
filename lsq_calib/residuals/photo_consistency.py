"""Photometric residual at the proxy's Gaussian centres: one colour per Gaussian, every frame that sees it.

For an observation ``(t, g)``, Gaussian ``g`` with centre ``mu_g`` (world, m) seen unoccluded in
frame t, camera pose ``T_cam_world[t] = T_cam_lidar @ inv(T_world_lidar[t])``::

    p   = T_cam_world[t] @ mu_g                (camera frame, m)
    u   = pi(K p)                              (pixel of the level image)
    r   = I_t(u) - (a_t * c_g + b_t)           (intensity, images in [0, 1])

``c_g`` is the Gaussian's colour (the proxy's ``colors`` block, one channel) and ``(a_t, b_t)`` the
frame's exposure (``exposure`` block). Each Gaussian is observed in several frames, so its colour
is over-determined and the extrinsic is fixed by multi-view photo-consistency: under a wrong
``T_cam_lidar`` a Gaussian's projections land on different scene points in different frames.

Why this form and not the rendered image at pixel samples (:class:`PhotometricResidual`): at
image resolutions a CPU can afford, a 10 cm Gaussian 20 m away covers less than a pixel, so
pixel samples number fewer than the colours they touch and the colours absorb any
misalignment (measured on the synthetic default: the rendered photometric cost with refitted
colours was lower 2 deg off the truth than at it). Here every residual touches one colour, and
the number of observations per colour is chosen (``min_views``).

Visibility comes from the proxy itself: an observation is kept when the Gaussian's camera depth
agrees with the depth rendered at its pixel (relative margin ``depth_margin``, the soft mask's
``tau``). The observation set is fixed while a solve runs (the residual count never changes);
observations whose projection falls behind the camera during the solve get ``r = 0`` and
zero Jacobian rows (:meth:`PhotoConsistencyResidual.in_front`). The observations themselves are
chosen by :func:`lsq_calib.features.select_observations`.

Jacobians (left perturbation ``xi = [rho, phi]`` of ``T_cam_lidar``; ``grad I`` from central
differences, bilinearly interpolated)::

    dr/dxi    = grad I(u) @ dpi/dp @ [I, -[p]x]
    dr/dmu_g  = grad I(u) @ dpi/dp @ R_cam_world[t]    (geometry; only when ``means`` is active)
    dr/dc_g   = -a_t,   dr/da_t = -c_g,   dr/db_t = -1
"""
from __future__ import annotations

import logging
from collections.abc import Mapping
from collections.abc import Set as AbstractSet
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

from ..camera import Camera
from ..errors import ConfigError
from ..features.observations import Observations
from ..geometry import se3_inverse
from ..proxy import GaussianProxy
from ..sampling import image_gradients, sample_image_with_gradient
from .base import EXTRINSIC, proxy_from_values, world_cell_groups

if TYPE_CHECKING:
    from ..solver import Jacobian

log = logging.getLogger(__name__)


class PhotoConsistencyResidual:
    """Image intensity at each observed Gaussian's projected centre minus its exposed colour.

    Parameters
    ----------
    template : GaussianProxy with one colour channel and an exposure per frame.
    camera : undistorted camera of the images' resolution (pyramid level).
    T_world_lidar : (N, 4, 4) LiDAR poses.
    observations : the (frame, Gaussian) pairs (:func:`select_observations`).
    images : frame -> (H, W) float image in [0, 1] (pre-smoothed, at the camera's resolution).
    group_cell_m : edge of the world cells that group correlated observations (:meth:`sample_groups`), m.

    ``parameter_names = ("T_cam_lidar", "means", "colors", "exposure")``.
    """

    parameter_names: tuple[str, ...] = (EXTRINSIC, "means", "colors", "exposure")

    def __init__(self, template: GaussianProxy, camera: Camera, T_world_lidar: np.ndarray,
                 observations: Observations, images: Mapping[int, np.ndarray], group_cell_m: float = 2.0) -> None:
        T_world_lidar = np.asarray(T_world_lidar, dtype=float)
        if T_world_lidar.ndim != 3 or T_world_lidar.shape[1:] != (4, 4):
            raise ConfigError(f"T_world_lidar must be (N, 4, 4), got {T_world_lidar.shape}")
        if template.n_channels != 1:
            raise ConfigError(f"photo-consistency needs a one-channel (grayscale) proxy, got {template.n_channels}")
        if len(observations) == 0:
            raise ConfigError("photo-consistency needs at least one observation")
        if not group_cell_m > 0:
            raise ConfigError(f"group_cell_m must be > 0 m, got {group_cell_m}")
        self.group_cell_m = float(group_cell_m)
        frames = np.unique(observations.frame)
        if frames.min() < 0 or frames.max() >= min(len(T_world_lidar), template.n_frames):
            raise ConfigError(f"observation frames {frames.min()}..{frames.max()} outside the poses/exposures")
        if np.any(observations.gaussian < 0) or np.any(observations.gaussian >= len(template.means)):
            raise ConfigError("observation Gaussian index outside the proxy")
        self.template = template
        self.camera = camera
        self.T_world_lidar = T_world_lidar
        self.T_lidar_world = se3_inverse(T_world_lidar)
        self.obs = observations
        self.images: dict[int, np.ndarray] = {}
        self._grads: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        for t in frames:
            if int(t) not in images:
                raise ConfigError(f"photo-consistency: frame {t} has no image")
            img = np.asarray(images[int(t)], dtype=float)
            if img.shape != camera.shape:
                raise ConfigError(f"image of frame {t} has shape {img.shape}, the camera is {camera.shape}")
            self.images[int(t)] = img
            self._grads[int(t)] = image_gradients(img)
        self._rows_of_frame = {int(t): np.flatnonzero(observations.frame == t) for t in frames}

    @property
    def n_residuals(self) -> int:
        """Number of residual rows K (one per observation)."""
        return len(self.obs)

    def evaluate(self, values: Mapping[str, np.ndarray], want_jacobians: bool,
                 active: AbstractSet[str]) -> tuple[np.ndarray, dict[str, Jacobian]]:
        """Residuals (K,) ``I_t(u) - (a_t c_g + b_t)``, intensity; Jacobians for ``active``."""
        proxy = proxy_from_values(self.template, values)
        T_cam_lidar = np.asarray(values[EXTRINSIC], dtype=float)
        K = len(self.obs)
        g_idx = self.obs.gaussian
        colors = proxy.colors[g_idx, 0]
        gain = proxy.exposure[self.obs.frame, 0]
        bias = proxy.exposure[self.obs.frame, 1]
        r = np.zeros(K)
        valid = np.zeros(K, dtype=bool)
        want = want_jacobians and bool(set(active) & set(self.parameter_names))
        g_p = np.zeros((K, 3))  # dr/dp (camera frame)
        p_all = np.zeros((K, 3))
        R_all = np.zeros((K, 3, 3)) if want and "means" in active else None
        cam = self.camera
        for t, rows in self._rows_of_frame.items():
            T_cw = T_cam_lidar @ self.T_lidar_world[t]
            p = proxy.means[g_idx[rows]] @ T_cw[:3, :3].T + T_cw[:3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv, z, J_pi = cam.project(p, with_jacobian=True)
            # a view that leaves the image during a solve reads the border pixel (zero derivative
            # across it, sample_image_with_gradient) instead of dropping out: the cost stays
            # continuous for the fixed views
            ok = (z > 0.1) & np.all(np.isfinite(uv), axis=1)
            uv = np.where(ok[:, None], uv, 0.0)
            gu, gv = self._grads[t]
            vals, grad = sample_image_with_gradient(self.images[t], uv, gu, gv)
            r[rows] = np.where(ok, vals[:, 0] - (gain[rows] * colors[rows] + bias[rows]), 0.0)
            valid[rows] = ok
            if want:
                J_pi = np.where(ok[:, None, None], J_pi, 0.0)
                g_p[rows] = np.einsum("pk,pkj->pj", grad[:, 0, :], J_pi)
                p_all[rows] = p
                if R_all is not None:
                    R_all[rows] = T_cw[:3, :3]
        if not want:
            return r, {}
        jac: dict[str, Jacobian] = {}
        rows = np.arange(K)
        if EXTRINSIC in active:
            J = np.empty((K, 6))
            J[:, :3] = g_p
            J[:, 3:] = np.cross(p_all, g_p)  # g @ (-[p]x) = (p x g)
            jac[EXTRINSIC] = J
        if "means" in active:
            assert R_all is not None  # allocated above for "means"
            d_mu = np.einsum("pj,pjk->pk", g_p, R_all)
            cols = 3 * g_idx[:, None] + np.arange(3)
            jac["means"] = sp.csr_matrix((d_mu.ravel(), (np.repeat(rows, 3), cols.ravel())),
                                         shape=(K, proxy.means.size))
        if "colors" in active:
            jac["colors"] = sp.csr_matrix((np.where(valid, -gain, 0.0), (rows, g_idx)), shape=(K, proxy.colors.size))
        if "exposure" in active:
            data = np.column_stack([np.where(valid, -colors, 0.0), np.where(valid, -1.0, 0.0)]).ravel()
            cols = (2 * self.obs.frame[:, None] + np.arange(2)).ravel()
            jac["exposure"] = sp.csr_matrix((data, (np.repeat(rows, 2), cols)), shape=(K, proxy.exposure.size))
        return r, jac

    def in_front(self, values: Mapping[str, np.ndarray]) -> np.ndarray:
        """(K,) bool: the observations that :meth:`evaluate` reads (in front of the camera, finite pixel)."""
        proxy = proxy_from_values(self.template, values)
        T_cam_lidar = np.asarray(values[EXTRINSIC], dtype=float)
        ok = np.zeros(len(self.obs), dtype=bool)
        for t, rows in self._rows_of_frame.items():
            T_cw = T_cam_lidar @ self.T_lidar_world[t]
            p = proxy.means[self.obs.gaussian[rows]] @ T_cw[:3, :3].T + T_cw[:3, 3]
            with np.errstate(divide="ignore", invalid="ignore"):
                uv, z = self.camera.project(p)
            ok[rows] = (z > 0.1) & np.all(np.isfinite(uv), axis=1)
        return ok

    def sample_groups(self, tile_px: int) -> np.ndarray:
        """Group id (K,) of every observation: one group per world cell of edge ``group_cell_m``.

        The block contract's grouping of correlated residuals (sandwich covariance). Here the
        correlation is spatial in the world, not in the image: all views of one Gaussian, and of
        its neighbours, share an error through the Gaussian's position and the texture around
        it, so ``tile_px`` is not used.
        """
        return world_cell_groups(self.template.means[self.obs.gaussian], self.group_cell_m)


class ExposureGaugeResidual:
    """Holds one frame's exposure at ``(gain 1, bias 0)``: removes the colour/exposure gauge freedom.

    Without it ``a_t c_g + b_t`` is unchanged by ``c -> s c + o`` with every exposure adjusted, and
    the appearance block of the normal equations is singular. Residuals (2,) ``[a_ref - 1, b_ref]``.
    """

    parameter_names: tuple[str, ...] = ("exposure",)

    def __init__(self, template: GaussianProxy, frame: int) -> None:
        if not 0 <= frame < template.n_frames:
            raise ConfigError(f"gauge frame {frame} outside the proxy's {template.n_frames} exposures")
        self.frame = int(frame)
        self.n_exposure = template.exposure.size

    def evaluate(self, values: Mapping[str, np.ndarray], want_jacobians: bool,
                 active: AbstractSet[str]) -> tuple[np.ndarray, dict[str, Jacobian]]:
        e = np.asarray(values["exposure"], dtype=float).reshape(-1, 2)[self.frame]
        r = np.array([e[0] - 1.0, e[1]])
        if not (want_jacobians and "exposure" in active):
            return r, {}
        J = sp.csr_matrix((np.ones(2), ([0, 1], [2 * self.frame, 2 * self.frame + 1])), shape=(2, self.n_exposure))
        return r, {"exposure": J}

    def sample_groups(self, tile_px: int) -> np.ndarray:
        return np.zeros(2, dtype=np.int64)


def fitted_colors(block: PhotoConsistencyResidual, values: Mapping[str, np.ndarray]) -> np.ndarray:
    """The ``colors`` block with each observed Gaussian's colour at its least-squares value.

    For fixed extrinsic and exposures, ``c_g = mean_t (I_t(u) - b_t) / a_t`` over the Gaussian's
    observations inside the image (the colours' conditional optimum; others keep their value).
    Starting a solve there removes the stale colours of newly selected Gaussians.
    """
    colors = np.array(values["colors"], dtype=float).reshape(-1)
    exposure = np.asarray(values["exposure"], dtype=float).reshape(-1, 2)
    zero = dict(values)
    zero["colors"] = np.zeros_like(colors)
    zero["exposure"] = np.tile([1.0, 0.0], (len(exposure), 1)).ravel()
    intensity, _ = block.evaluate(zero, False, frozenset())  # I_t(u), 0 behind the camera
    ok = block.in_front(values)
    gain = exposure[block.obs.frame, 0]
    target = (intensity - exposure[block.obs.frame, 1]) / np.where(gain != 0, gain, 1.0)
    g = block.obs.gaussian[ok]
    sums = np.bincount(g, weights=target[ok], minlength=colors.size)
    counts = np.bincount(g, minlength=colors.size)
    seen = counts > 0
    colors[seen] = sums[seen] / counts[seen]
    return colors
