"""Marginal covariances from Gauss-Newton information, corrected for correlated residuals.

The pieces, all working on the normal equations that :func:`lsq_calib.solver.solve` returns
(``H = Jw^T Jw`` with ``Jw`` the whitened, IRLS-weighted Jacobian, ``ew`` the matching residual):

* :func:`marginal_covariance`: the block ``k`` of ``H^-1`` without forming ``H^-1``, as the
  inverse of the Schur complement ``S = H_kk - H_ko H_oo^-1 H_ok`` (all other parameters
  marginalised), optionally times a residual variance.
* :func:`robust_information`: for robust losses, the exact curvature ``B = sum psi' Jw^T Jw``
  (``psi' = rho' + 2 z rho''``) that M-estimator covariances need instead of the IRLS ``H``;
  :func:`block_covariance` puts the pieces together for one block of a ``SolveResult``.
* :func:`residual_variance`: ``sigma^2`` estimates that rescale ``H^-1`` when the weights are only
  relative: ``"classic"`` ``sum(ew^2) / (m - n)`` or ``"mad"`` ``(1.4826 MAD(w r))^2 m / (m - n)``,
  which ignores gross outliers.
* :func:`sandwich_covariance`: the cluster-robust ("sandwich") estimator
  ``H^-1 (sum_g s_g s_g^T) H^-1`` with the score ``s_g = sum_{i in g} Jw_i^T ew_i`` of each
  independent group ``g`` (a frame, an image tile). Residuals inside a group may be correlated
  in any way (neighbouring pixels share blur, interpolation and model errors); the estimator
  only assumes the groups are independent, so it does not count correlated pixels as
  independent evidence. With a CR1 small-sample factor ``G/(G-1) (m-1)/(m-n)``.
* :func:`correlation_inflation`: how much larger one covariance is than another (largest
  generalised eigenvalue), e.g. sandwich over plain: the variance inflation caused by
  correlations, ``m / inflation`` being an effective sample size.
* :func:`eigen_report`: eigen-decomposition of a covariance in threshold units, per-axis
  standard deviations (rotation in degrees, translation in metres for a 6-dof ``[rho, phi]``
  pose block) and warnings for poorly constrained directions.

For a 6-dof pose block the covariance is that of the left perturbation ``xi = [rho, phi]``
(:mod:`lsq_calib.geometry` conventions): ``T_true ~= exp(xi) @ T_estimate``.
"""
from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, TypeAlias

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from lsq_calib.errors import ConfigError, DegenerateError
from lsq_calib.solver import NormalEquations, SolveResult, SpdMethod, factorize_spd

logger = logging.getLogger(__name__)

Matrix: TypeAlias = np.ndarray | sp.sparray | sp.spmatrix

POSE_NAMES: tuple[str, ...] = ("rho_x", "rho_y", "rho_z", "phi_x", "phi_y", "phi_z")
POSE_UNITS: tuple[str, ...] = ("m", "m", "m", "rad", "rad", "rad")
# Default "poorly constrained" thresholds for a pose block, in display units (m, m, m, deg, deg, deg).
POSE_THRESHOLDS: tuple[float, ...] = (0.05, 0.05, 0.05, 0.5, 0.5, 0.5)
_DISPLAY = {"rad": ("deg", 180.0 / np.pi)}


