"""Shared pieces of the residual blocks: block names, frame samples, proxy <-> solver values.

Every residual block follows :class:`lsq_calib.solver.ResidualBlock`: it has
``parameter_names`` and ``evaluate(values, want_jacobians, active) -> (r (m,), {name: J})``,
returns *unweighted* residuals, and fills Jacobians only for the names in ``active``.

Solver parameter blocks
-----------------------
* :data:`EXTRINSIC` (``"T_cam_lidar"``): an SE(3) block, value (4, 4); its Jacobian columns are
  ``[rho (m), phi (rad)]`` of the left perturbation ``T_cam_lidar <- exp(xi) @ T_cam_lidar``.
* the proxy blocks :data:`PROXY_BLOCKS` (the names of :meth:`GaussianProxy.block_slices`), each a
  flat float vector (the proxy's block of its flat parameter vector, row-major), additive updates.

Poses used by the blocks (``T_world_lidar[t]`` given, ``T_lidar_world[t]`` its inverse)::

    camera of frame t           T_cam_world[t]         = T_cam_lidar @ T_lidar_world[t]
    virtual camera of frame t   T_cam_world_virtual[t] = [R_cam_lidar | 0] @ T_lidar_world[t]

A left perturbation of ``T_cam_lidar`` is the same left perturbation of ``T_cam_world[t]``; for the
virtual camera only its rotation part survives: ``exp([rho, phi])`` on ``T_cam_lidar`` moves the
virtual camera by ``exp([0, phi])`` on the left (the rotation of ``exp(xi) @ T`` is
``exp(phi) @ R``), so the translation columns of the depth blocks are exactly zero.
"""
from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp

from ..camera import Camera
from ..errors import ConfigError
from ..geometry import se3_inverse
from ..proxy import BLOCKS, GaussianProxy
from ..render import RenderConfig, RenderPass, render_jacobians, render_pass, visible_gaussians

if TYPE_CHECKING:
    from ..solver import Jacobian

log = logging.getLogger(__name__)

#: Name of the extrinsic parameter block (SE(3), left update).
EXTRINSIC = "T_cam_lidar"
#: Proxy blocks shaping the geometry (fitted to depth residuals when gradients are decoupled).
GEOMETRY_BLOCKS: tuple[str, ...] = ("means", "log_scales", "rotations", "opacities")
#: Proxy blocks of the appearance (fitted with the extrinsic to image residuals).
APPEARANCE_BLOCKS: tuple[str, ...] = ("colors", "exposure")
#: Every proxy block, in the order of the proxy's flat vector.
PROXY_BLOCKS: tuple[str, ...] = GEOMETRY_BLOCKS + APPEARANCE_BLOCKS
assert PROXY_BLOCKS == BLOCKS, "residual block names must match lsq_calib.proxy.BLOCKS"

# Defaults of the residual blocks (the only place they are set).
#: Accumulated opacity above which a rendered depth counts as defined (validity mask M).
ALPHA_THRESHOLD = 0.5
#: Sharpness of the volumetric soft mask, 1/m: W goes from 0.12 to 0.88 over +-0.4 m around the margin.
VSM_BETA = 5.0
#: Depth-proportional margin of the volumetric soft mask (dimensionless): 5 % of the rendered depth.
VSM_TAU = 0.05
#: Epsilon of the dense-depth weight normalisation ``sum(M W) + eps``.
WEIGHT_EPS = 1e-9

# proxy block name -> GaussianProxy field (only "opacities" differs)
_PROXY_FIELDS = {name: ("opacity_logits" if name == "opacities" else name) for name in PROXY_BLOCKS}


