"""Dense depth anchoring (DDA) with the volumetric soft mask (VSM).

Same virtual view and residual as :mod:`.sparse_depth`, but the targets are the whole
accumulated map projected into the view and z-buffered
(:func:`lsq_calib.sampling.dense_inverse_depth_image`)::

    r_p = inv_depth_rendered(p) - 1 / D_dense(p)                                   (1/m)

Points of the accumulated map seen from other frames can lie behind a foreground surface of
this view (occlusion ambiguity). The paper weights each pixel by the validity mask ``M`` and by

    W_vis(p) = sigmoid(beta * (D_rend(p) * (1 + tau) - D_dense(p)))

with ``D_rend = depth / alpha`` the expected termination depth of the rendered ray (m), ``beta``
the sharpness (1/m) and ``tau`` a depth-proportional margin; the loss is normalised by
``sum(M W_vis) + eps``. In least squares this becomes the per-residual weight
:meth:`DenseDepthResidual.weights` ``= sqrt(M W_vis / (sum(M W_vis) + eps))``, evaluated at each
linearisation point and held fixed within an LM step (a :class:`~lsq_calib.solver.Term`
callable weight); the sum runs over all the block's samples (all its frames).

Defaults (:data:`~.base.VSM_BETA` = 5 1/m, :data:`~.base.VSM_TAU` = 0.05; the paper leaves them to
its supplement): a map point 5 % behind the rendered surface gets W = 0.5, one that lies on it
W > 0.56 (> 0.92 for surfaces beyond 10 m), and one a metre further behind than that
W = sigmoid(-5) = 0.007.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from ..camera import Camera
from ..errors import ConfigError
from ..proxy import GaussianProxy
from ..render import RenderConfig
from .base import (
    ALPHA_THRESHOLD,
    VSM_BETA,
    VSM_TAU,
    WEIGHT_EPS,
    FrameSamples,
    SharedVisibility,
    VirtualInverseDepthResidual,
)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.tanh(0.5 * x))


class DenseDepthResidual(VirtualInverseDepthResidual):
    """Rendered minus accumulated-map inverse depth, weighted by the volumetric soft mask.

    Parameters
    ----------
    template, camera, T_world_lidar, render_config : as :class:`~.sparse_depth.SparseDepthResidual`.
    samples : per frame, pixels (P, 2) and targets (P,) = dense inverse depth (> 0) of the map in
        the virtual view, 1/m.
    beta : VSM sharpness, 1/m.
    tau : VSM depth-proportional margin (dimensionless).
    use_soft_mask : ``False`` gives ``W_vis = 1`` (the "VSM off" ablation); ``M`` still applies.
    alpha_threshold : ``M = alpha > alpha_threshold``.
    eps : added to the normalising sum.
    visibility : a :class:`~lsq_calib.residuals.base.SharedVisibility` shared with the sparse term.

    ``parameter_names = ("T_cam_lidar", "means", "log_scales", "rotations", "opacities")``.
    """

    def __init__(self, template: GaussianProxy, camera: Camera, T_world_lidar: np.ndarray,
                 samples: Sequence[FrameSamples], beta: float = VSM_BETA, tau: float = VSM_TAU,
                 use_soft_mask: bool = True, render_config: RenderConfig = RenderConfig(),
                 alpha_threshold: float = ALPHA_THRESHOLD, eps: float = WEIGHT_EPS,
                 visibility: SharedVisibility | None = None) -> None:
        super().__init__(template, camera, T_world_lidar, samples, render_config, visibility)
        if not (np.isfinite(beta) and beta > 0 and np.isfinite(tau) and tau > -1):
            raise ConfigError(f"soft mask needs beta > 0 (1/m) and tau > -1, got beta={beta}, tau={tau}")
        if not 0 <= alpha_threshold < 1 or eps < 0:
            raise ConfigError("need 0 <= alpha_threshold < 1 and eps >= 0")
        self.beta = float(beta)
        self.tau = float(tau)
        self.use_soft_mask = bool(use_soft_mask)
        self.alpha_threshold = float(alpha_threshold)
        self.eps = float(eps)
        self._target = np.concatenate([s.target for s in self.samples]) if self.samples else np.zeros(0)

    def soft_mask(self, values: Mapping[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
        """Validity mask ``M`` (m,) bool and ``W_vis`` (m,) at ``values`` (W = 1 with the mask off)."""
        alpha, depth = self.rendered(values)
        M = alpha > self.alpha_threshold
        if not self.use_soft_mask:
            return M, np.ones_like(alpha)
        D_rend = np.where(alpha > 0, depth / np.where(alpha > 0, alpha, 1.0), 0.0)
        D_dense = 1.0 / self._target
        return M, _sigmoid(self.beta * (D_rend * (1.0 + self.tau) - D_dense))

    def weights(self, values: Mapping[str, np.ndarray]) -> np.ndarray:
        """Per-residual weights (m,) ``sqrt(M W_vis / (sum(M W_vis) + eps))`` (squares sum to <= 1)."""
        M, W = self.soft_mask(values)
        mw = np.where(M, W, 0.0)
        return np.sqrt(mw / (mw.sum() + self.eps))