def _keep_indices(n: int, keep: slice | Sequence[int] | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(keep, slice):
        k_idx = np.arange(n)[keep]
    else:
        k_idx = np.asarray(keep, dtype=np.int64).ravel()
    if k_idx.size == 0 or k_idx.min() < 0 or k_idx.max() >= n or np.unique(k_idx).size != k_idx.size:
        raise ConfigError(f"keep must select distinct indices in [0, {n}), got {keep!r}")
    mask = np.ones(n, dtype=bool)
    mask[k_idx] = False
    return k_idx, np.flatnonzero(mask)


def _schur(
    H: Matrix, keep: slice | Sequence[int] | np.ndarray, method: str
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Schur complement ``S`` (k, k) of ``H`` onto ``keep``, ``X = H_oo^-1 H_ok`` and the index sets.

    Marginalised parameters whose row of ``H`` is zero (not observed at all) are dropped: they
    do not couple to anything and would only make ``H_oo`` singular.
    """
    n = H.shape[0]
    if H.shape != (n, n):
        raise ConfigError(f"information matrix must be square, got {H.shape}")
    k_idx, o_idx = _keep_indices(n, keep)
    if sp.issparse(H):
        Hc = sp.csr_array(H)
        diag = Hc.diagonal()
        o_idx = o_idx[diag[o_idx] != 0]
        H_kk = Hc[k_idx][:, k_idx].toarray()
        if o_idx.size == 0:
            return H_kk, np.zeros((0, k_idx.size)), k_idx, o_idx
        H_ok = Hc[o_idx][:, k_idx].toarray()
        H_oo = Hc[o_idx][:, o_idx]
    else:
        Hd = np.asarray(H, dtype=float)
        o_idx = o_idx[np.diag(Hd)[o_idx] != 0]
        H_kk = Hd[np.ix_(k_idx, k_idx)]
        if o_idx.size == 0:
            return H_kk, np.zeros((0, k_idx.size)), k_idx, o_idx
        H_ok = Hd[np.ix_(o_idx, k_idx)]
        H_oo = Hd[np.ix_(o_idx, o_idx)]
    try:
        solve_oo, kind = factorize_spd(H_oo, method)  # type: ignore[arg-type]
    except np.linalg.LinAlgError as exc:
        raise DegenerateError(
            f"the marginalised part of the information matrix ({o_idx.size} parameters) is singular: {exc}"
        ) from exc
    logger.debug("Schur complement: %d kept, %d marginalised (%s)", k_idx.size, o_idx.size, kind)
    X = np.asarray(solve_oo(H_ok)).reshape(o_idx.size, k_idx.size)
    S = H_kk - H_ok.T @ X
    return 0.5 * (S + S.T), X, k_idx, o_idx


def _inverse_spd(S: np.ndarray, rcond: float) -> np.ndarray:
    lam, V = np.linalg.eigh(S)
    if lam[-1] <= 0 or lam[0] <= rcond * lam[-1]:
        v = V[:, 0]
        raise DegenerateError(
            f"information (Schur complement) is singular: smallest eigenvalue {lam[0]:.3e} vs largest "
            f"{lam[-1]:.3e}; unconstrained direction {np.array2string(v, precision=3)}"
        )
    return (V / lam) @ V.T


def marginal_covariance(
    H: Matrix,
    keep: slice | Sequence[int] | np.ndarray,
    *,
    scale: float = 1.0,
    method: SpdMethod = "auto",
    rcond: float = 1e-14,
) -> np.ndarray:
    """Covariance of the parameters ``keep`` with all others marginalised.

    Parameters
    ----------
    H : (n, n) information matrix ``J^T W J`` (dense or sparse, symmetric positive definite on
        the observed parameters).
    keep : the kept parameters (a slice, e.g. ``result.information.block_slices["T_cam_lidar"]``,
        or indices).
    scale : residual variance ``sigma^2`` multiplying the result (1 when the weights are true
        ``1/sigma``; see :func:`residual_variance`).
    method : how ``H_oo`` is factorised (:func:`lsq_calib.solver.factorize_spd`).
    rcond : the kept block is declared singular below this relative eigenvalue.

    Returns
    -------
    (k, k) ``scale * (H_kk - H_ko H_oo^-1 H_ok)^-1``, which equals ``scale * inv(H)[keep, keep]``.

    Raises
    ------
    DegenerateError : when the data do not constrain some kept direction.
    """
    S, _, _, _ = _schur(H, keep, method)
    return scale * _inverse_spd(S, rcond)


def residual_variance(
    residuals: np.ndarray,
    n_parameters: int,
    *,
    method: Literal["classic", "mad"] = "classic",
) -> float:
    """Estimate of the variance factor ``sigma^2`` of whitened residuals.

    Parameters
    ----------
    residuals : (m,) whitened residuals: IRLS-weighted ``sqrt(rho') w r`` for ``"classic"``
        (``result.information.residuals``), plain ``w r`` for ``"mad"``
        (``result.whitened_residuals``).
    n_parameters : number of fitted parameters ``n`` (all optimised blocks, nuisance included).
    method : ``"classic"``: ``sum(r^2) / (m - n)``; ``"mad"``: ``(1.4826 median|r - median r|)^2
        m / (m - n)``, insensitive to a minority of gross outliers.

    Raises
    ------
    DegenerateError : when ``m <= n``.
    """
    r = np.asarray(residuals, dtype=float).ravel()
    m = r.size
    dof = m - int(n_parameters)
    if dof <= 0:
        raise DegenerateError(f"{m} residuals cannot estimate a variance with {n_parameters} parameters")
    if method == "classic":
        return float(r @ r) / dof
    if method == "mad":
        sigma = 1.482602218505602 * float(np.median(np.abs(r - np.median(r))))
        return sigma * sigma * m / dof
    raise ConfigError(f"residual variance method must be 'classic' or 'mad', got {method!r}")


def sandwich_covariance(
    H: Matrix,
    keep: slice | Sequence[int] | np.ndarray,
    jacobian: Matrix,
    residuals: np.ndarray,
    group_ids: np.ndarray | None = None,
    *,
    small_sample: bool = True,
    method: SpdMethod = "auto",
    rcond: float = 1e-14,
) -> np.ndarray:
    """Cluster-robust covariance ``[H^-1 (sum_g s_g s_g^T) H^-1]_kk`` of the parameters ``keep``.

    Only the kept block is formed: with ``A = H^-1[:, keep]`` (from the Schur complement) the
    projected scores are ``A^T s_g = sum_{i in g} (Jw_i A)^T ew_i``; cost O(nnz(J) k).

    Parameters
    ----------
    H : (n, n) information ``Jw^T Jw``.
    keep : kept parameters, as in :func:`marginal_covariance`.
    jacobian : (m, n) whitened, IRLS-weighted Jacobian ``Jw`` (``SolverOptions(keep_jacobian=True)``).
    residuals : (m,) matching residuals ``ew`` (``result.information.residuals``).
    group_ids : (m,) labels of independent groups (frames, image tiles); ``None``: every residual
        is its own group (heteroscedasticity-robust, still assumes independent residuals).
    small_sample : multiply by ``G/(G-1) (m-1)/(m-n)`` (CR1), which undoes the shrinkage of
        fitted residuals.

    Returns
    -------
    (k, k) covariance (no extra variance factor: the residuals themselves carry the scale).
    """
    n = H.shape[0]
    e = np.asarray(residuals, dtype=float).ravel()
    m = e.size
    if jacobian.shape != (m, n):
        raise ConfigError(f"jacobian has shape {jacobian.shape}, expected ({m}, {n})")
    S, X, k_idx, o_idx = _schur(H, keep, method)
    S_inv = _inverse_spd(S, rcond)
    A = np.zeros((n, k_idx.size))
    A[k_idx] = S_inv
    A[o_idx] = -X @ S_inv
    q = np.asarray(jacobian @ A) * e[:, None]  # (m, k) per-residual projected scores
    if group_ids is None:
        U = q
        G = m
    else:
        gid = np.asarray(group_ids).ravel()
        if gid.size != m:
            raise ConfigError(f"group_ids has {gid.size} entries, expected {m}")
        _, inv = np.unique(gid, return_inverse=True)
        G = int(inv.max()) + 1
        indicator = sp.csr_array((np.ones(m), (inv, np.arange(m))), shape=(G, m))
        U = np.asarray(indicator @ q)
    if G < 2:
        raise DegenerateError("the sandwich estimator needs at least two independent groups")
    cov = U.T @ U
    if small_sample:
        n_observed = k_idx.size + o_idx.size  # parameters no residual touches take no degree of freedom
        if m <= n_observed:
            raise DegenerateError(f"{m} residuals cannot support a small-sample correction with {n_observed} parameters")
        cov *= G / (G - 1) * (m - 1) / (m - n_observed)
    if G < 10 * k_idx.size:
        logger.warning("sandwich covariance from only %d groups for %d parameters is noisy", G, k_idx.size)
    return 0.5 * (cov + cov.T)


def correlation_inflation(cov_plain: np.ndarray, cov_corrected: np.ndarray) -> float:
    """Largest generalised eigenvalue ``max_v (v^T C_corr v) / (v^T C_plain v)``.

    Above 1 means the plain covariance is over-confident in some direction by that variance
    factor (residual correlations); ``m / inflation`` is a conservative effective sample size.
    """
    lam = scipy.linalg.eigh(np.asarray(cov_corrected, dtype=float), np.asarray(cov_plain, dtype=float), eigvals_only=True)
    return float(lam[-1])


@dataclass(frozen=True)
class CovarianceEstimate:
    """Covariance of one parameter block and how it was obtained.

    Attributes
    ----------
    block : parameter block name.
    cov : (k, k) covariance in the block's tangent coordinates (``[rho, phi]`` for a pose).
    method : ``"plain"`` (scaled inverse Schur complement) or ``"sandwich"``.
    variance_scale : ``sigma^2`` applied to the plain covariance (1 for ``variance="none"``).
    dof : ``m - n``.
    n_groups : independent groups used by the sandwich (m when ungrouped; 0 for plain).
    inflation : :func:`correlation_inflation` of this covariance over the plain one (1 for plain).
    """

    block: str
    cov: np.ndarray
    method: str
    variance_scale: float
    dof: int
    n_groups: int
    inflation: float

    @property
    def std(self) -> np.ndarray:
        """(k,) standard deviations in tangent units (m, rad for a pose)."""
        return np.sqrt(np.diag(self.cov))


def normal_equations(result: SolveResult) -> NormalEquations:
    """``result.information``, or :class:`ConfigError` when the solve left its final point unlinearised."""
    if result.information is None:
        raise ConfigError("no normal equations at the final point: solve with SolverOptions(final_linearisation=True)")
    return result.information


def robust_information(result: SolveResult) -> tuple[Matrix, np.ndarray, bool]:
    """Information matrix for M-estimator covariances and the per-residual weights it uses.

    For linear losses this is ``result.information.H``. For robust losses the IRLS information
    ``sum rho' J^T J`` understates the curvature of inliers and overstates that of outliers;
    the exact Gauss-Newton curvature is ``B = sum psi' J^T J`` with ``psi' = rho' + 2 z rho''``
    (:func:`lsq_calib.robust.curvature_weights`), formed from the stored Jacobian.

    Returns
    -------
    B : (n, n) information.
    weights : (m,) the robust factor in B (``psi'`` or, as a fallback, ``rho'``).
    exact : False when a robust loss was used but no Jacobian was kept (B is the IRLS one).
    """
    info = normal_equations(result)
    if info.H is None:
        raise ConfigError("no information matrix: the solve was matrix-free (linear_solver='cgnr')")
    rho1, psi1 = result.robust_weights, result.robust_curvature
    if np.array_equal(rho1, psi1):
        return info.H, rho1, True
    if info.jacobian is None:
        logger.warning(
            "robust loss: covariance from the IRLS information; solve with keep_jacobian=True for the "
            "curvature-corrected one"
        )
        return info.H, rho1, False
    Jc = curvature_jacobian(result)
    return sp.csr_array(Jc.T @ Jc), psi1, True


def curvature_jacobian(result: SolveResult) -> sp.csr_array:
    """(m, n) ``sqrt(psi') w J``: the kept Jacobian with the IRLS factor ``sqrt(rho')`` replaced
    by the curvature one, so that its Gram matrix is the M-estimator information ``B``."""
    rho1, psi1 = result.robust_weights, result.robust_curvature
    ratio = np.divide(psi1, rho1, out=np.zeros_like(psi1), where=rho1 > 0)
    J = sp.csr_array(normal_equations(result).jacobian)
    return sp.csr_array((J.data * np.repeat(np.sqrt(ratio), np.diff(J.indptr)), J.indices, J.indptr), shape=J.shape)


def block_covariance(
    result: SolveResult,
    block: str,
    *,
    method: Literal["plain", "sandwich"] = "plain",
    variance: Literal["classic", "mad", "none"] = "classic",
    group_ids: np.ndarray | None = None,
    linear_solver: SpdMethod = "auto",
) -> CovarianceEstimate:
    """Covariance of ``block`` at the solution in ``result`` (other optimised blocks marginalised).

    Plain estimate ``s B^-1`` (Huber's M-estimator formula; ordinary least squares for linear
    losses), with ``B`` from :func:`robust_information` and ``s``:

    * ``"none"``: 1 (the weights are true ``1/sigma`` and there are no outliers);
    * ``"classic"``: ``[sum psi^2 / (m - n)] / mean(psi')`` with ``psi = rho' e`` the influence of
      each whitened residual ``e``; for the linear loss ``sum e^2 / (m - n)``;
    * ``"mad"``: ``(1.4826 MAD(e))^2 m / (m - n)``: robust to outliers, and right for losses
      that are quadratic on inliers (``huber`` with ``f_scale`` of a few sigma).

    The sandwich estimate ``B^-1 (sum_g s_g s_g^T) B^-1`` needs no ``s``.

    Parameters
    ----------
    result : a :class:`~lsq_calib.solver.SolveResult`; ``method="sandwich"`` and robust losses
        need it computed with ``SolverOptions(keep_jacobian=True)``.
    block : name of an optimised block.
    method : ``"plain"`` or ``"sandwich"`` (cluster-robust with ``group_ids``).
    variance : ``s`` for the plain estimate (see above).
    group_ids : (m,) independent-group labels of the residuals, in ``result.term_slices`` order.
    """
    info = normal_equations(result)
    if block not in info.block_slices:
        raise ConfigError(f"block {block!r} was not optimised; optimised: {list(info.block_slices)}")
    keep = info.block_slices[block]
    m = info.residuals.size
    B, curvature, _ = robust_information(result)
    # parameters no residual touches carry no information and take no degree of freedom
    n = int(np.count_nonzero(B.diagonal() > 0)) if sp.issparse(B) else int(np.count_nonzero(np.diag(B) > 0))
    e = result.whitened_residuals
    if variance == "none":
        scale = 1.0
    elif variance == "classic":
        psi = result.robust_weights * e
        mean_curv = float(np.mean(curvature))
        if mean_curv <= 0:
            raise DegenerateError("every residual is an outlier of the robust loss: no curvature left")
        scale = residual_variance(psi, n, method="classic") / mean_curv
    elif variance == "mad":
        scale = residual_variance(e, n, method="mad")
    else:
        raise ConfigError(f"variance must be 'classic', 'mad' or 'none', got {variance!r}")
    plain = marginal_covariance(B, keep, scale=scale, method=linear_solver)
    if method == "plain":
        return CovarianceEstimate(block, plain, "plain", scale, m - n, 0, 1.0)
    if method != "sandwich":
        raise ConfigError(f"covariance method must be 'plain' or 'sandwich', got {method!r}")
    if info.jacobian is None:
        raise ConfigError("the sandwich covariance needs the final Jacobian: solve with SolverOptions(keep_jacobian=True)")
    cov = sandwich_covariance(B, keep, info.jacobian, info.residuals, group_ids, method=linear_solver)
    n_groups = m if group_ids is None else int(np.unique(np.asarray(group_ids)).size)
    inflation = correlation_inflation(plain, cov)
    logger.info("covariance of %r: sandwich over plain variance inflation %.2f (%d groups)", block, inflation, n_groups)
    return CovarianceEstimate(block, cov, "sandwich", scale, m - n, n_groups, inflation)


@dataclass(frozen=True)
class EigenReport:
    """Eigen-analysis of a covariance in units of per-axis thresholds.

    Attributes
    ----------
    names : (k,) axis names.
    units : (k,) display units (``"deg"`` for axes given in rad).
    std : (k,) per-axis standard deviations in display units.
    thresholds : (k,) per-axis "poorly constrained" thresholds in display units.
    eigenvalues : (k,) eigenvalues of ``N = T^-1 C T^-1`` (C in display units, T = diag of the
        thresholds), descending: ``sqrt`` is the standard deviation along the direction in
        multiples of the thresholds.
    eigenvectors : (k, k) unit eigenvectors of N (columns), same order.
    displacements : (k, k) column j: the 1-sigma displacement along eigenvector j, display units.
    condition_number : ``eigenvalues[0] / eigenvalues[-1]``.
    poorly_constrained : indices of eigen-directions with ``sqrt(eigenvalue) > 1``.
    warnings : human-readable findings; empty when every direction is well constrained.
    """

    names: tuple[str, ...]
    units: tuple[str, ...]
    std: np.ndarray
    thresholds: np.ndarray
    eigenvalues: np.ndarray
    eigenvectors: np.ndarray
    displacements: np.ndarray
    condition_number: float
    poorly_constrained: tuple[int, ...]
    warnings: tuple[str, ...]

    @property
    def ok(self) -> bool:
        return not self.warnings

    def format(self) -> str:
        """A small text table for logs and the CLI."""
        lines = ["axis      std        threshold"]
        for name, unit, s, t in zip(self.names, self.units, self.std, self.thresholds):
            lines.append(f"{name:<8} {s:10.4g} {unit:<4} {t:8.3g} {unit}")
        lines.append(f"condition number {self.condition_number:.3g}")
        lines.extend(f"WARNING: {w}" for w in self.warnings)
        return "\n".join(lines)


def describe_direction(v: np.ndarray, names: Sequence[str]) -> str:
    """``+0.98 rho_x +0.20 rho_z``: the entries of unit direction ``v`` of at least 0.1, largest first."""
    order = np.argsort(-np.abs(v))
    parts = [f"{v[i]:+.2f} {names[i]}" for i in order if abs(v[i]) >= 0.1]
    return " ".join(parts)


def eigen_report(
    cov: np.ndarray,
    names: Sequence[str] | None = None,
    units: Sequence[str] | None = None,
    thresholds: Sequence[float] | None = None,
    *,
    max_condition: float = 1e8,
) -> EigenReport:
    """Per-axis standard deviations and poorly constrained directions of a covariance.

    Mixed units (metres and radians) make raw eigenvalues meaningless, so the covariance is
    first expressed in display units (radians become degrees) and divided by per-axis
    thresholds: an eigen-direction whose standard deviation exceeds 1 in those units moves the
    estimate by more than the tolerated amount, and is flagged.

    Parameters
    ----------
    cov : (k, k) covariance, e.g. of a pose block in ``[rho (m), phi (rad)]``.
    names, units : per-axis names and units (``"rad"`` axes are reported in degrees); default
        :data:`POSE_NAMES` / :data:`POSE_UNITS` for k = 6, else ``x0..`` and no unit.
    thresholds : per-axis "poorly constrained" standard deviations in display units; default
        :data:`POSE_THRESHOLDS` (5 cm, 0.5 deg) for k = 6, else 1.
    max_condition : warn when the normalised covariance is worse conditioned than this (the
        default, a 1e4 ratio of standard deviations, signals a nearly singular problem even when
        every direction is within its threshold).
    """
    C = np.asarray(cov, dtype=float)
    k = C.shape[0]
    if C.shape != (k, k) or not np.all(np.isfinite(C)):
        raise ConfigError(f"covariance must be a finite square matrix, got shape {C.shape}")
    if names is None:
        names = POSE_NAMES if k == 6 else tuple(f"x{i}" for i in range(k))
    if units is None:
        units = POSE_UNITS if k == 6 else ("",) * k
    if thresholds is None:
        thresholds = POSE_THRESHOLDS if k == 6 else (1.0,) * k
    if not (len(names) == len(units) == len(thresholds) == k):
        raise ConfigError(f"names, units and thresholds need {k} entries each")
    T = np.asarray(thresholds, dtype=float)
    if not np.all(np.isfinite(T) & (T > 0)):
        raise ConfigError("thresholds must be positive and finite")
    factors = np.array([_DISPLAY.get(u, (u, 1.0))[1] for u in units])
    disp_units = tuple(_DISPLAY.get(u, (u, 1.0))[0] for u in units)
    C_disp = C * np.outer(factors, factors)
    std = np.sqrt(np.clip(np.diag(C_disp), 0.0, None))
    N = C_disp / np.outer(T, T)
    lam, V = np.linalg.eigh(0.5 * (N + N.T))
    lam, V = lam[::-1].copy(), V[:, ::-1].copy()
    lam = np.clip(lam, 0.0, None)
    displacements = V * np.sqrt(lam)[None, :] * T[:, None]
    cond = float(lam[0] / lam[-1]) if lam[-1] > 0 else np.inf
    warnings: list[str] = []
    for i in range(k):
        if std[i] > T[i]:
            warnings.append(f"{names[i]}: standard deviation {std[i]:.3g} {disp_units[i]} exceeds {T[i]:.3g} {disp_units[i]}")
    poor = tuple(int(j) for j in np.flatnonzero(np.sqrt(lam) > 1.0))
    for j in poor:
        d = displacements[:, j]
        moves = ", ".join(f"{names[i]} {d[i]:+.3g} {disp_units[i]}" for i in np.argsort(-np.abs(V[:, j])) if abs(V[i, j]) >= 0.1)
        warnings.append(
            f"poorly constrained direction {describe_direction(V[:, j], names)} (in threshold units): "
            f"1-sigma is {np.sqrt(lam[j]):.3g}x the thresholds ({moves}); the data (motion, scene) "
            f"do not constrain it"
        )
    if cond > max_condition:
        warnings.append(
            f"normalised covariance condition number {cond:.3g} exceeds {max_condition:.3g}: direction "
            f"{describe_direction(V[:, 0], names)} is much less constrained than {describe_direction(V[:, -1], names)}"
        )
    for w in warnings:
        logger.warning("%s", w)
    return EigenReport(
        names=tuple(names),
        units=disp_units,
        std=std,
        thresholds=T,
        eigenvalues=lam,
        eigenvectors=V,
        displacements=displacements,
        condition_number=cond,
        poorly_constrained=poor,
        warnings=tuple(warnings),
    )
