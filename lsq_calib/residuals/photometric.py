"""Photometric alignment: observed intensities minus the exposed rendered colour.

For frame t, camera pose ``T_cam_world[t] = T_cam_lidar @ inv(T_world_lidar[t])``::

    r_{p,c} = I_t(p)_c - (a_t * C_rend(p)_c + b_t)          (intensity, images in [0, 1])

with the frame's exposure ``(a_t, b_t)`` from the proxy's ``exposure`` block (the renderer applies
it when given the frame index). The paper's L1 distance becomes a robust loss applied outside
(a :class:`~lsq_calib.solver.Term`). Rows are ``p * C + c`` per frame, frames concatenated.

Jacobians: ``T_cam_lidar`` is ``-J_pose`` (a left perturbation of ``T_cam_lidar`` is the same
left perturbation of ``T_cam_world[t]``); ``colors`` and ``exposure``; and the geometry blocks
when they are active (joint optimisation, the "gradient decoupling off" ablation).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from collections.abc import Set as AbstractSet
from typing import TYPE_CHECKING

import numpy as np

from ..camera import Camera
from ..errors import ConfigError
from ..proxy import GaussianProxy
from ..render import RenderConfig, render
from .base import EXTRINSIC, PROXY_BLOCKS, FrameSamples, RenderedResidual, split_param_jacobian, stack_jacobians

if TYPE_CHECKING:
    from ..solver import Jacobian


class PhotometricResidual(RenderedResidual):
    """Image intensity minus exposed rendered colour at pixel samples.

    Parameters
    ----------
    template : GaussianProxy with C colour channels and an exposure per frame.
    camera : undistorted camera of the images' resolution.
    T_world_lidar : (N, 4, 4) LiDAR poses.
    samples : per frame, pixels (P, 2) and targets (P, C) (or (P,) when C = 1), intensities in [0, 1].
    render_config : renderer settings.

    ``parameter_names = ("T_cam_lidar",) + PROXY_BLOCKS``.
    """

    parameter_names: tuple[str, ...] = (EXTRINSIC,) + PROXY_BLOCKS

    def __init__(self, template: GaussianProxy, camera: Camera, T_world_lidar: np.ndarray,
                 samples: Sequence[FrameSamples], render_config: RenderConfig = RenderConfig()) -> None:
        C = template.n_channels
        super().__init__(template, camera, T_world_lidar, samples, render_config, rows_per_sample=C)
        for s in self.samples:
            if s.frame >= template.n_frames:
                raise ConfigError(f"frame {s.frame} has no exposure in the proxy ({template.n_frames} frames)")
            if s.target.reshape(s.n, -1).shape[1] != C:
                raise ConfigError(f"frame {s.frame}: targets have shape {s.target.shape}, the proxy has {C} channels")
        self._targets = [s.target.reshape(-1) for s in self.samples]

    def evaluate(self, values: Mapping[str, np.ndarray], want_jacobians: bool,
                 active: AbstractSet[str]) -> tuple[np.ndarray, dict[str, Jacobian]]:
        """Residuals (m,) = target - exposed render; Jacobians (m, size) for ``active``."""
        proxy = self._proxy(values)
        T_cam_lidar = self._extrinsic(values)
        blocks = self._render_blocks(active) if want_jacobians else ()
        want = bool(blocks)
        params = [b for b in PROXY_BLOCKS if b in blocks]
        rs, parts = [], []
        for s, target in zip(self.samples, self._targets):
            T_cam_world = T_cam_lidar @ self.T_lidar_world[s.frame]
            out = render(proxy, self.camera, T_cam_world, s.pixels, s.frame, want, self.render_config,
                         blocks, ("color",))
            rs.append(target - out.color.reshape(-1))
            if want:
                J_params = out.param_jacobians["color"]
                J_params.data *= -1.0  # r = target - render (the matrix is ours)
                J = split_param_jacobian(J_params, self.slices, params)
                if "pose" in blocks:
                    J[EXTRINSIC] = -out.pose_jacobians["color"]
                parts.append(J)
        names = ([EXTRINSIC] if "pose" in blocks else []) + params
        return np.concatenate(rs), (stack_jacobians(parts, names) if want else {})