@dataclass(frozen=True)
class FrameSamples:
    """Pixel samples of one frame and their targets.

    Attributes
    ----------
    frame : index into ``T_world_lidar`` and the proxy's exposures.
    pixels : (P, 2) ``(u, v)`` float pixel positions of the (possibly scaled) camera.
    target : (P,) or (P, C) target values (units depend on the residual block).
    """

    frame: int
    pixels: np.ndarray
    target: np.ndarray

    def __post_init__(self) -> None:
        pixels = np.ascontiguousarray(self.pixels, dtype=float)
        if pixels.ndim != 2 or pixels.shape[1] != 2:
            raise ConfigError(f"frame {self.frame}: pixels must be (P, 2), got {pixels.shape}")
        target = np.ascontiguousarray(self.target, dtype=float)
        if target.ndim not in (1, 2) or target.shape[0] != pixels.shape[0]:
            raise ConfigError(f"frame {self.frame}: target must be (P,) or (P, C) with P = {pixels.shape[0]}, "
                              f"got {target.shape}")
        if not (np.all(np.isfinite(pixels)) and np.all(np.isfinite(target))):
            raise ConfigError(f"frame {self.frame}: pixels and targets must be finite")
        object.__setattr__(self, "frame", int(self.frame))
        object.__setattr__(self, "pixels", pixels)
        object.__setattr__(self, "target", target)

    @property
    def n(self) -> int:
        """Number of pixel samples P."""
        return self.pixels.shape[0]


def proxy_values(proxy: GaussianProxy) -> dict[str, np.ndarray]:
    """Solver values of the proxy blocks: ``{name: flat copy of the block}`` for :data:`PROXY_BLOCKS`."""
    return {name: np.array(proxy.block(name), dtype=float).ravel() for name in PROXY_BLOCKS}


def proxy_from_values(template: GaussianProxy, values: Mapping[str, np.ndarray]) -> GaussianProxy:
    """The proxy whose blocks are taken from ``values`` where present, else from ``template``.

    Cheap: values are reshaped (views, no copies) and untouched blocks are shared with the
    template; when no block is given, the template itself is returned. Neither input is modified,
    and the result must be treated as read-only (it may share memory with ``values``).
    Keys that are not proxy blocks (e.g. :data:`EXTRINSIC`) are ignored.
    """
    changes = {}
    for name in PROXY_BLOCKS:
        if name not in values:
            continue
        current = template.block(name)
        value = values[name]
        if value is current:
            continue
        value = np.asarray(value, dtype=float)
        if value.size != current.size:
            raise ConfigError(f"block {name!r} needs {current.size} values, got {value.size}")
        changes[_PROXY_FIELDS[name]] = value.reshape(current.shape)
    return replace(template, **changes) if changes else template


def world_cell_groups(points_world: np.ndarray, cell_m: float) -> np.ndarray:
    """Group id (K,) of each world point (K, 3): one group per cubic cell of edge ``cell_m`` (m).

    The sandwich covariance's grouping of residuals whose errors are correlated in space (views
    of one place, one contour seen in consecutive frames).
    """
    cells = np.floor(np.asarray(points_world, dtype=float) / cell_m).astype(np.int64)
    _, ids = np.unique(cells, axis=0, return_inverse=True)
    return ids.reshape(-1).astype(np.int64)


def split_param_jacobian(
    J: sp.spmatrix | sp.sparray, slices: Mapping[str, slice], names: Iterable[str]
) -> dict[str, sp.csr_matrix]:
    """Split a render Jacobian over the proxy's flat vector into per-block Jacobians.

    Parameters
    ----------
    J : (m, n_params) sparse Jacobian (e.g. ``RenderOutput.param_jacobians[...]``).
    slices : block name -> column slice (:meth:`GaussianProxy.block_slices`).
    names : the blocks to return (typically the active proxy blocks); others are skipped.

    Returns
    -------
    ``{name: (m, size) CSR}`` for each name in ``names`` that is a key of ``slices``.
    """
    J = sp.csr_matrix(J)
    return {name: J[:, slices[name]] for name in names if name in slices}


def stack_jacobians(parts: Sequence[Mapping[str, Jacobian]], names: Iterable[str]) -> dict[str, Jacobian]:
    """Stack per-frame Jacobians row-wise: dense arrays with ``np.vstack``, sparse with ``sp.vstack``."""
    out: dict[str, Jacobian] = {}
    for name in names:
        blocks = [p[name] for p in parts]
        if any(sp.issparse(b) for b in blocks):
            out[name] = sp.vstack([sp.csr_matrix(b) for b in blocks], format="csr")
        else:
            out[name] = np.vstack(blocks)
    return out


