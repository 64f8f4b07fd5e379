"""Robust loss functions in the vocabulary of ``scipy.optimize.least_squares``.

A loss is a function ``rho(z)`` of the squared, scaled residual ``z = (e / f_scale)^2``, where
``e`` is a *whitened* residual (the raw residual times its weight ``1/sigma``). The robust cost of
``m`` residuals is (scipy's definition)::

    C = 0.5 * f_scale^2 * sum_i rho(z_i)

Its gradient is ``sum_i rho'(z_i) e_i de_i/dx``, so iteratively reweighted least squares (IRLS)
with per-residual weights ``rho'(z_i)`` has the same stationary points as the robust problem. The
solver (``lsq_calib.solver``) applies the weights in one place: rows of the whitened residual and
Jacobian are multiplied by ``sqrt(rho'(z_i))`` and the weights are held fixed within an LM step.

Implemented losses (as in scipy; all satisfy ``rho(z) ~= z`` for small ``z``):

============ ===================================== =====================
name         rho(z)                                influence rho'(z)
============ ===================================== =====================
``linear``   ``z``                                 ``1``
``huber``    ``z`` if ``z <= 1`` else ``2 sqrt(z) - 1``  ``min(1, 1/sqrt(z))``
``soft_l1``  ``2 (sqrt(1 + z) - 1)``               ``1/sqrt(1 + z)``
``cauchy``   ``log(1 + z)``                        ``1/(1 + z)``
``arctan``   ``arctan(z)``                         ``1/(1 + z^2)``
============ ===================================== =====================

A callable following scipy's convention is also accepted: ``loss(z) -> (3, m)`` array holding
``rho, rho', rho''`` of the *unscaled* ``z``.
"""
from __future__ import annotations

from collections.abc import Callable
from typing import TypeAlias

import numpy as np

from lsq_calib.errors import ConfigError

LossFunction: TypeAlias = Callable[[np.ndarray], np.ndarray]
Loss: TypeAlias = str | LossFunction

LOSSES: tuple[str, ...] = ("linear", "huber", "soft_l1", "cauchy", "arctan")


def _linear(z: np.ndarray) -> np.ndarray:
    return np.stack([z, np.ones_like(z), np.zeros_like(z)])


def _huber(z: np.ndarray) -> np.ndarray:
    out = np.empty((3,) + z.shape)
    inlier = z <= 1.0
    # Guard the outlier branch against z = 0 warnings; those entries are overwritten below.
    zs = np.where(inlier, 1.0, z)
    sq = np.sqrt(zs)
    out[0] = np.where(inlier, z, 2.0 * sq - 1.0)
    out[1] = np.where(inlier, 1.0, 1.0 / sq)
    out[2] = np.where(inlier, 0.0, -0.5 / (zs * sq))
    return out


def _soft_l1(z: np.ndarray) -> np.ndarray:
    t = 1.0 + z
    sq = np.sqrt(t)
    return np.stack([2.0 * (sq - 1.0), 1.0 / sq, -0.5 / (t * sq)])


def _cauchy(z: np.ndarray) -> np.ndarray:
    t = 1.0 + z
    return np.stack([np.log1p(z), 1.0 / t, -1.0 / (t * t)])


def _arctan(z: np.ndarray) -> np.ndarray:
    t = 1.0 + z * z
    return np.stack([np.arctan(z), 1.0 / t, -2.0 * z / (t * t)])


_IMPLEMENTED: dict[str, LossFunction] = {
    "linear": _linear,
    "huber": _huber,
    "soft_l1": _soft_l1,
    "cauchy": _cauchy,
    "arctan": _arctan,
}


def check_loss(loss: Loss, f_scale: float) -> None:
    """Raise ConfigError unless ``loss`` names a known loss (or is callable) and ``f_scale > 0``."""
    if not callable(loss) and loss not in _IMPLEMENTED:
        raise ConfigError(f"unknown robust loss {loss!r}; expected one of {', '.join(LOSSES)} or a callable")
    if not (np.isfinite(f_scale) and f_scale > 0):
        raise ConfigError(f"robust loss scale f_scale must be a positive finite number, got {f_scale!r}")


