"""Fast CPU splat renderer of a :class:`~lsq_calib.proxy.GaussianProxy` with exact sparse Jacobians.

Pipeline (no Python loop over pixels or Gaussians):

1. pre-cull in one numba pass: means behind the camera (``z < near``), opacity below
   ``alpha_min``, or a bounding sphere of ``footprint_sigma`` largest scales that misses the image
   (full renders) or every occupied 4 px cell of the samples (sampled renders: Gaussians away
   from the samples cost nothing after this pass);
2. casadi projection kernel (:mod:`lsq_calib.projection`): pixel mean, depth, EWA conic;
3. per-Gaussian footprint: the ellipse where ``alpha_i G_i(p) >= alpha_min`` and at most
   ``footprint_sigma`` Mahalanobis radii, ``r_i^2 = min(footprint_sigma^2, 2 ln(o_i / alpha_min))``;
   a pixel sample ``p`` pairs with Gaussian ``i`` iff ``d^T conic_i d <= r_i^2`` (``d = p - uv_i``);
4. Gaussians sorted once by depth of their means, then bucketed into image rows (full image) or
   tiles of the sample set (sampled pixels); each row/tile is processed by one thread, so the
   per-pixel lists come out depth-ordered without a global pair sort (numba, parallel);
5. front-to-back compositing per pixel:
   ``a_i = min(o_i G_i(p), alpha_max)``, ``w_i = T_i a_i``, ``T_{i+1} = T_i (1 - a_i)``, stop after the
   first pair that brings ``T`` below ``transmittance_min``;
6. backward pass (optional): the standard front-to-back derivative
   ``dY/da_i = T_i f_i - (sum_{j>i} w_j f_j) / (1 - a_i)``, ``dY/df_i = w_i``, chained with the
   casadi Jacobian of the projection; sparse CSR matrices over the proxy's flat parameter vector and
   dense (P, 6) pose Jacobians.

Outputs per pixel sample (all *unnormalised* sums over the composited Gaussians):

* ``color = gain_t * sum_i w_i c_i + bias_t`` (exposure only when a frame index is given);
* ``depth = sum_i w_i z_i`` (m) and ``inv_depth = sum_i w_i / z_i`` (1/m), with ``z_i`` the camera
  depth of the Gaussian's mean. Divide by ``alpha`` for the alpha-normalised values;
* ``alpha = sum_i w_i = 1 - T_final``, the validity mask ``M``.

The Jacobians are exact for the function as evaluated: the pixel/Gaussian pair set, the depth
order and the termination point are held fixed (they change only on measure-zero boundaries),
and a clamped ``a_i = alpha_max`` has zero derivative with respect to that Gaussian's parameters.

Pose Jacobians are with respect to a left perturbation of ``T_cam_world``
(``T_cam_world <- exp(xi) @ T_cam_world``). Since ``T_cam_world = T_cam_lidar @ inv(T_world_lidar)``,
this is also the left perturbation of ``T_cam_lidar``.

Cameras must be undistorted pinholes (see :mod:`lsq_calib.projection`). Image pyramids: render
with ``camera.scaled(0.5)``; the proxy is resolution independent.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, replace
from functools import lru_cache

import numba as nb
import numpy as np
import scipy.sparse as sp

from .camera import Camera
from .errors import ConfigError
from .projection import get_kernel

log = logging.getLogger(__name__)

OUTPUTS = ("color", "depth", "inv_depth", "alpha")
PARAM_BLOCKS = ("means", "log_scales", "rotations", "opacities", "colors", "exposure")
ALL_BLOCKS = ("pose",) + PARAM_BLOCKS


@dataclass(frozen=True)
class RenderConfig:
    """Renderer settings (defaults live here only).

    Attributes
    ----------
    dilation : added to the diagonal of each image covariance, px^2.
    near : Gaussians whose mean is closer than this (camera z, m) are culled.
    footprint_sigma : largest Mahalanobis radius of a footprint (2.5 keeps the coverage of 3.0 on
        real KITTI, 55.6 % against 55.8 % of pixels with alpha > 0.5, with 30 % fewer pairs).
    alpha_min : footprints end where ``o_i G_i`` falls below this (0 disables the bound).
    alpha_max : per-pair opacity clamp.
    transmittance_min : early termination threshold on ``T`` (0 disables early termination).
    tile_size : tile edge, px, for binning sampled pixels.
    jit : JIT-compile the casadi projection kernel (falls back to the casadi VM).
    n_threads : threads of the casadi VM map when not compiled.
    """

    dilation: float = 0.3
    near: float = 0.2
    footprint_sigma: float = 2.5
    alpha_min: float = 1.0 / 255.0
    alpha_max: float = 0.99
    transmittance_min: float = 1e-4
    tile_size: int = 8
    jit: bool = True
    n_threads: int = 2

    def __post_init__(self) -> None:
        if self.footprint_sigma <= 0 or not 0 < self.alpha_max < 1 or self.alpha_min < 0:
            raise ConfigError("footprint_sigma > 0, 0 < alpha_max < 1 and alpha_min >= 0 are required")
        if self.near <= 0 or self.dilation < 0 or self.tile_size < 1 or self.transmittance_min < 0:
            raise ConfigError("near > 0, dilation >= 0, tile_size >= 1, transmittance_min >= 0 are required")


@dataclass(frozen=True)
class RenderOutput:
    """What :func:`render` returns for P pixel samples.

    Attributes
    ----------
    color : (P, C) rendered colour (exposure applied when a frame index was given).
    depth : (P,) ``sum w_i z_i``, m (not normalised by alpha).
    inv_depth : (P,) ``sum w_i / z_i``, 1/m (not normalised by alpha).
    alpha : (P,) accumulated opacity ``1 - T_final`` (the validity mask M).
    n_pairs : pixel-Gaussian pairs emitted (inside footprints).
    n_pairs_used : pairs composited (before early termination).
    n_visible : Gaussians with at least one emitted pair.
    pose_jacobians : output name -> dense (P*C or P, 6) Jacobian wrt the left pose perturbation.
    param_jacobians : output name -> CSR (P*C or P, n_params) over the proxy's flat vector;
        colour rows are ``p * C + c``.
    """

    color: np.ndarray
    depth: np.ndarray
    inv_depth: np.ndarray
    alpha: np.ndarray
    n_pairs: int
    n_pairs_used: int
    n_visible: int
    pose_jacobians: dict[str, np.ndarray] = field(default_factory=dict)
    param_jacobians: dict[str, sp.csr_matrix] = field(default_factory=dict)


# =========================================================================== numba kernels
@nb.njit(cache=True)
def _bucket_rows(v0: np.ndarray, v1: np.ndarray, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR of Gaussians per row (Gaussians already in depth order; order is kept)."""
    counts = np.zeros(n_rows + 1, dtype=np.int64)
    for i in range(v0.size):
        for y in range(v0[i], v1[i] + 1):
            counts[y + 1] += 1
    for y in range(n_rows):
        counts[y + 1] += counts[y]
    pos = counts[:-1].copy()
    out = np.empty(counts[n_rows], dtype=np.int32)
    for i in range(v0.size):
        for y in range(v0[i], v1[i] + 1):
            out[pos[y]] = i
            pos[y] += 1
    return counts, out