def scale_rows(J: sp.spmatrix | sp.sparray, s: np.ndarray) -> sp.csr_matrix:
    """``diag(s) @ J`` for CSR ``J`` (m, n) and ``s`` (m,), without building the diagonal."""
    J = sp.csr_matrix(J, copy=True)
    J.data *= np.repeat(np.asarray(s, dtype=float), np.diff(J.indptr))
    return J


def repeat_rows(J: sp.spmatrix | sp.sparray, scale: np.ndarray) -> sp.csr_matrix:
    """Rows ``p * C + c`` equal to ``scale[p, c] * J[p]``: (P, n) and (P, C) -> (P * C, n) CSR."""
    J = sp.csr_matrix(J)
    scale = np.asarray(scale, dtype=float)
    P, C = scale.shape
    if C == 1:
        return scale_rows(J, scale[:, 0])
    return scale_rows(J[np.repeat(np.arange(P), C)], scale.ravel())


class TangentColumns:
    """A residual block whose Jacobian for one parameter keeps only some tangent columns.

    For a stage that moves part of a block, e.g. the rotation of ``T_cam_lidar`` alone
    (columns 3-5 of the left SE(3) perturbation, with
    :meth:`lsq_calib.solver.ParameterBlock.se3_rotation`). Residuals and groups are the inner
    block's.
    """

    def __init__(self, block, name: str, columns: slice) -> None:
        self.block = block
        self.name = name
        self.columns = columns
        self.parameter_names = tuple(block.parameter_names)

    def evaluate(self, values: Mapping[str, np.ndarray], want_jacobians: bool, active: AbstractSet[str]):
        r, jacs = self.block.evaluate(values, want_jacobians, active)
        if want_jacobians and self.name in jacs:
            jacs = dict(jacs)
            jacs[self.name] = jacs[self.name][:, self.columns]
        return r, jacs

    def sample_groups(self, tile_px: int) -> np.ndarray:
        return self.block.sample_groups(tile_px)


class RenderedResidual:
    """Common state of the blocks that render the proxy at pixel samples of several frames.

    Parameters
    ----------
    template : the proxy whose non-optimised blocks are used (optimised ones come from ``values``).
    camera : undistorted pinhole camera at the samples' resolution.
    T_world_lidar : (N, 4, 4) LiDAR poses.
    samples : the frames' pixel samples.
    render_config : renderer settings.
    rows_per_sample : residual rows per pixel sample (1, or C for colours).
    """

    parameter_names: tuple[str, ...] = ()

    def __init__(self, template: GaussianProxy, camera: Camera, T_world_lidar: np.ndarray,
                 samples: Sequence[FrameSamples], render_config: RenderConfig, rows_per_sample: int) -> None:
        T_world_lidar = np.asarray(T_world_lidar, dtype=float)
        if T_world_lidar.ndim != 3 or T_world_lidar.shape[1:] != (4, 4):
            raise ConfigError(f"T_world_lidar must be (N, 4, 4), got {T_world_lidar.shape}")
        samples = list(samples)
        if not samples:
            raise ConfigError("a residual block needs at least one set of frame samples")
        for s in samples:
            if not isinstance(s, FrameSamples):
                raise ConfigError(f"samples must be FrameSamples, got {type(s).__name__}")
            if not 0 <= s.frame < len(T_world_lidar):
                raise ConfigError(f"sample frame {s.frame} outside the {len(T_world_lidar)} poses")
        self.template = template
        self.camera = camera
        self.T_world_lidar = T_world_lidar
        self.T_lidar_world = se3_inverse(T_world_lidar)
        self.samples = samples
        self.render_config = render_config
        self.rows_per_sample = int(rows_per_sample)
        self.slices = template.block_slices()

    @property
    def n_residuals(self) -> int:
        """Number of residual rows m."""
        return sum(s.n for s in self.samples) * self.rows_per_sample

    def _proxy(self, values: Mapping[str, np.ndarray]) -> GaussianProxy:
        return proxy_from_values(self.template, values)

    @staticmethod
    def _extrinsic(values: Mapping[str, np.ndarray]) -> np.ndarray:
        if EXTRINSIC not in values:
            raise ConfigError(f"residual needs the value of {EXTRINSIC!r}")
        T = np.asarray(values[EXTRINSIC], dtype=float)
        if T.shape != (4, 4):
            raise ConfigError(f"{EXTRINSIC} must be (4, 4), got {T.shape}")
        return T

    def _render_blocks(self, active: AbstractSet[str]) -> tuple[str, ...]:
        """Render Jacobian blocks needed for ``active``: "pose" for the extrinsic, plus proxy blocks."""
        names = set(active) & set(self.parameter_names)
        pose = ("pose",) if EXTRINSIC in names else ()
        return pose + tuple(b for b in PROXY_BLOCKS if b in names)

    def sample_groups(self, tile_px: int) -> np.ndarray:
        """Group id (m,) of every residual row: one group per (sample set, image tile).

        Rows of the same pixel (colour channels) share a group. Ids are 0..K-1, used to treat
        residuals of neighbouring pixels as correlated (sandwich covariance, bootstrap).
        """
        if tile_px < 1:
            raise ConfigError(f"tile size must be >= 1 px, got {tile_px}")
        n_tx = int(np.ceil(self.camera.width / tile_px)) + 1
        n_ty = int(np.ceil(self.camera.height / tile_px)) + 1
        keys = []
        for k, s in enumerate(self.samples):
            tx = np.clip(np.floor((s.pixels[:, 0] + 0.5) / tile_px), 0, n_tx - 1).astype(np.int64)
            ty = np.clip(np.floor((s.pixels[:, 1] + 0.5) / tile_px), 0, n_ty - 1).astype(np.int64)
            keys.append((k * n_ty + ty) * n_tx + tx)
        if not keys:
            return np.zeros(0, dtype=np.int64)
        _, ids = np.unique(np.concatenate(keys), return_inverse=True)
        return np.repeat(ids.astype(np.int64), self.rows_per_sample)


