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
observations whose projection leaves the image during the solve get ``r = 0`` and zero
Jacobian rows (:attr:`PhotoConsistencyResidual.mask`).

Jacobians (left perturbation ``xi = [rho, phi]`` of ``T_cam_lidar``; ``grad I`` from central
differences, bilinearly interpolated)::

    dr/dxi    = grad I(u) @ dpi/dp @ [I, -[p]x]
    dr/dmu_g  = grad I(u) @ dpi/dp @ R_cam_world[t]    (geometry; only when ``means`` is active)
    dr/dc_g   = -a_t,   dr/da_t = -c_g,   dr/db_t = -1
"""
from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse as sp

from ..camera import Camera
from ..errors import ConfigError
from ..geometry import se3_inverse, so3_exp
from ..proxy import GaussianProxy
from ..render import RenderConfig, render
from ..sampling import image_gradients, sample_image, sample_image_with_gradient
from .base import ALPHA_THRESHOLD, EXTRINSIC, proxy_from_values, world_cell_groups

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Observations:
    """Which Gaussian is seen in which frame: parallel arrays of length K.

    Attributes
    ----------
    frame : (K,) frame index (into ``T_world_lidar`` and the exposures).
    gaussian : (K,) Gaussian index.
    pixel : (K, 2) pixel of the Gaussian's centre when selected (for image-tile groups).
    """

    frame: np.ndarray
    gaussian: np.ndarray
    pixel: np.ndarray

    def __len__(self) -> int:
        return len(self.frame)

    @property
    def n_gaussians(self) -> int:
        """Number of distinct Gaussians observed."""
        return len(np.unique(self.gaussian))


def select_observations(
    proxy: GaussianProxy,
    camera: Camera,
    T_cam_world: Mapping[int, np.ndarray],
    images: Mapping[int, np.ndarray],
    max_gaussians: int,
    rng: np.random.Generator,
    min_views: int = 3,
    min_gradient: float = 0.02,
    depth_margin: float = 0.05,
    border_px: float = 3.0,
    min_depth: float = 1.0,
    render_config: RenderConfig = RenderConfig(),
    priority: np.ndarray | None = None,
    edge_window_px: int = 5,
    max_depth_ratio: float = 0.0,
) -> Observations:
    """Gaussians seen unoccluded in at least ``min_views`` frames, drawn with weight ``|grad I|``.

    Parameters
    ----------
    proxy : the current proxy (its rendered depth decides visibility).
    camera : camera of the level images.
    T_cam_world : frame -> (4, 4) camera pose under the current extrinsic.
    images : frame -> (H, W) level image in [0, 1] (same frames as ``T_cam_world``).
    max_gaussians : most Gaussians kept.
    rng : random generator of the weighted draw.
    min_views : frames a Gaussian must be seen in.
    min_gradient : largest image gradient over its views a Gaussian needs, intensity per pixel
        (flat regions carry no alignment signal).
    depth_margin : relative depth agreement with the rendered depth that counts as visible.
    border_px : projections closer than this to the image border are not used, pixels.
    min_depth : Gaussians closer than this to the camera are not used, m.
    edge_window_px : a view is used only when the rendered depth over this window around the
        projection stays within ``depth_margin`` (no depth discontinuity, no sky): at an occluding
        contour the image mixes foreground and background differently in each frame, which
        biases the extrinsic (0 disables the test).
    max_depth_ratio : a view is used only when the Gaussian's depth in it is at most this times
        its depth in its nearest view (0 disables the test). The image integrates the scene over
        a pixel footprint that grows with depth (and with depth squared along a ground plane
        seen at a grazing angle), so at a texture edge a far view reads a blurred value where a
        near one reads the sharp one: the views disagree at the truth, and a forward-moving rig
        turns that into a bias along its optical axis.
    priority : (G,) uniform numbers in (0, 1], one per Gaussian, of the weighted draw (keys
        ``log(priority) / gradient``); pass the same array every round so that the selection
        changes only where visibility or gradients do. Drawn from ``rng`` when ``None``.

    Returns
    -------
    Observations, sorted by Gaussian then frame.
    """
    if max_depth_ratio != 0 and not max_depth_ratio >= 1:
        raise ConfigError(f"max_depth_ratio must be 0 (off) or >= 1, got {max_depth_ratio}")
    n = len(proxy.means)
    frames = sorted(T_cam_world)
    visible = np.zeros((len(frames), n), dtype=bool)
    pixels = np.zeros((len(frames), n, 2))
    grad_max = np.zeros(n)
    # per-view depth and gradient, kept only for the depth-ratio test
    depths = np.full((len(frames), n), np.inf) if max_depth_ratio > 0 else None
    grads = np.zeros((len(frames), n)) if max_depth_ratio > 0 else None
    for k, t in enumerate(frames):
        T = np.asarray(T_cam_world[t], dtype=float)
        out = render(proxy, camera, T, None, None, False, render_config)
        alpha = out.alpha.reshape(camera.height, camera.width)
        depth = np.where(alpha > ALPHA_THRESHOLD, out.depth.reshape(alpha.shape) / np.maximum(alpha, 1e-12), 0.0)
        p = proxy.means @ T[:3, :3].T + T[:3, 3]
        front = p[:, 2] > min_depth
        uv = np.zeros((n, 2))
        uv[front], _ = camera.project(p[front])
        ok = front & camera.in_image(uv, margin=border_px)
        idx = np.flatnonzero(ok)
        d = sample_image(depth, uv[idx])
        seen = (d > 0) & (np.abs(d - p[idx, 2]) <= depth_margin * p[idx, 2])
        if edge_window_px > 1:
            kernel = np.ones((edge_window_px, edge_window_px), np.uint8)
            far = np.where(depth > 0, depth, np.inf).astype(np.float32)
            d_max = cv2.dilate(np.where(depth > 0, depth, 1e6).astype(np.float32), kernel)
            d_min = cv2.erode(far, kernel)
            ui = np.clip(np.rint(uv[idx, 0]).astype(np.int64), 0, camera.width - 1)
            vi = np.clip(np.rint(uv[idx, 1]).astype(np.int64), 0, camera.height - 1)
            seen &= (d_max[vi, ui] - d_min[vi, ui]) <= depth_margin * p[idx, 2]
        idx = idx[seen]
        visible[k, idx] = True
        pixels[k, idx] = uv[idx]
        g_u, g_v = image_gradients(np.asarray(images[t], dtype=float))
        g = np.hypot(sample_image(g_u, uv[idx]), sample_image(g_v, uv[idx]))
        grad_max[idx] = np.maximum(grad_max[idx], g)
        if depths is not None:
            depths[k, idx] = p[idx, 2]
            grads[k, idx] = g
    if depths is not None:
        visible &= depths <= max_depth_ratio * depths.min(axis=0)[None, :]
        grad_max = np.where(visible, grads, 0.0).max(axis=0)  # over the views kept
    views = visible.sum(axis=0)
    eligible = np.flatnonzero((views >= min_views) & (grad_max >= min_gradient))
    if len(eligible) > max_gaussians:
        u = rng.uniform(size=len(eligible)) if priority is None else np.asarray(priority)[eligible]
        keys = np.log(np.maximum(u, 1e-300)) / grad_max[eligible]
        eligible = np.sort(eligible[np.argpartition(-keys, max_gaussians - 1)[:max_gaussians]])
    k_idx, g_idx = np.nonzero(visible[:, eligible])
    order = np.lexsort((k_idx, g_idx))
    k_idx, g_idx = k_idx[order], eligible[g_idx[order]]
    frame_ids = np.asarray(frames, dtype=np.int64)[k_idx]
    return Observations(frame_ids, g_idx.astype(np.int64), pixels[k_idx, g_idx])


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

    Attributes
    ----------
    mask : (K,) bool, observations inside the image at the last :meth:`evaluate` (``None`` before).
    """

    parameter_names = (EXTRINSIC, "means", "colors", "exposure")

    def __init__(self, template: GaussianProxy, camera: Camera, T_world_lidar: np.ndarray,
                 observations: Observations, images: Mapping[int, np.ndarray], group_cell_m: float = 2.0) -> None:
        T_world_lidar = np.asarray(T_world_lidar, dtype=float)
        if T_world_lidar.ndim != 3 or T_world_lidar.shape[1:] != (4, 4):
            raise ConfigError(f"T_world_lidar must be (N, 4, 4), got {T_world_lidar.shape}")
        if template.n_channels != 1:
            raise ConfigError(f"photo-consistency needs a one-channel (grayscale) proxy, got {template.n_channels}")
        if camera.has_distortion:
            raise ConfigError("residual blocks need an undistorted camera")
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
        self.mask: np.ndarray | None = None

    @property
    def n_residuals(self) -> int:
        """Number of residual rows K (one per observation)."""
        return len(self.obs)

    def evaluate(self, values: Mapping[str, np.ndarray], want_jacobians: bool,
                 active: AbstractSet[str]) -> tuple[np.ndarray, dict[str, object]]:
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
        self.mask = valid
        if not want:
            return r, {}
        jac: dict[str, object] = {}
        rows = np.arange(K)
        if EXTRINSIC in active:
            J = np.empty((K, 6))
            J[:, :3] = g_p
            J[:, 3:] = np.cross(p_all, g_p)  # g @ (-[p]x) = (p x g)
            jac[EXTRINSIC] = J
        if "means" in active:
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

    def extrinsic_information(self, values: Mapping[str, np.ndarray], row_weights: np.ndarray,
                              min_views: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """(6, 6) information of this block on ``T_cam_lidar``, per-Gaussian nuisances eliminated:
        ``(H_image, H_geometric)``.

        ``H_image``: each Gaussian's colour eliminated (a Schur complement per Gaussian, exposures
        held fixed). ``H_geometric``: its centre may also slide within its disc plane (the two
        largest axes), the texture sliding along the surface. Under an extrinsic change whose
        effect on every view of a surface point is one common slide along that surface (camera
        translation parallel to a plane, on a drive without rotation), a consistent texture
        explains every view again, so what ``H_geometric`` keeps is the part the scene geometry
        and motion provide; the rest comes from how the views' images disagree (for instance in
        sharpness). The slide takes two more degrees of freedom: a Gaussian seen in three views
        has none left in ``H_geometric``.

        Parameters
        ----------
        values : block values at the linearisation point.
        row_weights : (K,) weight of each residual's square in the information (``w^2 psi'``).
        min_views : only Gaussians with at least this many observations inside the image count,
            in both matrices (4 compares them over Gaussians that keep a degree of freedom).
        """
        r, jac = self.evaluate(values, True, {EXTRINSIC, "means", "colors"})
        K = len(r)
        w = np.asarray(row_weights, dtype=float).ravel()
        if w.size != K:
            raise ConfigError(f"row_weights has {w.size} entries, expected {K}")
        views = np.bincount(self.obs.gaussian, weights=self.mask.astype(float))
        w = np.where(views[self.obs.gaussian] >= min_views, w, 0.0)
        J_xi = np.asarray(jac[EXTRINSIC])
        d_colour = np.asarray(jac["colors"].sum(axis=1)).ravel()  # one entry per row: -a_t
        proxy = proxy_from_values(self.template, values)
        g = self.obs.gaussian
        R_world_gaussian = so3_exp(proxy.rotations[g])
        in_plane = np.argsort(-proxy.log_scales[g], axis=1)[:, :2]
        B = np.take_along_axis(R_world_gaussian, in_plane[:, None, :], axis=2)  # (K, 3, 2)
        J_mu = jac["means"].tocsr()
        d_mu = np.zeros((K, 3))
        d_mu[np.repeat(np.arange(K), np.diff(J_mu.indptr)), J_mu.indices % 3] = J_mu.data
        nuisance = np.column_stack([d_colour, np.einsum("kj,kjl->kl", d_mu, B)])  # colour, slide (2)
        _, gaussian_of_row = np.unique(g, return_inverse=True)
        per_gaussian = sp.csr_array((np.ones(K), (gaussian_of_row, np.arange(K))))

        def summed(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
            """(n_gaussians, a, b) per-Gaussian sums of ``w x y^T``."""
            outer = (w[:, None, None] * X[:, :, None] * Y[:, None, :]).reshape(K, -1)
            return np.asarray(per_gaussian @ outer).reshape(-1, X.shape[1], Y.shape[1])

        H_xx = J_xi.T @ (w[:, None] * J_xi)
        H_xn = summed(J_xi, nuisance)
        H_nn = summed(nuisance, nuisance)

        def reduced(n: int) -> np.ndarray:
            """H_xx minus what the first ``n`` nuisance columns of every Gaussian explain."""
            inv = np.linalg.pinv(H_nn[:, :n, :n], rcond=1e-9, hermitian=True)
            H = H_xx - np.einsum("gik,gkl,gjl->ij", H_xn[:, :, :n], inv, H_xn[:, :, :n])
            return 0.5 * (H + H.T)

        return reduced(1), reduced(3)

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

    parameter_names = ("exposure",)

    def __init__(self, template: GaussianProxy, frame: int) -> None:
        if not 0 <= frame < template.n_frames:
            raise ConfigError(f"gauge frame {frame} outside the proxy's {template.n_frames} exposures")
        self.frame = int(frame)
        self.n_exposure = template.exposure.size

    def evaluate(self, values: Mapping[str, np.ndarray], want_jacobians: bool,
                 active: AbstractSet[str]) -> tuple[np.ndarray, dict[str, object]]:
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
    intensity, _ = block.evaluate(zero, False, frozenset())  # I_t(u), 0 outside the image
    ok = block.mask
    gain = exposure[block.obs.frame, 0]
    target = (intensity - exposure[block.obs.frame, 1]) / np.where(gain != 0, gain, 1.0)
    g = block.obs.gaussian[ok]
    sums = np.bincount(g, weights=target[ok], minlength=colors.size)
    counts = np.bincount(g, minlength=colors.size)
    seen = counts > 0
    colors[seen] = sums[seen] / counts[seen]
    return colors
