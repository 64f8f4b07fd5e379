"""Which directions of the extrinsic the scene geometry and motion observe at all.

The covariance (:mod:`lsq_calib.covariance`) measures how precisely the data fix the extrinsic,
and it trusts every bit of information in the residuals. Photo-consistency has information that
does not come from geometry: a far view of a texture edge reads it blurred where a near view
reads it sharp, and how that disagreement changes with the extrinsic is a signal, but not one the
model describes; its minimum lies wherever the blur disagreement is least (on a straight open
road measured 19 cm along the direction of travel, with a covariance of 8 mm there).

The check here: eliminate, besides each Gaussian's colour, a slide of its centre along its own
disc (the texture sliding along the surface), and compare the information left with the full
one, direction by direction (generalised eigenvalues ``H_geometric v = f H_image v``). A camera
translation parallel to every surface, on a drive without rotation, moves every view of every
surface point by one common slide: its fraction ``f`` is zero up to the few structures that
break the symmetry. Measured fractions (smallest of six): straight open road 5e-6 (next 5e-4);
synthetic street 5e-3; KITTI sample about 1e-2. Both matrices count only Gaussians seen in at
least 4 views (the slide takes two of a Gaussian's degrees of freedom). Terms without such a
nuisance (edge alignment) count as geometric in both.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import cast

import numpy as np
import scipy.linalg
import scipy.sparse as sp

from .covariance import POSE_NAMES, POSE_THRESHOLDS, curvature_jacobian, describe_direction, normal_equations
from .errors import ConfigError, DegenerateError
from .geometry import so3_exp
from .residuals.base import EXTRINSIC, proxy_from_values
from .residuals.photo_consistency import PhotoConsistencyResidual
from .solver import SolveResult, Term

#: Directions whose geometric fraction of the image information is below this are flagged.
MIN_GEOMETRIC_FRACTION = 1e-3
#: Fractions at or below this are taken as zero (round-off): no geometric information at all.
NO_FRACTION = 1e-12


@dataclass(frozen=True)
class GeometricSupport:
    """Generalised eigen-analysis of the geometric against the full extrinsic information.

    Attributes
    ----------
    fractions : (6,) ascending: share of the information along each direction that survives a
        texture slide along the surfaces (1: all of it is geometric, 0: none).
    directions : (6, 6) columns: unit displacement of each direction in threshold units
        (``rho / 5 cm``, ``phi / 0.5 deg``), same order.
    displacements : (6, 6) column j: the 1-sigma displacement along direction j in display units
        (m, deg) when the information a slide explains is not counted: the reported covariance's
        standard deviation along it divided by ``sqrt(fraction)`` (fractions floored at
        :data:`NO_FRACTION`; the warnings call those directions unbounded).
    unobserved : indices of directions with ``fraction < min_fraction``.
    min_fraction : the threshold used.
    """

    fractions: np.ndarray
    directions: np.ndarray
    displacements: np.ndarray
    unobserved: tuple[int, ...]
    min_fraction: float

    @property
    def warnings(self) -> list[str]:
        """One line per unobserved direction."""
        lines = []
        for j in self.unobserved:
            v, d = self.directions[:, j], self.displacements[:, j]
            moves = ", ".join(f"{POSE_NAMES[i]} {d[i]:+.3g} {'deg' if i >= 3 else 'm'}"
                              for i in np.argsort(-np.abs(v)) if abs(v[i]) >= 0.1)
            if self.fractions[j] <= NO_FRACTION:
                moves = "unbounded"
            lines.append(
                f"poorly constrained direction {describe_direction(v, POSE_NAMES)} (in threshold units) by the scene "
                f"geometry: {100 * self.fractions[j]:.2g} % of its image information survives a slide of the "
                f"texture along the surfaces (a straight drive past planar surfaces does not observe it), so "
                f"the covariance understates it; 1-sigma without that information: {moves}")
        return lines


def geometric_support(H_image: np.ndarray, H_geometric: np.ndarray, covariance: np.ndarray,
                      min_fraction: float = MIN_GEOMETRIC_FRACTION) -> GeometricSupport:
    """Fractions ``f`` of ``H_geometric v = f H_image v`` and what they mean for ``covariance``.

    Parameters
    ----------
    H_image : (6, 6) extrinsic information with per-Gaussian colours eliminated (positive definite),
        in the tangent coordinates ``[rho (m), phi (rad)]``.
    H_geometric : (6, 6) the same with the texture slide eliminated too (``<= H_image``).
    covariance : (6, 6) reported covariance of ``[rho (m), phi (rad)]``.
    min_fraction : directions whose fraction is below this are flagged.

    Raises
    ------
    DegenerateError : when ``H_image`` is singular (the comparison is undefined).
    """
    thresholds = np.asarray(POSE_THRESHOLDS, dtype=float)
    scale = np.r_[np.ones(3), np.full(3, 180.0 / np.pi)] / thresholds  # tangent -> threshold units
    H_i = H_image / np.outer(scale, scale)
    H_g = H_geometric / np.outer(scale, scale)
    H_i, H_g = 0.5 * (H_i + H_i.T), 0.5 * (H_g + H_g.T)
    eigenvalues = np.linalg.eigvalsh(H_i)
    if not (eigenvalues[-1] > 0 and eigenvalues[0] > 1e-12 * eigenvalues[-1]):
        raise DegenerateError("the image terms have no information on some direction of the extrinsic "
                              "(too few Gaussians seen in 4 or more views)")
    fractions, V = scipy.linalg.eigh(H_g, H_i)
    fractions = np.clip(fractions, 0.0, 1.0)
    V = V / np.linalg.norm(V, axis=0)
    C = np.asarray(covariance, dtype=float) * np.outer(scale, scale)
    sigma = np.sqrt(np.clip(np.einsum("ij,ik,kj->j", V, C, V), 0.0, None))  # along each unit direction
    sigma_without = sigma / np.sqrt(np.maximum(fractions, NO_FRACTION))
    displacements = V * sigma_without[None, :] * thresholds[:, None]
    unobserved = tuple(int(j) for j in np.flatnonzero(fractions < min_fraction))
    return GeometricSupport(fractions, V, displacements, unobserved, float(min_fraction))


def extrinsic_information(terms: Sequence[Term], result: SolveResult) -> tuple[np.ndarray, np.ndarray] | None:
    """``(H_image, H_geometric)`` (6, 6) of ``terms`` at ``result``, or ``None`` without photo-consistency.

    Robust weights are the curvature ones (``w^2 psi'``) of the final solve, as in the
    covariance; the other terms' extrinsic information comes from the solve's kept Jacobian
    (:func:`~lsq_calib.covariance.curvature_jacobian`).
    """
    H_image = np.zeros((6, 6))
    H_geometric = np.zeros((6, 6))
    info = normal_equations(result)
    J_curvature = curvature_jacobian(result) if info.jacobian is not None else None
    have_photo = False
    for term in terms:
        rows = result.term_slices[term.name]
        if isinstance(term.block, PhotoConsistencyResidual):
            have_photo = True
            weights = result.weights[rows] ** 2 * result.robust_curvature[rows]
            H_i, H_g = photo_consistency_information(term.block, result.values, weights, min_views=4)
            H_image += H_i
            H_geometric += H_g
        elif EXTRINSIC in term.block.parameter_names and J_curvature is not None:
            J = J_curvature[rows][:, info.block_slices[EXTRINSIC]].toarray()
            H = J.T @ J
            H_image += H
            H_geometric += H
    return (H_image, H_geometric) if have_photo else None


def photo_consistency_information(block: PhotoConsistencyResidual, values: Mapping[str, np.ndarray],
                                  row_weights: np.ndarray, min_views: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(6, 6) information of a photo-consistency block on ``T_cam_lidar``, per-Gaussian nuisances eliminated:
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
    r, jac = block.evaluate(values, True, {EXTRINSIC, "means", "colors"})
    K = len(r)
    w = np.asarray(row_weights, dtype=float).ravel()
    if w.size != K:
        raise ConfigError(f"row_weights has {w.size} entries, expected {K}")
    g = block.obs.gaussian
    views = np.bincount(g, weights=block.in_front(values).astype(float))
    w = np.where(views[g] >= min_views, w, 0.0)
    J_xi = np.asarray(jac[EXTRINSIC])
    d_colour = np.asarray(jac["colors"].sum(axis=1)).ravel()  # one entry per row: -a_t
    proxy = proxy_from_values(block.template, values)
    R_world_gaussian = so3_exp(proxy.rotations[g])
    in_plane = np.argsort(-proxy.log_scales[g], axis=1)[:, :2]
    B = np.take_along_axis(R_world_gaussian, in_plane[:, None, :], axis=2)  # (K, 3, 2)
    J_mu = cast(sp.csr_matrix, jac["means"]).tocsr()  # the block's "means" Jacobian is sparse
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