def virtual_pose(T_cam_lidar: np.ndarray, T_lidar_world: np.ndarray) -> np.ndarray:
    """``[R_cam_lidar | 0] @ T_lidar_world`` (4, 4): the camera orientation at the LiDAR origin."""
    T_virtual = np.eye(4)
    T_virtual[:3, :3] = T_cam_lidar[:3, :3]
    return T_virtual @ T_lidar_world


class SharedVisibility:
    """The Gaussians visible from each frame's virtual camera, found once per point for all the
    depth terms of a stage that render that frame (their pixel sets pooled): the sparse and the
    dense term see the same frames from the same poses."""

    def __init__(self) -> None:
        self._pixels: dict[int, list[np.ndarray]] = {}
        self._key: tuple | None = None
        self._visible: dict[int, object] = {}

    def register(self, samples: Sequence[FrameSamples]) -> None:
        """Add a term's pixel samples (before any rendering)."""
        for s in samples:
            self._pixels.setdefault(s.frame, []).append(np.asarray(s.pixels, dtype=float).reshape(-1, 2))
        self._key, self._visible = None, {}

    def visible(self, key: tuple, proxy: GaussianProxy, camera: Camera, T_cam_world: np.ndarray, frame: int,
                render_config: RenderConfig):
        """The visible set of ``frame`` at the point ``key`` (the rendering terms' value key)."""
        if self._key is None or not _same_key(self._key, key):
            self._key, self._visible = key, {}
        if frame not in self._visible:
            self._visible[frame] = visible_gaussians(proxy, camera, T_cam_world, render_config,
                                                     np.vstack(self._pixels[frame]))
        return self._visible[frame]