@nb.njit(cache=True)
def _bucket_tiles(tx0, tx1, ty0, ty1, ntx: int, nty: int) -> tuple[np.ndarray, np.ndarray]:
    """CSR of Gaussians per tile (tile id ``ty * ntx + tx``), depth order kept."""
    n_tiles = ntx * nty
    counts = np.zeros(n_tiles + 1, dtype=np.int64)
    for i in range(tx0.size):
        for ty in range(ty0[i], ty1[i] + 1):
            for tx in range(tx0[i], tx1[i] + 1):
                counts[ty * ntx + tx + 1] += 1
    for t in range(n_tiles):
        counts[t + 1] += counts[t]
    pos = counts[:-1].copy()
    out = np.empty(counts[n_tiles], dtype=np.int32)
    for i in range(tx0.size):
        for ty in range(ty0[i], ty1[i] + 1):
            for tx in range(tx0[i], tx1[i] + 1):
                t = ty * ntx + tx
                out[pos[t]] = i
                pos[t] += 1
    return counts, out


@nb.njit(cache=True, inline="always")
def _row_interval(y, u, v, a, b, c, r2, width):
    """Pixel columns ``[x0, x1]`` of row ``y`` inside the ellipse ``a dx^2 + 2b dx dy + c dy^2 <= r2``."""
    dy = y - v
    disc = b * b * dy * dy - a * (c * dy * dy - r2)
    if disc < 0.0:
        return 0, -1
    s = math.sqrt(disc)
    x0 = max(0, int(math.ceil(u + (-b * dy - s) / a)))
    x1 = min(width - 1, int(math.floor(u + (-b * dy + s) / a)))
    return x0, x1


@nb.njit(cache=True, parallel=True)
def _grid_lists(row_start, row_gauss, gd, width, height):
    """Per-pixel (row-major) depth-ordered Gaussian lists of the full image: (start (HW+1,), gauss)."""
    n_pix = width * height
    counts = np.zeros(n_pix + 1, dtype=np.int64)
    for y in nb.prange(height):
        base = y * width + 1
        for k in range(row_start[y], row_start[y + 1]):
            i = row_gauss[k]
            x0, x1 = _row_interval(y, gd[i, 0], gd[i, 1], gd[i, 2], gd[i, 3], gd[i, 4], gd[i, 7], width)
            for x in range(x0, x1 + 1):
                counts[base + x] += 1
    start = np.cumsum(counts)
    gauss = np.empty(start[n_pix], dtype=np.int32)
    for y in nb.prange(height):
        pos = start[y * width : (y + 1) * width].copy()
        for k in range(row_start[y], row_start[y + 1]):
            i = row_gauss[k]
            x0, x1 = _row_interval(y, gd[i, 0], gd[i, 1], gd[i, 2], gd[i, 3], gd[i, 4], gd[i, 7], width)
            for x in range(x0, x1 + 1):
                gauss[pos[x]] = i
                pos[x] += 1
    return start, gauss


