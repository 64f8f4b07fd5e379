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

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from .covariance import POSE_NAMES, POSE_THRESHOLDS, curvature_jacobian, describe_direction
from .errors import DegenerateError
from .residuals.base import EXTRINSIC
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
    info = result.information
    J_curvature = curvature_jacobian(result) if info.jacobian is not None else None
    have_photo = False
    for term in terms:
        rows = result.term_slices[term.name]
        if isinstance(term.block, PhotoConsistencyResidual):
            have_photo = True
            weights = result.weights[rows] ** 2 * result.robust_curvature[rows]
            H_i, H_g = term.block.extrinsic_information(result.values, weights, min_views=4)
            H_image += H_i
            H_geometric += H_g
        elif EXTRINSIC in term.block.parameter_names and J_curvature is not None:
            J = J_curvature[rows][:, info.block_slices[EXTRINSIC]].toarray()
            H = J.T @ J
            H_image += H
            H_geometric += H
    return (H_image, H_geometric) if have_photo else None