class VirtualInverseDepthResidual(RenderedResidual):
    """Inverse depth rendered from the virtual camera minus a target: the depth blocks' core.

    ``r = inv_depth_rendered - target`` with the renderer's *unnormalised* inverse depth
    ``sum_i w_i / z_i`` (not divided by alpha): smooth everywhere (no division by a vanishing
    alpha), and it is matched only by an opaque surface at the right depth, so it pushes opacity
    up where the LiDAR saw a surface instead of letting Gaussians fade out. The price is a bias
    ``(1 - alpha) / z`` where the proxy cannot become opaque; opacities are optimised with the
    geometry, so it shrinks as they converge.

    Parameters are those of :class:`RenderedResidual`; targets are (P,) inverse depths > 0, 1/m;
    ``visibility``: a :class:`SharedVisibility` this term pools its pixels in (``None``: its own).
    """

    parameter_names: tuple[str, ...] = (EXTRINSIC,) + GEOMETRY_BLOCKS

    def __init__(self, template: GaussianProxy, camera: Camera, T_world_lidar: np.ndarray,
                 samples: Sequence[FrameSamples], render_config: RenderConfig = RenderConfig(),
                 visibility: SharedVisibility | None = None) -> None:
        super().__init__(template, camera, T_world_lidar, samples, render_config, rows_per_sample=1)
        self._visibility = visibility
        if visibility is not None:
            visibility.register(self.samples)
        for s in self.samples:
            if s.target.ndim != 1 or np.any(s.target <= 0):
                raise ConfigError(f"frame {s.frame}: inverse-depth targets must be (P,) and > 0 (1/m)")
        self._cache: tuple | None = None
        # the forward passes of the last point rendered, reused when its Jacobians follow
        self._passes: tuple[tuple, list[RenderPass]] | None = None

    def _forward(self, values: Mapping[str, np.ndarray], want_jacobians: bool, active: AbstractSet[str]):
        """Render every sample set; returns (r (m,), jacobians, alpha (m,), depth (m,))."""
        proxy = self._proxy(values)
        T_cam_lidar = self._extrinsic(values)
        blocks = self._render_blocks(active) if want_jacobians else ()
        want = bool(blocks)
        geo = [b for b in GEOMETRY_BLOCKS if b in blocks]
        key = _value_key(values, self.parameter_names)
        if self._passes is not None and _same_key(self._passes[0], key):
            passes = self._passes[1]  # this point was rendered last (a trial step, now accepted)
        else:
            passes = []
            for s in self.samples:
                T = virtual_pose(T_cam_lidar, self.T_lidar_world[s.frame])
                vis = (None if self._visibility is None or not len(s.pixels) else
                       self._visibility.visible(key, proxy, self.camera, T, s.frame, self.render_config))
                passes.append(render_pass(proxy, self.camera, T, s.pixels, None, self.render_config, vis))
        self._passes = (key, passes)
        rs, alphas, depths, parts = [], [], [], []
        for s, rendered in zip(self.samples, passes):
            out = (render_jacobians(rendered, proxy, self.camera, self.render_config, blocks, ("inv_depth",))
                   if want else rendered.output)
            rs.append(out.inv_depth - s.target)
            alphas.append(out.alpha)
            depths.append(out.depth)
            if want:
                J = split_param_jacobian(out.param_jacobians["inv_depth"], self.slices, geo)
                if "pose" in blocks:
                    J_ext = np.zeros((s.n, 6))
                    J_ext[:, 3:] = out.pose_jacobians["inv_depth"][:, 3:]  # rotation only, see module doc
                    J[EXTRINSIC] = J_ext
                parts.append(J)
        names = ([EXTRINSIC] if "pose" in blocks else []) + geo
        jac = stack_jacobians(parts, names) if want else {}
        r, alpha, depth = np.concatenate(rs), np.concatenate(alphas), np.concatenate(depths)
        self._cache = (key, alpha, depth)
        return r, jac, alpha, depth

    def evaluate(self, values: Mapping[str, np.ndarray], want_jacobians: bool,
                 active: AbstractSet[str]) -> tuple[np.ndarray, dict[str, Jacobian]]:
        """Residuals (m,) = rendered minus target inverse depth, 1/m; Jacobians for ``active``."""
        r, jac, _, _ = self._forward(values, want_jacobians, active)
        return r, jac

    def rendered(self, values: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Rendered ``(alpha (m,), depth (m,))`` (depth unnormalised, m) at ``values``.

        Reuses the last evaluation when ``values`` holds the very same arrays (the solver calls
        the weight right after evaluating at the same point).
        """
        if self._cache is not None and _same_key(self._cache[0], _value_key(values, self.parameter_names)):
            return self._cache[1], self._cache[2]
        _, _, alpha, depth = self._forward(values, False, frozenset())
        return alpha, depth


def _value_key(values: Mapping[str, np.ndarray], names: Iterable[str]) -> tuple:
    # the arrays themselves are kept, so an identity match cannot be a recycled id
    return tuple(values.get(n) for n in names)


def _same_key(a: tuple, b: tuple) -> bool:
    return len(a) == len(b) and all(x is y for x, y in zip(a, b))