@nb.njit(cache=True, parallel=True)
def _sample_lists(tile_start, tile_samples, tile_gstart, tile_gauss, px, py, gd):
    """Per-sample depth-ordered Gaussian lists for scattered samples binned in tiles."""
    n_s = px.size
    n_tiles = tile_start.size - 1
    counts = np.zeros(n_s + 1, dtype=np.int64)
    for t in nb.prange(n_tiles):
        for k in range(tile_gstart[t], tile_gstart[t + 1]):
            i = tile_gauss[k]
            for m in range(tile_start[t], tile_start[t + 1]):
                s = tile_samples[m]
                dx = px[s] - gd[i, 0]
                dy = py[s] - gd[i, 1]
                if gd[i, 2] * dx * dx + 2.0 * gd[i, 3] * dx * dy + gd[i, 4] * dy * dy <= gd[i, 7]:
                    counts[s + 1] += 1
    start = np.cumsum(counts)
    gauss = np.empty(start[n_s], dtype=np.int32)
    pos = start[:-1].copy()
    for t in nb.prange(n_tiles):
        for k in range(tile_gstart[t], tile_gstart[t + 1]):
            i = tile_gauss[k]
            for m in range(tile_start[t], tile_start[t + 1]):
                s = tile_samples[m]
                dx = px[s] - gd[i, 0]
                dy = py[s] - gd[i, 1]
                if gd[i, 2] * dx * dx + 2.0 * gd[i, 3] * dx * dy + gd[i, 4] * dy * dy <= gd[i, 7]:
                    gauss[pos[s]] = i
                    pos[s] += 1
    return start, gauss


@nb.njit(cache=True, inline="always")
def _pair_alpha(gd, i, x, y, alpha_max):
    """``(a, clamped)``: opacity ``min(o_i G_i(x, y), alpha_max)`` of visible Gaussian ``i`` at pixel
    ``(x, y)``, and whether the clamp was hit. The forward and the backward pass both call this, so
    they see the same value to the last bit."""
    dx = x - gd[i, 0]
    dy = y - gd[i, 1]
    a = gd[i, 5] * math.exp(-0.5 * (gd[i, 2] * dx * dx + 2.0 * gd[i, 3] * dx * dy + gd[i, 4] * dy * dy))
    if a > alpha_max:
        return alpha_max, True
    return a, False


@nb.njit(cache=True, parallel=True)
def _composite(start, gauss, px, py, gd, feat, alpha_max, t_min):
    """Front-to-back compositing.

    Returns raw colour (P, C), depth (P,), inverse depth (P,), alpha (P,) and the pairs used per
    sample (P,) (the first ``n_used[p]`` of sample ``p``'s list, up to early termination).
    """
    n_s = px.size
    n_c = feat.shape[1]
    col = np.zeros((n_s, n_c))
    dep = np.empty(n_s)
    idep = np.empty(n_s)
    acc = np.empty(n_s)
    n_used = np.empty(n_s, dtype=np.int64)
    for p in nb.prange(n_s):
        T = 1.0
        k_end = start[p]
        dsum = 0.0
        idsum = 0.0
        x = px[p]
        y = py[p]
        for k in range(start[p], start[p + 1]):
            i = gauss[k]
            a, _ = _pair_alpha(gd, i, x, y, alpha_max)
            w = T * a
            for c in range(n_c):
                col[p, c] += w * feat[i, c]
            dsum += w * gd[i, 6]
            idsum += w / gd[i, 6]
            T *= 1.0 - a
            k_end = k + 1
            if T < t_min:
                break
        dep[p] = dsum
        idep[p] = idsum
        acc[p] = 1.0 - T
        n_used[p] = k_end - start[p]
    return col, dep, idep, acc, n_used


@nb.njit(cache=True, inline="always")
def _write_row(data, indices, q, ga, gz, da, jq, i, g, geo_mask, off_geo, off_opac, da_dl):
    """Entries of one Jacobian row for one pair: geometry blocks, then opacity; returns the next slot."""
    for blk in range(3):
        if geo_mask[blk]:
            for j in range(3):
                data[q] = ga * da[3 * blk + j] + gz * jq[i, 2, 3 * blk + j]
                indices[q] = off_geo[blk] + 3 * g + j
                q += 1
    if off_opac >= 0:
        data[q] = ga * da_dl
        indices[q] = off_opac + g
        q += 1
    return q


@nb.njit(cache=True, inline="always")
def _add_pose(pose, row, ga, gz, da, jq, i):
    for j in range(6):
        pose[row, j] += ga * da[9 + j] + gz * jq[i, 2, 9 + j]


