"""The change of an extrinsic against a reference, with its Mahalanobis distance."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..geometry import se3_inverse, se3_log
from ..metrics import calibration_error


@dataclass(frozen=True)
class Change:
    """``T_new`` against ``T_ref``.

    Attributes
    ----------
    xi : (6,) ``log(T_new @ inv(T_ref)) = [rho (m), phi (rad)]``: the left perturbation that takes
        the reference to the new extrinsic, camera frame (the coordinates of the results'
        covariances).
    rotation_deg, translation_m : its size as the paper's E_r and E_t of one against the other.
    sigmas : the Mahalanobis distance ``sqrt(xi^T C^-1 xi)`` under the new extrinsic's covariance
        ``C`` (to first order the covariance of the change, the reference being fixed); ``inf``
        when ``C`` is undetermined.
    """

    xi: np.ndarray
    rotation_deg: float
    translation_m: float
    sigmas: float

    @property
    def xi_display(self) -> np.ndarray:
        """(6,) ``xi`` in m and degrees."""
        return np.r_[self.xi[:3], np.degrees(self.xi[3:])]


def mahalanobis(xi: np.ndarray, covariance: np.ndarray) -> float:
    """``sqrt(xi^T C^-1 xi)``; ``inf`` when ``C`` is not finite or not positive definite."""
    C = np.asarray(covariance, float)
    if C.shape != (6, 6) or not np.all(np.isfinite(C)):
        return math.inf
    try:
        L = np.linalg.cholesky(0.5 * (C + C.T))
    except np.linalg.LinAlgError:
        return math.inf
    return float(np.linalg.norm(np.linalg.solve(L, np.asarray(xi, float))))


def change_between(T_new: np.ndarray, T_ref: np.ndarray, covariance: np.ndarray) -> Change:
    """The :class:`Change` of ``T_new`` (4, 4) against ``T_ref`` (4, 4), ``covariance`` (6, 6) being ``T_new``'s."""
    T_new, T_ref = np.asarray(T_new, float), np.asarray(T_ref, float)
    xi = se3_log(T_new @ se3_inverse(T_ref))
    err = calibration_error(T_new, T_ref)
    return Change(xi, float(err.rotation_deg), float(err.translation_m), mahalanobis(xi, covariance))