def rho(z: np.ndarray, loss: Loss = "linear") -> np.ndarray:
    """Loss value and its first two derivatives at ``z`` (scipy's convention).

    Parameters
    ----------
    z : (m,) non-negative squared scaled residuals ``(e / f_scale)^2``.
    loss : a name from :data:`LOSSES` or a callable ``loss(z) -> (3, m)``.

    Returns
    -------
    (3, m) array: ``rho(z)``, ``rho'(z)``, ``rho''(z)``.
    """
    z = np.asarray(z, dtype=float)
    if callable(loss):
        out = np.asarray(loss(z), dtype=float)
        if out.shape != (3,) + z.shape:
            raise ConfigError(f"a callable robust loss must return shape {(3,) + z.shape}, got {out.shape}")
        return out
    check_loss(loss, 1.0)
    return _IMPLEMENTED[loss](z)


def robust_cost(e: np.ndarray, loss: Loss = "linear", f_scale: float = 1.0) -> float:
    """Robust cost ``0.5 * f_scale^2 * sum(rho((e / f_scale)^2))`` of whitened residuals ``e`` (m,)."""
    e = np.asarray(e, dtype=float)
    if not callable(loss) and loss == "linear":
        return 0.5 * float(e @ e)
    z = (e / f_scale) ** 2
    return 0.5 * f_scale**2 * float(np.sum(rho(z, loss)[0]))


def irls_weights(e: np.ndarray, loss: Loss = "linear", f_scale: float = 1.0) -> np.ndarray:
    """IRLS weights ``rho'((e / f_scale)^2)`` (m,) of whitened residuals ``e`` (m,).

    Multiplying whitened rows of the residual and Jacobian by ``sqrt`` of these weights turns a
    Gauss-Newton step into the IRLS step of the robust problem (same gradient, Hessian without
    the ``rho''`` term, which keeps it positive semi-definite).
    """
    e = np.asarray(e, dtype=float)
    if not callable(loss) and loss == "linear":
        return np.ones_like(e)
    z = (e / f_scale) ** 2
    return rho(z, loss)[1]


def evaluate_loss(e: np.ndarray, loss: Loss = "linear", f_scale: float = 1.0) -> tuple[float, np.ndarray]:
    """Robust cost and IRLS weights of whitened residuals ``e`` (m,) in one pass.

    Returns
    -------
    cost : ``0.5 * f_scale^2 * sum(rho(z))``.
    weights : (m,) ``rho'(z)``.
    """
    e = np.asarray(e, dtype=float)
    if not callable(loss) and loss == "linear":
        return 0.5 * float(e @ e), np.ones_like(e)
    z = (e / f_scale) ** 2
    r = rho(z, loss)
    return 0.5 * f_scale**2 * float(np.sum(r[0])), r[1]


def curvature_weights(e: np.ndarray, loss: Loss = "linear", f_scale: float = 1.0) -> np.ndarray:
    """Second-derivative factors ``rho'(z) + 2 z rho''(z)`` (m,), clipped at 0.

    ``d^2/de^2 [0.5 f^2 rho((e/f)^2)]`` equals this factor: the exact curvature of the robust
    cost along each whitened residual (scipy's ``J_scale^2``). It is what an M-estimator's
    covariance needs (``psi'``), while IRLS steps use ``rho'`` alone. For ``huber`` it is 1 for
    inliers and 0 for outliers.
    """
    e = np.asarray(e, dtype=float)
    if not callable(loss) and loss == "linear":
        return np.ones_like(e)
    z = (e / f_scale) ** 2
    r = rho(z, loss)
    return np.clip(r[1] + 2.0 * z * r[2], 0.0, None)