@nb.njit(cache=True, parallel=True)
def _backward(
    start, gauss, n_used, alpha_max, px, py, gd, feat, jq_used, jq_row, gid,
    col_raw, dep_out, idep_out, acc_out, gain,
    want, want_pose, geo_mask, off_geo, off_opac, off_col, off_exp, frame,
    ip_c, d_c, i_c, pose_c, ip_d, d_d, i_d, pose_d, ip_id, d_id, i_id, pose_id, ip_a, d_a, i_a, pose_a,
):
    """Sparse Jacobian rows and dense pose Jacobians of the requested outputs.

    ``want`` (4,) bool: colour, depth, inverse depth, alpha requested; ``geo_mask`` (3,): means,
    log_scales, rotations requested; ``off_*``: column offsets of the blocks in the flat vector
    (-1: not requested). ``ip_*, d_*, i_*``: preallocated CSR (indptr, data, indices) per output
    (colour rows ``p * C + c``); ``pose_*``: (rows, 6) dense pose Jacobians. ``jq_used[jq_row[i]]``
    is the (6, 15) projection Jacobian of visible Gaussian ``i``.
    """
    n_s = px.size
    n_c = feat.shape[1]
    need_jq = geo_mask[0] or geo_mask[1] or geo_mask[2] or want_pose
    n_chunks = min(n_s, 256)
    for chunk in nb.prange(n_chunks):  # chunks, so that the scratch arrays are allocated once per chunk
        cum_c = np.zeros(n_c)
        g_c = np.zeros(n_c)
        q_c = np.zeros(n_c, dtype=np.int64)
        da = np.zeros(15)
        for p in range(chunk * n_s // n_chunks, (chunk + 1) * n_s // n_chunks):
            T = 1.0
            for c in range(n_c):
                cum_c[c] = 0.0
            cum_d = 0.0
            cum_id = 0.0
            cum_a = 0.0
            if want[0]:
                for c in range(n_c):
                    q_c[c] = ip_c[p * n_c + c]
            q_d = ip_d[p] if want[1] else 0
            q_id = ip_id[p] if want[2] else 0
            q_a = ip_a[p] if want[3] else 0
            for k in range(start[p], start[p] + n_used[p]):
                i = gauss[k]
                r = jq_row[i]
                g = gid[i]
                a, clamped = _pair_alpha(gd, i, px[p], py[p], alpha_max)
                w = T * a
                z = gd[i, 6]
                inv1m = 1.0 / (1.0 - a)
                # dY/da_i = T_i f_i - (sum_{j>i} w_j f_j) / (1 - a_i)
                for c in range(n_c):
                    cum_c[c] += w * feat[i, c]
                    g_c[c] = (T * feat[i, c] - (col_raw[p, c] - cum_c[c]) * inv1m) * gain
                cum_d += w * z
                cum_id += w / z
                cum_a += w
                g_d = T * z - (dep_out[p] - cum_d) * inv1m
                g_id = T / z - (idep_out[p] - cum_id) * inv1m
                g_al = T - (acc_out[p] - cum_a) * inv1m
                # da_i / d theta through the pixel mean and the conic of the Gaussian
                da_dl = 0.0
                for j in range(15):
                    da[j] = 0.0
                if not clamped:
                    da_dl = a * (1.0 - gd[i, 5])
                    if need_jq:
                        dx = px[p] - gd[i, 0]
                        dy = py[p] - gd[i, 1]
                        d0 = a * (gd[i, 2] * dx + gd[i, 3] * dy)
                        d1 = a * (gd[i, 3] * dx + gd[i, 4] * dy)
                        d3 = -0.5 * a * dx * dx
                        d4 = -a * dx * dy
                        d5 = -0.5 * a * dy * dy
                        for j in range(15):
                            da[j] = d0 * jq_used[r, 0, j] + d1 * jq_used[r, 1, j] + d3 * jq_used[r, 3, j] + d4 * jq_used[r, 4, j] + d5 * jq_used[r, 5, j]
                if want[0]:
                    for c in range(n_c):
                        q = _write_row(d_c, i_c, q_c[c], g_c[c], 0.0, da, jq_used, r, g, geo_mask, off_geo, off_opac, da_dl)
                        if off_col >= 0:
                            d_c[q] = w * gain
                            i_c[q] = off_col + n_c * g + c
                            q += 1
                        q_c[c] = q
                        if want_pose:
                            _add_pose(pose_c, p * n_c + c, g_c[c], 0.0, da, jq_used, r)
                if want[1]:
                    q_d = _write_row(d_d, i_d, q_d, g_d, w, da, jq_used, r, g, geo_mask, off_geo, off_opac, da_dl)
                    if want_pose:
                        _add_pose(pose_d, p, g_d, w, da, jq_used, r)
                if want[2]:
                    gz = -w / (z * z)
                    q_id = _write_row(d_id, i_id, q_id, g_id, gz, da, jq_used, r, g, geo_mask, off_geo, off_opac, da_dl)
                    if want_pose:
                        _add_pose(pose_id, p, g_id, gz, da, jq_used, r)
                if want[3]:
                    q_a = _write_row(d_a, i_a, q_a, g_al, 0.0, da, jq_used, r, g, geo_mask, off_geo, off_opac, da_dl)
                    if want_pose:
                        _add_pose(pose_a, p, g_al, 0.0, da, jq_used, r)
                T *= 1.0 - a
            if want[0] and off_exp >= 0:
                for c in range(n_c):
                    q = q_c[c]
                    d_c[q] = col_raw[p, c]
                    i_c[q] = off_exp + 2 * frame
                    d_c[q + 1] = 1.0
                    i_c[q + 1] = off_exp + 2 * frame + 1


@nb.njit(cache=True)
def _touched(gauss, n_gauss):
    """(V,) bool: Gaussian has at least one pair."""
    out = np.zeros(n_gauss, dtype=np.bool_)
    for k in range(gauss.size):
        out[gauss[k]] = True
    return out


@nb.njit(cache=True)
def _used_gaussians(start, gauss, n_used, n_gauss):
    """(V,) bool: Gaussian composited into at least one sample."""
    used = np.zeros(n_gauss, dtype=np.bool_)
    for p in range(n_used.size):
        for k in range(start[p], start[p] + n_used[p]):
            used[gauss[k]] = True
    return used


# =========================================================================== driver
def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


@dataclass(frozen=True)
class _Visible:
    """Gaussians that survive the pre-cull, sorted by depth."""

    ids: np.ndarray  # (V,) proxy indices
    uv: np.ndarray
    depth: np.ndarray
    conic: np.ndarray
    cov2d: np.ndarray
    opac: np.ndarray
    r2: np.ndarray
    gd: np.ndarray  # (V, 8) packed u, v, conic (3), opacity, depth, footprint r^2 for the kernels


@nb.njit(cache=True, parallel=True)
def _precull(means, log_scales, opacity_logits, R, t, fx, fy, cx, cy, bounds, near, sigma, alpha_min, pad, sat, cell):
    """(G,) bool keep mask and (G,) camera depth: in front of ``near``, opacity above ``alpha_min``,
    and the bounding sphere of ``sigma`` times the largest scale (plus ``pad`` px) touches the
    pixel rectangle ``bounds = (u_min, u_max, v_min, v_max)`` and, when ``sat`` has more than one
    row, a cell of the sample occupancy grid (summed-area table ``sat`` (ny+1, nx+1) of cells of
    ``cell`` px from ``(bounds[0], bounds[2])``)."""
    G = means.shape[0]
    keep = np.zeros(G, dtype=np.bool_)
    z_out = np.empty(G)
    f = max(fx, fy)
    logit_min = math.log(alpha_min) - math.log1p(-alpha_min) if alpha_min > 0.0 else -np.inf
    for g in nb.prange(G):
        X = R[0, 0] * means[g, 0] + R[0, 1] * means[g, 1] + R[0, 2] * means[g, 2] + t[0]
        Y = R[1, 0] * means[g, 0] + R[1, 1] * means[g, 1] + R[1, 2] * means[g, 2] + t[1]
        Z = R[2, 0] * means[g, 0] + R[2, 1] * means[g, 1] + R[2, 2] * means[g, 2] + t[2]
        z_out[g] = Z
        if Z <= near or opacity_logits[g] <= logit_min:
            continue
        smax = max(log_scales[g, 0], max(log_scales[g, 1], log_scales[g, 2]))
        rad = sigma * math.exp(smax) * f / Z + pad
        uu = fx * X / Z + cx
        vv = fy * Y / Z + cy
        inside = (uu + rad > bounds[0]) and (uu - rad < bounds[1]) and (vv + rad > bounds[2]) and (vv - rad < bounds[3])
        if inside and sat.shape[0] > 1:
            ny = sat.shape[0] - 1
            nx = sat.shape[1] - 1
            x0 = min(max(int((uu - rad - bounds[0]) // cell), 0), nx - 1)
            x1 = min(max(int((uu + rad - bounds[0]) // cell), 0), nx - 1)
            y0 = min(max(int((vv - rad - bounds[2]) // cell), 0), ny - 1)
            y1 = min(max(int((vv + rad - bounds[2]) // cell), 0), ny - 1)
            inside = sat[y1 + 1, x1 + 1] - sat[y0, x1 + 1] - sat[y1 + 1, x0] + sat[y0, x0] > 0
        keep[g] = inside
    return keep, z_out


def _depth_order(z: np.ndarray) -> np.ndarray:
    """The stable ascending order of ``z`` (ties keep their index order). Quicksort, 3x faster than
    numpy's stable sort here, gives the same order whenever no two depths are equal."""
    order = np.argsort(z)
    z_sorted = z[order]
    if np.any(z_sorted[1:] == z_sorted[:-1]):
        return np.argsort(z, kind="stable")
    return order


def _project_visible(proxy, camera: Camera, T_cam_world: np.ndarray, config: RenderConfig,
                     pixels: np.ndarray | None = None) -> _Visible:
    """Pre-cull in one pass (numba) against the image or the samples' bounding box, sort the
    survivors by depth, project them (casadi)."""
    R = np.ascontiguousarray(T_cam_world[:3, :3])
    t = np.ascontiguousarray(T_cam_world[:3, 3])
    cell = 4.0
    if pixels is None:
        bounds = np.array([-0.5, camera.width - 0.5, -0.5, camera.height - 0.5])
        sat = np.zeros((1, 1), dtype=np.int64)
    else:
        lo, hi = pixels.min(axis=0), pixels.max(axis=0)
        bounds = np.array([lo[0] - 0.5, hi[0] + 0.5, lo[1] - 0.5, hi[1] + 0.5])
        # occupancy of the samples on a grid of 4 px cells: Gaussians over empty cells are culled here,
        # before the casadi projection
        nx = int((bounds[1] - bounds[0]) // cell) + 1
        ny = int((bounds[3] - bounds[2]) // cell) + 1
        ix = ((pixels[:, 0] - bounds[0]) // cell).astype(np.int64)
        iy = ((pixels[:, 1] - bounds[2]) // cell).astype(np.int64)
        sat = np.zeros((ny + 1, nx + 1), dtype=np.int64)
        sat[1:, 1:] = np.bincount(iy * nx + ix, minlength=nx * ny).reshape(ny, nx).cumsum(0).cumsum(1)
    keep, z = _precull(proxy.means, proxy.log_scales, proxy.opacity_logits, R, t, camera.fx, camera.fy, camera.cx,
                       camera.cy, bounds, config.near, config.footprint_sigma, config.alpha_min,
                       3.0 * math.sqrt(config.dilation) + 1.0, sat, cell)
    ids = np.flatnonzero(keep)
    ids = ids[_depth_order(z[ids])]
    kernel = get_kernel(config.jit, config.n_threads)
    proj = kernel.project(proxy.means, proxy.log_scales, proxy.rotations, T_cam_world, camera, config.dilation,
                          want_jacobians=False, rows=ids)
    opac = _sigmoid(proxy.opacity_logits[ids])
    r2 = np.full(ids.size, config.footprint_sigma**2)
    if config.alpha_min > 0:
        r2 = np.minimum(r2, 2.0 * np.log(opac / config.alpha_min))
    gd = np.empty((ids.size, 8))
    gd[:, 0:2] = proj.uv
    gd[:, 2:5] = proj.conic
    gd[:, 5] = opac
    gd[:, 6] = proj.depth
    gd[:, 7] = r2
    return _Visible(ids, proj.uv, proj.depth, proj.conic, proj.cov2d, opac, r2, gd)


@lru_cache(maxsize=8)
def _pixel_centres(width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """Read-only (H*W,) u and v of every pixel centre, row-major (the full-image samples)."""
    grid_v, grid_u = np.divmod(np.arange(width * height, dtype=np.int64), width)
    u, v = grid_u.astype(float), grid_v.astype(float)
    u.flags.writeable = False
    v.flags.writeable = False
    return u, v


def _pair_lists(vis: _Visible, camera: Camera, px: np.ndarray | None, py: np.ndarray | None, config: RenderConfig):
    """Depth-ordered per-sample Gaussian lists ``(start (P+1,), gauss)`` and the sample coordinates."""
    u, v = vis.uv[:, 0], vis.uv[:, 1]
    hu = np.sqrt(vis.r2 * vis.cov2d[:, 0])
    hv = np.sqrt(vis.r2 * vis.cov2d[:, 2])
    if px is None:
        W, H = camera.width, camera.height
        v0 = np.maximum(np.ceil(v - hv), 0).astype(np.int64)
        v1 = np.minimum(np.floor(v + hv), H - 1).astype(np.int64)
        u0 = np.ceil(u - hu)
        u1 = np.floor(u + hu)
        ok = (v1 >= v0) & (u1 >= 0) & (u0 <= W - 1)
        v0 = np.where(ok, v0, 0)
        v1 = np.where(ok, v1, -1)
        row_start, row_gauss = _bucket_rows(v0, v1, H)
        start, gauss = _grid_lists(row_start, row_gauss, vis.gd, W, H)
        grid_u, grid_v = _pixel_centres(W, H)
        return start, gauss, grid_u, grid_v
    assert py is not None  # px and py are given together
    ts = float(config.tile_size)
    x0, y0 = px.min(), py.min()
    ntx = int((px.max() - x0) // ts) + 1
    nty = int((py.max() - y0) // ts) + 1
    stx = ((px - x0) // ts).astype(np.int64)
    sty = ((py - y0) // ts).astype(np.int64)
    tile_of_sample = sty * ntx + stx
    order = np.argsort(tile_of_sample, kind="stable").astype(np.int32)
    tile_start = np.zeros(ntx * nty + 1, dtype=np.int64)
    np.cumsum(np.bincount(tile_of_sample, minlength=ntx * nty), out=tile_start[1:])
    tx0 = np.floor((u - hu - x0) / ts)
    tx1 = np.floor((u + hu - x0) / ts)
    ty0 = np.floor((v - hv - y0) / ts)
    ty1 = np.floor((v + hv - y0) / ts)
    ok = (tx1 >= 0) & (tx0 <= ntx - 1) & (ty1 >= 0) & (ty0 <= nty - 1)
    tx0 = np.clip(tx0, 0, ntx - 1).astype(np.int64)
    tx1 = np.where(ok, np.clip(tx1, 0, ntx - 1), -1).astype(np.int64)
    ty0 = np.clip(ty0, 0, nty - 1).astype(np.int64)
    ty1 = np.where(ok, np.clip(ty1, 0, nty - 1), -1).astype(np.int64)
    tile_gstart, tile_gauss = _bucket_tiles(tx0, tx1, ty0, ty1, ntx, nty)
    start, gauss = _sample_lists(tile_start, order, tile_gstart, tile_gauss, px, py, vis.gd)
    return start, gauss, px, py


@dataclass(frozen=True)
class RenderPass:
    """A forward render at pixel samples and the state its Jacobians need (:func:`render_pass`).

    ``output`` holds the rendered values (no Jacobians); :func:`render_jacobians` adds them
    without rendering again, so a caller that renders a trial point and then needs Jacobians
    there (an accepted LM step) renders it once.
    """

    output: RenderOutput
    T_cam_world: np.ndarray
    frame_index: int | None
    n_samples: int
    gain: float
    bias: float
    state: tuple | None  # (vis, start, gauss, n_used, px, py, feat, col_raw); None: nothing visible


def render(
    proxy,
    camera: Camera,
    T_cam_world: np.ndarray,
    pixels: np.ndarray | None = None,
    frame_index: int | None = None,
    want_jacobians: bool = False,
    config: RenderConfig = RenderConfig(),
    blocks: tuple[str, ...] = ALL_BLOCKS,
    outputs: tuple[str, ...] = OUTPUTS,
) -> RenderOutput:
    """Render a Gaussian proxy at pixel samples, optionally with exact Jacobians.

    Parameters
    ----------
    proxy : :class:`~lsq_calib.proxy.GaussianProxy` (G Gaussians, C colour channels).
    camera : undistorted pinhole camera (use ``camera.scaled(s)`` for pyramid levels).
    T_cam_world : (4, 4) camera pose.
    pixels : (P, 2) ``(u, v)`` sample positions (real values, within one image size of the
        image), or ``None`` for every pixel centre in row-major order (``camera.pixel_grid()``),
        P = H * W.
    frame_index : apply the exposure ``(gain, bias)`` of this frame to the colour, or ``None``.
    want_jacobians : also compute Jacobians.
    config : renderer settings.
    blocks : Jacobian blocks to fill: ``"pose"`` (dense) and any of ``"means"``, ``"log_scales"``,
        ``"rotations"``, ``"opacities"``, ``"colors"``, ``"exposure"`` (sparse columns of the
        proxy's flat vector; unrequested blocks' columns stay empty).
    outputs : which outputs get Jacobians (subset of ``"color"``, ``"depth"``, ``"inv_depth"``, ``"alpha"``).

    Returns
    -------
    RenderOutput
    """
    _check_names(blocks, outputs)
    rendered = render_pass(proxy, camera, T_cam_world, pixels, frame_index, config)
    if not want_jacobians:
        return rendered.output
    return render_jacobians(rendered, proxy, camera, config, blocks, outputs)


def _check_names(blocks: tuple[str, ...], outputs: tuple[str, ...]) -> None:
    bad = [b for b in blocks if b not in ALL_BLOCKS] + [o for o in outputs if o not in OUTPUTS]
    if bad:
        raise ConfigError(f"unknown Jacobian blocks/outputs {bad}; blocks are {ALL_BLOCKS}, outputs {OUTPUTS}")


def visible_gaussians(proxy, camera: Camera, T_cam_world: np.ndarray, config: RenderConfig = RenderConfig(),
                      pixels: np.ndarray | None = None) -> _Visible:
    """The Gaussians that may touch ``pixels`` (P, 2) (``None``: the whole image), depth-sorted
    and projected: what :func:`render_pass` starts from. A set computed for a superset of the
    pixels renders any subset of them to the same values (culling only drops Gaussians whose
    bounding footprint misses every sample)."""
    return _project_visible(proxy, camera, np.asarray(T_cam_world, dtype=float), config,
                            None if pixels is None else np.asarray(pixels, dtype=float).reshape(-1, 2))


def render_pass(proxy, camera: Camera, T_cam_world: np.ndarray, pixels: np.ndarray | None = None,
                frame_index: int | None = None, config: RenderConfig = RenderConfig(),
                visible: _Visible | None = None) -> RenderPass:
    """The forward render of :func:`render` (same parameters), kept for :func:`render_jacobians`;
    ``visible``: the result of :func:`visible_gaussians` for these pixels or more (computed here
    when ``None``)."""
    T_cam_world = np.asarray(T_cam_world, dtype=float)
    if T_cam_world.shape != (4, 4) or not np.all(np.isfinite(T_cam_world)):
        raise ConfigError("T_cam_world must be a finite 4x4 transform")
    if frame_index is not None and not 0 <= frame_index < proxy.exposure.shape[0]:
        raise ConfigError(f"frame_index {frame_index} outside the proxy's {proxy.exposure.shape[0]} exposures")
    n_c = proxy.colors.shape[1]
    if pixels is not None:
        pixels = np.asarray(pixels, dtype=float).reshape(-1, 2)
        if not np.all(np.isfinite(pixels)):
            raise ConfigError("pixel samples must be finite")
        far = (np.abs(pixels[:, 0] - camera.width / 2) > 1.5 * camera.width) | \
              (np.abs(pixels[:, 1] - camera.height / 2) > 1.5 * camera.height)
        if np.any(far):  # the sample grids span the samples' bounding box
            raise ConfigError("pixel samples must lie within one image size of the image")
    n_s = camera.width * camera.height if pixels is None else pixels.shape[0]
    gain, bias = (1.0, 0.0) if frame_index is None else (float(proxy.exposure[frame_index, 0]),
                                                          float(proxy.exposure[frame_index, 1]))

    vis = visible if visible is not None else _project_visible(proxy, camera, T_cam_world, config,
                                                                 pixels if n_s else None)
    if n_s == 0 or vis.ids.size == 0:
        return RenderPass(_empty_output(proxy, n_s, n_c, bias, False, (), ()), T_cam_world, frame_index, n_s,
                          gain, bias, None)
    px = None if pixels is None else np.ascontiguousarray(pixels[:, 0])
    py = None if pixels is None else np.ascontiguousarray(pixels[:, 1])
    start, gauss, px, py = _pair_lists(vis, camera, px, py, config)
    feat = np.ascontiguousarray(proxy.colors[vis.ids], dtype=float)
    col_raw, dep, idep, acc, n_used = _composite(start, gauss, px, py, vis.gd, feat, config.alpha_max,
                                                  config.transmittance_min)
    n_visible = int(_touched(gauss, vis.ids.size).sum())
    output = RenderOutput(col_raw * gain + bias, dep, idep, acc, int(gauss.size), int(n_used.sum()), n_visible)
    return RenderPass(output, T_cam_world, frame_index, n_s, gain, bias,
                      (vis, start, gauss, n_used, px, py, feat, col_raw))


def render_jacobians(rendered: RenderPass, proxy, camera: Camera, config: RenderConfig = RenderConfig(),
                     blocks: tuple[str, ...] = ALL_BLOCKS, outputs: tuple[str, ...] = OUTPUTS) -> RenderOutput:
    """:func:`render`'s output with Jacobians, from the forward pass ``rendered`` of the same
    ``proxy``, ``camera`` and ``config`` (nothing is rendered again)."""
    _check_names(blocks, outputs)
    out = rendered.output
    if rendered.state is None:
        return _empty_output(proxy, rendered.n_samples, proxy.colors.shape[1], rendered.bias, True, blocks, outputs)
    if not outputs:
        return out
    vis, start, gauss, n_used, px, py, feat, col_raw = rendered.state
    pose_j, param_j = _jacobians(proxy, camera, rendered.T_cam_world, config, vis, start, gauss, n_used, px,
                                 py, feat, col_raw, out.depth, out.inv_depth, out.alpha, rendered.gain,
                                 rendered.frame_index, blocks, outputs)
    return replace(out, pose_jacobians=pose_j, param_jacobians=param_j)


def _empty_output(proxy, n_s, n_c, bias, want_jacobians, blocks, outputs) -> RenderOutput:
    pose_j, param_j = {}, {}
    if want_jacobians:
        n_params = proxy.n_params
        for o in outputs:
            rows = n_s * n_c if o == "color" else n_s
            if "pose" in blocks:
                pose_j[o] = np.zeros((rows, 6))
            param_j[o] = sp.csr_matrix((rows, n_params))
    z = np.zeros(n_s)
    return RenderOutput(np.full((n_s, n_c), bias), z, z.copy(), z.copy(), 0, 0, 0, pose_j, param_j)


def _jacobians(proxy, camera, T_cam_world, config, vis, start, gauss, n_used, px, py, feat,
               col_raw, dep, idep, acc, gain, frame_index, blocks, outputs):
    n_s, n_c = px.size, feat.shape[1]
    slices = proxy.block_slices()
    geo_names = ("means", "log_scales", "rotations")
    geo_mask = np.array([b in blocks for b in geo_names])
    off_geo = np.array([slices[b].start if b in blocks else -1 for b in geo_names], dtype=np.int64)
    off_opac = slices["opacities"].start if "opacities" in blocks else -1
    off_col = slices["colors"].start if "colors" in blocks else -1
    off_exp = slices["exposure"].start if ("exposure" in blocks and frame_index is not None) else -1
    want_pose = "pose" in blocks
    need_jq = bool(geo_mask.any() or want_pose)
    jq = np.zeros((1, 6, 15))  # only read when needed
    jq_row = np.zeros(vis.ids.size, dtype=np.int64)
    if need_jq:
        # casadi Jacobians only for Gaussians that were actually composited; jq_row maps to them
        used_g = np.flatnonzero(_used_gaussians(start, gauss, n_used, vis.ids.size))
        jq_row[used_g] = np.arange(used_g.size)
        if used_g.size:
            kernel = get_kernel(config.jit, config.n_threads)
            ids = vis.ids[used_g]
            jq = kernel.project(proxy.means, proxy.log_scales, proxy.rotations, T_cam_world, camera,
                                config.dilation, want_jacobians=True, rows=ids).jacobian
    per_pair_geo = 3 * int(geo_mask.sum()) + (1 if off_opac >= 0 else 0)
    want = np.array([o in outputs for o in OUTPUTS])
    indptr, data, indices, pose = [], [], [], []
    for o_idx, name in enumerate(OUTPUTS):
        rows = n_s * n_c if name == "color" else n_s
        if want[o_idx]:
            if name == "color":
                per_row = np.repeat(n_used * (per_pair_geo + (1 if off_col >= 0 else 0)) + (2 if off_exp >= 0 else 0), n_c)
            else:
                per_row = n_used * per_pair_geo
            ip = np.zeros(rows + 1, dtype=np.int64)
            np.cumsum(per_row, out=ip[1:])
            if ip[-1] < np.iinfo(np.int32).max:  # scipy would otherwise copy the indices to int64
                ip = ip.astype(np.int32)
        else:
            ip = np.zeros(1, dtype=np.int32)
        indptr.append(ip)
        data.append(np.empty(ip[-1]))
        indices.append(np.empty(ip[-1], dtype=np.int32))
        pose.append(np.zeros((rows if (want_pose and want[o_idx]) else 0, 6)))
    args = []
    for o_idx in range(4):
        args += [indptr[o_idx], data[o_idx], indices[o_idx], pose[o_idx]]
    _backward(start, gauss, n_used, config.alpha_max, px, py, vis.gd, feat, jq, jq_row,
              vis.ids.astype(np.int64), col_raw, dep, idep, acc, gain, want, want_pose, geo_mask, off_geo, off_opac,
              off_col, off_exp, -1 if frame_index is None else int(frame_index), *args)
    pose_j, param_j = {}, {}
    n_params = proxy.n_params
    for o_idx, name in enumerate(OUTPUTS):
        if not want[o_idx]:
            continue
        rows = n_s * n_c if name == "color" else n_s
        param_j[name] = sp.csr_matrix((data[o_idx], indices[o_idx], indptr[o_idx]), shape=(rows, n_params))
        if want_pose:
            pose_j[name] = pose[o_idx]
    return pose_j, param_j
