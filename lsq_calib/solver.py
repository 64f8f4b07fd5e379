"""Block-sparse Levenberg-Marquardt that knows nothing about cameras.

Vocabulary
----------
* A :class:`ParameterBlock` is a named value (a vector, a 4x4 pose, ...) with a manifold that
  says how a tangent step ``delta`` updates it: ``retract(value, delta) -> value``. The default
  is additive (``x <- x + dx``); :data:`SE3` is the left update ``T <- exp(dx) @ T`` with
  ``dx = [rho (m), phi (rad)]`` (the package convention, see :mod:`lsq_calib.geometry`).
* A :class:`ResidualBlock` is anything with ``parameter_names`` and
  ``evaluate(values, want_jacobians, active) -> (r (m,), {name: J (m, size)})``. It returns the
  *unweighted* residual and, when asked, Jacobians (dense ``ndarray`` or ``scipy.sparse``) for
  the blocks in ``active`` only. Jacobians are with respect to the block's tangent step.
* A :class:`Term` pairs a residual block with its weight ``1/sigma`` (scalar, per-residual
  array, or a callable of the values re-evaluated at each linearisation point and held fixed
  within an LM step), a robust loss and its ``f_scale``. Weights and losses are applied in one
  place, :func:`solve`, by IRLS: whitened rows ``e = w r`` and ``w J`` are multiplied by
  ``sqrt(rho'(z))``, ``z = (e / f_scale)^2`` (see :mod:`lsq_calib.robust`).
* :func:`solve` optimises the blocks named in ``optimize`` and holds all others fixed (their
  values are returned untouched, the same objects). Call it repeatedly with different
  ``optimize`` sets for block-coordinate descent; it keeps no state between calls.

Algorithm (one LM iteration; Madsen, Nielsen & Tingleff, "Methods for non-linear least squares
problems", 2004, sections 3.2-3.3)::

    cost      F(x)  = sum_terms 0.5 f^2 sum rho(z)
    normal eq (H + lambda D) dx = -g,   H = Jw^T Jw,  g = Jw^T ew   (IRLS-weighted)
    D         = clip(diag(H), min_diagonal, max_diagonal)            (Marquardt scaling)
    gain      ratio = (F(x) - F(retract(x, dx))) / (-(g^T dx + 0.5 dx^T H dx))
    accept    if ratio > min_step_quality;  lambda update by Nielsen's rule (eq. 3.16) or by
              fixed factors.

With ``schur_block`` set, the other optimised blocks ``o`` are eliminated (Schur complement,
e.g. Triggs et al., "Bundle adjustment - a modern synthesis", section 6.1)::

    S dx_s = -(g_s - H_so H_oo^-1 g_o),   S = H_ss - H_so H_oo^-1 H_os
    dx_o   = -H_oo^-1 (g_o + H_os dx_s)

``H_oo`` is factorised by :func:`factorize_spd`, which exploits diagonal and block-diagonal
structure (found from the sparsity pattern) and otherwise uses a supernodal sparse Cholesky
(CHOLMOD, through the optional cvxopt), sparse LU (SuperLU with a symmetric ordering) or
Jacobi-preconditioned CG.

Stopping rules follow ``scipy.optimize.least_squares`` (``method="trf"``): ``gtol`` on
``||g||_inf``, ``ftol`` on ``dF < ftol F`` with ``ratio > 0.25``, ``xtol`` on
``||dx|| < xtol (xtol + ||x||)``; status codes and messages are in :data:`STATUS_MESSAGES`.
A rule in units can stop a run earlier: consecutive accepted steps that turn and move one SE(3)
block (``SolverOptions.step_block``) by less than a stated angle and distance while the cost
falls by less than a stated fraction.
"""
from __future__ import annotations

import importlib.util
import logging
import time
from collections.abc import Callable, Mapping, Sequence
from collections.abc import Set as AbstractSet
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Literal, Protocol, TypeAlias, TypeGuard, cast, runtime_checkable

import numba as nb
import numpy as np
import scipy.linalg
import scipy.sparse as sp
import scipy.sparse.csgraph
import scipy.sparse.linalg

from lsq_calib.errors import ConfigError, DivergedError
from lsq_calib.geometry import se3_exp, se3_log
from lsq_calib.robust import Loss, check_loss, curvature_weights, evaluate_loss

logger = logging.getLogger(__name__)

Jacobian: TypeAlias = np.ndarray | sp.sparray | sp.spmatrix
WeightSpec: TypeAlias = float | np.ndarray | Callable[[Mapping[str, np.ndarray]], float | np.ndarray]

STATUS_MESSAGES: Mapping[int, str] = MappingProxyType(
    {
        -1: "Improper input parameters.",
        0: "The maximum number of iterations is exceeded.",
        1: "`gtol` termination condition is satisfied.",
        2: "`ftol` termination condition is satisfied.",
        3: "`xtol` termination condition is satisfied.",
        4: "Both `ftol` and `xtol` termination conditions are satisfied.",
        5: "The step of `step_block` and the relative cost decrease stayed below their tolerances.",
    }
)
"""Status code -> message, in scipy's vocabulary (5 is ours: the unit-tolerance rule of
:class:`SolverOptions`). ``solve`` raises :class:`ConfigError` on improper input instead of
returning -1; the code is listed so the table matches scipy's."""

# factorize_spd eliminates up to _MAX_DENSE_ROWS rows with more than this fraction of nonzeros first.
_DENSE_ROW_FRACTION = 0.05
_MAX_DENSE_ROWS = 256

# Dense Jacobians wider than this are converted to sparse on intake, so that products with
# them never create large dense matrices.
_DENSE_MAX_COLUMNS = 64


# --------------------------------------------------------------------------------------------
# Parameter blocks and manifolds
# --------------------------------------------------------------------------------------------
class Manifold(Protocol):
    """How a block's value is updated by a tangent step."""

    def tangent_size(self, value: np.ndarray) -> int:
        """Dimension of the tangent step for ``value``."""
        ...

    def retract(self, value: np.ndarray, delta: np.ndarray) -> np.ndarray:
        """New value after the tangent step ``delta`` (tangent_size,); must not modify ``value``."""
        ...

    def norm(self, value: np.ndarray) -> float:
        """Size of ``value`` in tangent units, used by the ``xtol`` rule."""
        ...


@dataclass(frozen=True)
class Euclidean:
    """Additive update ``x <- x + dx`` of an array of any shape (dx is its ravelled step)."""

    def tangent_size(self, value: np.ndarray) -> int:
        return int(value.size)

    def retract(self, value: np.ndarray, delta: np.ndarray) -> np.ndarray:
        return value + delta.reshape(value.shape)

    def norm(self, value: np.ndarray) -> float:
        return float(np.linalg.norm(value))


@dataclass(frozen=True)
class SE3Left:
    """Left update of a 4x4 rigid transform: ``T <- exp(dx) @ T``, ``dx = [rho (m), phi (rad)]``."""

    def tangent_size(self, value: np.ndarray) -> int:
        return 6

    def retract(self, value: np.ndarray, delta: np.ndarray) -> np.ndarray:
        return se3_exp(delta) @ value

    def norm(self, value: np.ndarray) -> float:
        return float(np.linalg.norm(se3_log(value)))


@dataclass(frozen=True)
class SE3LeftRotation:
    """The rotation part of the left update: ``T <- exp([0, phi]) @ T``, ``dx = phi`` (rad).

    ``T_cam_lidar`` then turns about the camera centre (the LiDAR origin's direction changes,
    the camera centre in the LiDAR frame does not). The Jacobians are the last three columns of
    the :class:`SE3Left` ones (:class:`lsq_calib.residuals.base.TangentColumns`).
    """

    def tangent_size(self, value: np.ndarray) -> int:
        return 3

    def retract(self, value: np.ndarray, delta: np.ndarray) -> np.ndarray:
        return se3_exp(np.r_[np.zeros(3), delta]) @ value

    def norm(self, value: np.ndarray) -> float:
        return float(np.linalg.norm(se3_log(value)[3:]))


EUCLIDEAN = Euclidean()
SE3 = SE3Left()
SE3_ROTATION = SE3LeftRotation()


@dataclass(frozen=True, eq=False)
class ParameterBlock:
    """A named parameter value and the manifold its steps live on.

    Parameters
    ----------
    name : key used by residual blocks and in ``optimize``.
    value : the current value (float array; a (4, 4) transform for :data:`SE3`).
    manifold : update rule; additive by default.
    """

    name: str
    value: np.ndarray
    manifold: Manifold = EUCLIDEAN

    def __post_init__(self) -> None:
        value = np.asarray(self.value, dtype=float)
        if isinstance(self.manifold, (SE3Left, SE3LeftRotation)) and value.shape != (4, 4):
            raise ConfigError(f"parameter block {self.name!r}: an SE(3) block needs a (4, 4) value, got {value.shape}")
        object.__setattr__(self, "value", value)

    @property
    def size(self) -> int:
        """Tangent dimension (number of columns of a Jacobian with respect to this block)."""
        return self.manifold.tangent_size(self.value)

    def retract(self, delta: np.ndarray) -> ParameterBlock:
        """A copy of this block moved by the tangent step ``delta`` (size,)."""
        return replace(self, value=self.manifold.retract(self.value, np.asarray(delta, dtype=float)))

    @classmethod
    def se3(cls, name: str, T: np.ndarray) -> ParameterBlock:
        """An SE(3) block with the left update ``T <- exp(dx) @ T``."""
        return cls(name, T, SE3)

    @classmethod
    def se3_rotation(cls, name: str, T: np.ndarray) -> ParameterBlock:
        """An SE(3) block whose steps only rotate it: ``T <- exp([0, phi]) @ T``."""
        return cls(name, T, SE3_ROTATION)


# --------------------------------------------------------------------------------------------
# Residual blocks and terms
# --------------------------------------------------------------------------------------------
@runtime_checkable
class ResidualBlock(Protocol):
    """A residual function of some parameter blocks (see the module docstring)."""

    parameter_names: tuple[str, ...]

    def evaluate(
        self, values: Mapping[str, np.ndarray], want_jacobians: bool, active: AbstractSet[str]
    ) -> tuple[np.ndarray, Mapping[str, Jacobian]]:
        """Unweighted residuals (m,) and, if ``want_jacobians``, ``{name: (m, size)}`` for ``active``."""
        ...


@dataclass(frozen=True, eq=False)
class FunctionBlock:
    """A residual block made of two plain functions; handy for small problems and tests.

    Parameters
    ----------
    parameter_names : the blocks the residual depends on.
    fun : ``fun(values) -> (m,)`` unweighted residuals.
    jac : ``jac(values, active) -> {name: (m, size)}`` for the names in ``active``.
    """

    parameter_names: tuple[str, ...]
    fun: Callable[[Mapping[str, np.ndarray]], np.ndarray]
    jac: Callable[[Mapping[str, np.ndarray], AbstractSet[str]], Mapping[str, Jacobian]]

    def evaluate(
        self, values: Mapping[str, np.ndarray], want_jacobians: bool, active: AbstractSet[str]
    ) -> tuple[np.ndarray, Mapping[str, Jacobian]]:
        r = self.fun(values)
        return r, (self.jac(values, active) if want_jacobians and active else {})


@dataclass(frozen=True, eq=False)
class Term:
    """A residual block with its weight, robust loss and loss scale.

    Parameters
    ----------
    block : the residual block.
    weight : ``1/sigma`` in the residual's units: a scalar, an (m,) array, or a callable
        ``weight(values) -> scalar or (m,)`` re-evaluated at every linearisation point and held
        fixed within an LM step (e.g. a visibility mask).
    loss : robust loss name or callable (:mod:`lsq_calib.robust`).
    f_scale : soft inlier threshold of the loss, in whitened units (multiples of sigma).
    name : label in logs and results; defaults to ``term<i>``.
    """

    block: ResidualBlock
    weight: WeightSpec = 1.0
    loss: Loss = "linear"
    f_scale: float = 1.0
    name: str = ""


# --------------------------------------------------------------------------------------------
# Options and results
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SolverOptions:
    """Settings of :func:`solve` (defaults live here only).

    Attributes
    ----------
    max_iterations : maximum number of LM iterations (trial steps, accepted or not).
    ftol, xtol, gtol : scipy's tolerances (see the module docstring); 0 disables a rule.
    initial_lambda : initial damping, relative to ``diag(H)`` when ``damping="marquardt"``.
    lambda_rule : ``"nielsen"`` (lambda *= max(1/3, 1 - (2 ratio - 1)^3) on success, *= nu,
        nu *= 2 on failure) or ``"fixed"`` (*= lambda_down on success, *= lambda_up on failure).
    lambda_up, lambda_down : factors of the ``"fixed"`` rule.
    lambda_min, lambda_max : clamp of lambda.
    damping : ``"marquardt"`` (D = clipped diag(H)) or ``"levenberg"`` (D = I).
    min_diagonal, max_diagonal : clip of ``diag(H)`` in D (a floor keeps unobserved parameters
        damped).
    min_step_quality : a step is accepted when the gain ratio exceeds this.
    linear_solver : ``"auto"`` (dense Cholesky for small systems, else structure-aware sparse),
        ``"dense"``, ``"cholmod"``, ``"splu"`` or ``"cg"`` (Jacobi-preconditioned); applies to ``H_oo`` when
        ``schur_block`` is set, else to the whole system. ``"cgnr"`` is matrix-free: CG on the
        normal equations with products ``Jw^T (Jw v)``, never forming ``H`` (for very many
        parameters coupled by overlapping residuals, e.g. Gaussian geometry; no ``schur_block``;
        the result's ``information.H`` is then ``None``).
    dense_max_size : ``"auto"`` uses dense Cholesky up to this many unknowns.
    cg_rtol, cg_maxiter : CG settings.
    block_diagonal_max : largest diagonal block size that ``"auto"`` inverts block by block.
    schur_block : name of a small optimised block to keep; all other optimised blocks are
        eliminated by the Schur complement in each step.
    keep_jacobian : store the final whitened, IRLS-weighted Jacobian in the result (needed by
        the sandwich covariance); costs memory ~ nnz(J).
    max_step_extension : after an accepted step along which the cost fell faster than the
        quadratic model predicted (IRLS weights overstate a robust loss's curvature, so its steps
        come out short and convergence is linear), also try the step lengthened to the minimum of
        the parabola through the two costs and the slope, at most this many times longer
        (1: never); one more evaluation, kept only when it is lower.
    step_block : an optimised SE(3) block (tangent ``[rho (m), phi (rad)]``) whose step the
        unit-tolerance rule measures (``None``: no such rule).
    step_rotation_deg, step_translation_m, step_relative_cost : the rule's tolerances. An accepted
        step whose rotation ``|phi|`` and translation ``|rho|`` of ``step_block`` and relative cost
        decrease ``dF / F`` are all below them counts; ``step_patience`` such steps in a row stop
        the run (status 5). A rejected step resets the count: its damped, shortened step says
        nothing about the minimum being reached.
    final_linearisation : linearise the final point (Jacobians, gradient, ``result.information``).
        ``False``: a run that ends on an accepted step (its last allowed iteration, or a stopping
        rule met by it) ends on that step's trial evaluation (residuals with the weights of the
        previous linearisation) and ``result.information`` is ``None``; for stages whose normal
        equations nobody reads, where the Jacobians there would cost as much as the rest of an
        iteration.
    """

    max_iterations: int = 100
    ftol: float = 1e-8
    xtol: float = 1e-8
    gtol: float = 1e-8
    initial_lambda: float = 1e-3
    lambda_rule: Literal["nielsen", "fixed"] = "nielsen"
    lambda_up: float = 10.0
    lambda_down: float = 0.1
    lambda_min: float = 1e-12
    lambda_max: float = 1e16
    damping: Literal["marquardt", "levenberg"] = "marquardt"
    min_diagonal: float = 1e-6
    max_diagonal: float = 1e32
    min_step_quality: float = 1e-3
    linear_solver: Literal["auto", "dense", "cholmod", "splu", "cg", "cgnr"] = "auto"
    dense_max_size: int = 500
    cg_rtol: float = 1e-10
    cg_maxiter: int | None = None
    block_diagonal_max: int = 64
    schur_block: str | None = None
    keep_jacobian: bool = False
    max_step_extension: float = 1.0
    step_block: str | None = None
    step_rotation_deg: float = 0.0
    step_translation_m: float = 0.0
    step_relative_cost: float = 0.0
    step_patience: int = 2
    final_linearisation: bool = True

    def validate(self) -> None:
        """Raise ConfigError on an inconsistent setting."""
        if self.max_iterations < 0:
            raise ConfigError(f"max_iterations must be >= 0, got {self.max_iterations}")
        for name in ("ftol", "xtol", "gtol"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {v}")
        if not (0 < self.lambda_min <= self.initial_lambda <= self.lambda_max):
            raise ConfigError(
                f"need 0 < lambda_min <= initial_lambda <= lambda_max, got {self.lambda_min}, "
                f"{self.initial_lambda}, {self.lambda_max}"
            )
        if not (self.lambda_up > 1 and 0 < self.lambda_down < 1):
            raise ConfigError(f"need lambda_up > 1 and 0 < lambda_down < 1, got {self.lambda_up}, {self.lambda_down}")
        if self.lambda_rule not in ("nielsen", "fixed"):
            raise ConfigError(f"lambda_rule must be 'nielsen' or 'fixed', got {self.lambda_rule!r}")
        if self.damping not in ("marquardt", "levenberg"):
            raise ConfigError(f"damping must be 'marquardt' or 'levenberg', got {self.damping!r}")
        if self.linear_solver not in ("auto", "dense", "cholmod", "splu", "cg", "cgnr"):
            raise ConfigError(f"linear_solver must be auto, dense, cholmod, splu, cg or cgnr, got {self.linear_solver!r}")
        if self.linear_solver == "cholmod" and not cholmod_available():
            raise ConfigError('linear_solver "cholmod" needs cvxopt: pip install "lsq_calib[cholmod]"')
        if self.linear_solver == "cgnr" and self.schur_block is not None:
            raise ConfigError("linear_solver 'cgnr' (matrix-free) cannot be combined with schur_block")
        if not (0 < self.min_diagonal <= self.max_diagonal):
            raise ConfigError("need 0 < min_diagonal <= max_diagonal")
        for name in ("step_rotation_deg", "step_translation_m", "step_relative_cost"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0, got {v}")
        if not (np.isfinite(self.max_step_extension) and self.max_step_extension >= 1):
            raise ConfigError(f"max_step_extension must be a finite number >= 1, got {self.max_step_extension}")
        if self.keep_jacobian and not self.final_linearisation:
            raise ConfigError("keep_jacobian needs final_linearisation: the kept Jacobian is the final point's")
        if self.step_patience < 1:
            raise ConfigError(f"step_patience must be >= 1, got {self.step_patience}")


@dataclass(frozen=True)
class IterationRecord:
    """One LM iteration: the linearisation cost, the trial and what happened to it."""

    iteration: int
    cost: float
    trial_cost: float
    step_norm: float
    lambda_: float
    ratio: float
    accepted: bool
    gradient_norm: float


@dataclass(frozen=True)
class NormalEquations:
    """Gauss-Newton information at the final point, in the order of ``optimize``.

    Attributes
    ----------
    H : (n, n) CSR ``Jw^T Jw`` (IRLS-weighted, undamped); ``None`` after a matrix-free solve.
    g : (n,) gradient ``Jw^T ew`` of the robust cost.
    block_slices : optimised block name -> its columns.
    jacobian : (m, n) CSR whitened, IRLS-weighted Jacobian ``Jw`` (only with ``keep_jacobian``).
    residuals : (m,) whitened, IRLS-weighted residuals ``ew = sqrt(rho') w r``.
    """

    H: sp.csr_array | None
    g: np.ndarray
    block_slices: Mapping[str, slice]
    jacobian: sp.csr_array | None
    residuals: np.ndarray

    @property
    def n_parameters(self) -> int:
        return int(self.g.size)


@dataclass(frozen=True)
class SolveResult:
    """What :func:`solve` returns.

    Attributes
    ----------
    values : block name -> final value (fixed blocks: the very objects passed in).
    blocks : block name -> :class:`ParameterBlock` with the final value.
    optimized : names of the optimised blocks, in column order.
    status, message, success : scipy-style outcome (:data:`STATUS_MESSAGES`; success: status > 0).
    cost, initial_cost : robust cost ``sum 0.5 f^2 rho`` at the end and at the start.
    cost_history : cost at the start and after every accepted step.
    n_iterations : LM iterations done (trial steps).
    n_evaluations, n_jacobian_evaluations : residual and Jacobian evaluations.
    iterations : per-iteration records.
    information : normal equations at the final point (``None`` when
        ``SolverOptions.final_linearisation`` was off and the run ended on an accepted step).
    residuals : (m,) final unweighted residuals of all terms, concatenated.
    weights : (m,) ``1/sigma`` used for them.
    robust_weights : (m,) IRLS weights ``rho'(z)``.
    robust_curvature : (m,) ``rho'(z) + 2 z rho''(z)`` (``psi'``, for M-estimator covariances).
    term_slices : term name -> its rows in the three arrays above.
    term_costs : term name -> its final robust cost.
    wall_time_s : seconds spent in solve.
    """

    values: Mapping[str, np.ndarray]
    blocks: Mapping[str, ParameterBlock]
    optimized: tuple[str, ...]
    status: int
    message: str
    success: bool
    cost: float
    initial_cost: float
    cost_history: tuple[float, ...]
    n_iterations: int
    n_evaluations: int
    n_jacobian_evaluations: int
    iterations: tuple[IterationRecord, ...]
    information: NormalEquations | None
    residuals: np.ndarray
    weights: np.ndarray
    robust_weights: np.ndarray
    robust_curvature: np.ndarray
    term_slices: Mapping[str, slice]
    term_costs: Mapping[str, float]
    wall_time_s: float

    @property
    def whitened_residuals(self) -> np.ndarray:
        """(m,) ``w r`` (before the robust weights)."""
        return self.weights * self.residuals


# --------------------------------------------------------------------------------------------
# Linear algebra
# --------------------------------------------------------------------------------------------
SpdSolve: TypeAlias = Callable[[np.ndarray], np.ndarray]
SpdMethod: TypeAlias = Literal["auto", "dense", "cholmod", "splu", "cg"]


def _issparse(A: object) -> TypeGuard[sp.sparray | sp.spmatrix]:
    """:func:`scipy.sparse.issparse` as a type guard (scipy's own returns a plain bool)."""
    return sp.issparse(A)


def _block_diagonal_solver(A: sp.csr_array, labels: np.ndarray, n_comp: int) -> SpdSolve:
    """Invert the dense diagonal blocks of a block-diagonal sparse matrix, batched by block size."""
    n = A.shape[0]
    sizes = np.bincount(labels, minlength=n_comp)
    order = np.argsort(labels, kind="stable")
    start = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    pos = np.empty(n, dtype=np.int64)
    pos[order] = np.arange(n) - start[labels[order]]
    coo = A.tocoo()
    rows, cols, vals = coo.row, coo.col, coo.data
    groups: list[tuple[np.ndarray, np.ndarray]] = []  # (node indices (nc, s), inverse blocks (nc, s, s))
    for s in np.unique(sizes):
        comps = np.flatnonzero(sizes == s)
        slot = np.full(n_comp, -1, dtype=np.int64)
        slot[comps] = np.arange(comps.size)
        nodes = order[start[comps][:, None] + np.arange(s)[None, :]]
        blocks = np.zeros((comps.size, s, s))
        sel = slot[labels[rows]] >= 0
        blocks[slot[labels[rows[sel]]], pos[rows[sel]], pos[cols[sel]]] = vals[sel]
        inv = np.linalg.inv(blocks)
        if not np.all(np.isfinite(inv)):
            raise np.linalg.LinAlgError("singular diagonal block")
        groups.append((nodes, inv))

    def solve_fn(B: np.ndarray) -> np.ndarray:
        B2 = B.reshape(n, -1)
        out = np.empty_like(B2, dtype=float)
        for nodes, inv in groups:
            out[nodes] = inv @ B2[nodes]
        return out.reshape(B.shape)

    return solve_fn


def factorize_spd(
    A: np.ndarray | sp.sparray | sp.spmatrix,
    method: SpdMethod = "auto",
    *,
    block_diagonal_max: int = 64,
    dense_max_size: int = 500,
    cg_rtol: float = 1e-10,
    cg_maxiter: int | None = None,
    peel_dense_rows: bool = True,
) -> tuple[SpdSolve, str]:
    """Factorise a symmetric positive-definite matrix once and return a solver for ``A X = B``.

    Parameters
    ----------
    A : (n, n) SPD matrix, dense or sparse.
    method : ``"auto"``: dense Cholesky when ``A`` is dense; for sparse ``A`` a diagonal solve
        if it is diagonal, batched dense inverses if the sparsity graph's connected components
        are all at most ``block_diagonal_max`` large, else dense Cholesky up to
        ``dense_max_size`` unknowns and CHOLMOD's supernodal Cholesky above when cvxopt is
        installed (:func:`cholmod_available`; about 3x faster than SuperLU on colours coupled by
        shared pixels), SuperLU otherwise. For ``"auto"``, ``"cholmod"`` and ``"splu"``, a few
        dense rows (an "arrow", e.g. pose or exposure parameters seen by most residuals) are
        first eliminated by a Schur complement, so that the rest keeps its structure and the
        sparse ordering does not choke on them (kind ``"arrow+<inner kind>"``).
    peel_dense_rows : allow that elimination. ``"dense"``, ``"cholmod"``,
        ``"splu"`` and ``"cg"`` force a method.

    Returns
    -------
    solve : ``solve(B)`` for B (n,) or (n, r).
    kind : which method was used (``"dense"``, ``"diagonal"``, ``"block_diagonal"``, ``"cholmod"``,
        ``"splu"``, ``"cg"``).

    Raises
    ------
    numpy.linalg.LinAlgError : when ``A`` is singular or not positive definite.
    """
    if method == "dense" or (method == "auto" and not sp.issparse(A)):
        return _dense_solver(A)
    A = sp.csr_array(A)
    A.sum_duplicates()
    if method == "cg":
        return _cg_solver(A, cg_rtol, cg_maxiter), "cg"
    if method == "auto":
        structured = _structured_solver(A, block_diagonal_max, dense_max_size)
        if structured is not None:
            return structured
    if method in ("auto", "cholmod", "splu") and peel_dense_rows:
        dense_rows = _dense_rows(A, block_diagonal_max)
        if dense_rows is not None:
            return _arrow_solver(
                A, dense_rows, method, block_diagonal_max=block_diagonal_max, dense_max_size=dense_max_size
            )
    if method == "cholmod" or (method == "auto" and cholmod_available()):
        return _cholmod_solver(A), "cholmod"
    try:
        lu = scipy.sparse.linalg.splu(
            A.tocsc(), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0, options={"SymmetricMode": True}
        )
    except RuntimeError as exc:  # SuperLU reports exact singularity this way
        raise np.linalg.LinAlgError(str(exc)) from exc
    return lu.solve, "splu"


def cholmod_available() -> bool:
    """Whether cvxopt (CHOLMOD) is installed: ``pip install "lsq_calib[cholmod]"``. It is optional
    because cvxopt is GPL-3 licensed; without it ``"auto"`` uses SuperLU."""
    return importlib.util.find_spec("cvxopt") is not None


def _cholmod_solver(A: sp.csr_array) -> SpdSolve:
    """CHOLMOD's sparse Cholesky ``L L^T`` of the lower triangle (AMD ordering, supernodal)."""
    if not cholmod_available():
        raise ConfigError('the linear solver "cholmod" needs cvxopt: pip install "lsq_calib[cholmod]"')
    from cvxopt import cholmod, matrix, spmatrix

    n = A.shape[0]
    upper = sp.triu(A, format="csr")  # A is symmetric: the rows of its upper triangle are the
    upper.sort_indices()              # columns of its lower one, so (indices, row) are (i >= j, j)
    row = np.repeat(np.arange(n, dtype=np.int64), np.diff(upper.indptr))
    M = spmatrix(matrix(upper.data.astype(float)), matrix(upper.indices.astype(np.int64)), matrix(row), (n, n))
    try:
        factor = cholmod.symbolic(M, uplo="L")
        cholmod.numeric(M, factor)
    except ArithmeticError as exc:  # raised with the column at which the factorisation broke down
        raise np.linalg.LinAlgError(f"not positive definite (CHOLMOD stopped at column {exc})") from exc

    def cholmod_solve(B: np.ndarray) -> np.ndarray:
        X = matrix(np.asarray(B, dtype=float).reshape(n, -1))
        cholmod.solve(factor, X)
        return np.array(X).reshape(B.shape)

    return cholmod_solve


def _dense_solver(A: np.ndarray | sp.sparray | sp.spmatrix) -> tuple[SpdSolve, str]:
    """Dense Cholesky."""
    dense = A.toarray() if _issparse(A) else np.asarray(A, dtype=float)
    factor = scipy.linalg.cho_factor(dense, lower=True, check_finite=False)
    return (lambda B: scipy.linalg.cho_solve(factor, B, check_finite=False)), "dense"


def _positive_diagonal(A: sp.csr_array) -> np.ndarray:
    diag = A.diagonal()
    if np.any(diag <= 0):
        raise np.linalg.LinAlgError("non-positive diagonal entry in an SPD system")
    return diag


def _cg_solver(A: sp.csr_array, cg_rtol: float, cg_maxiter: int | None) -> SpdSolve:
    """Jacobi-preconditioned conjugate gradients, one right-hand side at a time."""
    n = A.shape[0]
    diag = _positive_diagonal(A)
    precond = scipy.sparse.linalg.LinearOperator((n, n), matvec=lambda v: v / diag, dtype=float)

    def cg_solve(B: np.ndarray) -> np.ndarray:
        B2 = B.reshape(n, -1)
        out = np.empty_like(B2, dtype=float)
        for j in range(B2.shape[1]):
            x, info = scipy.sparse.linalg.cg(A, B2[:, j], rtol=cg_rtol, maxiter=cg_maxiter, M=precond)
            if info != 0:
                # An inexact step is fine for LM (the gain ratio judges it); say so quietly.
                logger.debug("CG did not reach rtol=%g in %s iterations", cg_rtol, info)
            out[:, j] = x
        return out.reshape(B.shape)

    return cg_solve


def _structured_solver(A: sp.csr_array, block_diagonal_max: int, dense_max_size: int
                       ) -> tuple[SpdSolve, str] | None:
    """A diagonal, block-diagonal or small dense solve when ``A``'s structure allows one, else ``None``."""
    n = A.shape[0]
    coo = A.tocoo()
    offdiag = (coo.row != coo.col) & (coo.data != 0)
    if not np.any(offdiag):
        inv_diag = 1.0 / _positive_diagonal(A)
        return (lambda B: B * inv_diag.reshape((n,) + (1,) * (B.ndim - 1))), "diagonal"
    n_comp, labels = scipy.sparse.csgraph.connected_components(A, directed=False)
    if np.bincount(labels).max() <= block_diagonal_max:
        return _block_diagonal_solver(A, labels, n_comp), "block_diagonal"
    if n <= dense_max_size:
        return _dense_solver(A)
    return None


def _dense_rows(A: sp.csr_array, block_diagonal_max: int) -> np.ndarray | None:
    """The few dense rows of an arrow matrix, or ``None`` when it has none worth peeling."""
    n = A.shape[0]
    row_nnz = np.diff(A.indptr)
    # dense relative to the matrix, or to its typical row (per-frame exposures seen by
    # thousands of otherwise uncoupled colours: SuperLU took minutes on that arrow)
    typical = float(np.median(row_nnz)) if n else 0.0
    dense_rows = np.flatnonzero(row_nnz > max(block_diagonal_max, min(_DENSE_ROW_FRACTION * n, 50.0 * typical)))
    if 0 < dense_rows.size <= _MAX_DENSE_ROWS and dense_rows.size < n // 2:
        return dense_rows
    return None


def _arrow_solver(
    A: sp.csr_array, dense_rows: np.ndarray, method: SpdMethod, *, block_diagonal_max: int, dense_max_size: int
) -> tuple[SpdSolve, str]:
    """Solve with dense rows/columns ``d`` eliminated last: ``S = A_dd - A_rd^T A_rr^-1 A_rd``.

    ``A`` is symmetric, so ``A_rd`` is read from the few dense rows (cheap CSR row slices). When
    ``A_rr`` is diagonal (per-Gaussian colours coupled only through per-frame exposures) it is
    never sliced out and ``A_rd`` stays sparse: on a 270k-unknown system with 40 dense rows the
    dense ``A_rd`` path spent about a second per factorisation on 86 MB temporaries.
    """
    n = A.shape[0]
    mask = np.ones(n, dtype=bool)
    mask[dense_rows] = False
    rest = np.flatnonzero(mask)
    A_d = A[dense_rows]  # (d, n) rows
    A_dd = A_d[:, dense_rows].toarray()
    A_dr = sp.csr_array(A_d[:, rest])  # (d, r) = A_rd^T
    coo = A.tocoo()
    in_rest = mask[coo.row] & mask[coo.col]
    if not np.any(in_rest & (coo.row != coo.col) & (coo.data != 0)):
        diag = A.diagonal()[rest]
        if np.any(diag <= 0):
            raise np.linalg.LinAlgError("non-positive diagonal entry in an SPD system")
        inv_diag = 1.0 / diag
        X = sp.csr_array(A_dr.multiply(inv_diag[None, :]).T)  # (r, d) sparse A_rr^-1 A_rd

        def solve_diagonal(B: np.ndarray) -> np.ndarray:
            return B * inv_diag[:, None]

        solve_rr: SpdSolve = solve_diagonal
        inner = "diagonal"
        S = A_dd - (A_dr @ X).toarray()
    else:
        A_rr = A[rest][:, rest]
        solve_rr, inner = factorize_spd(
            A_rr, method, block_diagonal_max=block_diagonal_max, dense_max_size=dense_max_size, peel_dense_rows=False
        )
        X = np.asarray(solve_rr(A_dr.T.toarray())).reshape(rest.size, dense_rows.size)
        S = A_dd - A_dr @ X
    factor = scipy.linalg.cho_factor(0.5 * (S + S.T), lower=True, check_finite=False)

    def solve_fn(B: np.ndarray) -> np.ndarray:
        B2 = B.reshape(n, -1)
        y = np.asarray(solve_rr(B2[rest])).reshape(rest.size, -1)
        x_d = scipy.linalg.cho_solve(factor, B2[dense_rows] - A_dr @ y, check_finite=False)
        out = np.empty_like(B2, dtype=float)
        out[dense_rows] = x_d
        out[rest] = y - X @ x_d
        return out.reshape(B.shape)

    return solve_fn, f"arrow+{inner}"


def _tmul(A: Jacobian, B: Jacobian) -> np.ndarray | sp.csr_array:
    """``A^T B`` for dense or CSR operands; dense whenever one operand is dense."""
    a_sparse, b_sparse = sp.issparse(A), sp.issparse(B)
    if a_sparse and b_sparse:
        return sp.csr_array(A.T @ B)
    if a_sparse:
        return np.asarray(A.T @ B)
    if b_sparse:
        return np.asarray(B.T @ A).T
    return A.T @ B


def _add_block(acc: np.ndarray | sp.csr_array | None, new: np.ndarray | sp.csr_array) -> np.ndarray | sp.csr_array:
    if acc is None:
        return new
    if sp.issparse(acc) and sp.issparse(new):
        return sp.csr_array(acc + new)
    dense_acc = acc.toarray() if _issparse(acc) else acc
    dense_new = new.toarray() if _issparse(new) else new
    return dense_acc + dense_new


@nb.njit(cache=True)
def _column_sq_sums(indices: np.ndarray, data: np.ndarray, n_cols: int) -> np.ndarray:
    """(n_cols,) ``sum_rows A_ij^2`` from CSR arrays."""
    out = np.zeros(n_cols)
    for p in range(indices.size):
        out[indices[p]] += data[p] * data[p]
    return out


@nb.njit(cache=True)
def _scaled_row_data(indptr: np.ndarray, data: np.ndarray, s: np.ndarray) -> np.ndarray:
    """CSR ``data`` with row ``i``'s entries times ``s[i]`` (a new array)."""
    out = np.empty_like(data)
    for i in range(indptr.size - 1):
        for p in range(indptr[i], indptr[i + 1]):
            out[p] = data[p] * s[i]
    return out


def _scale_rows(J: Jacobian, s: np.ndarray) -> Jacobian:
    """``diag(s) @ J`` without modifying ``J``; CSR stays CSR (sharing ``J``'s index arrays)."""
    if sp.issparse(J):
        csr = sp.csr_array(J)
        data = _scaled_row_data(csr.indptr, csr.data.astype(float, copy=False), np.asarray(s, dtype=float))
        out = sp.csr_array(csr.shape)  # filled in place: the constructor would check and may copy the indices
        out.data, out.indices, out.indptr = data, csr.indices, csr.indptr
        return out
    return J * s[:, None]


# --------------------------------------------------------------------------------------------
# The solver
# --------------------------------------------------------------------------------------------
@dataclass
class _Linearisation:
    """Everything known at one linearisation point (internal, mutable)."""

    cost: float
    term_costs: list[float]
    r: list[np.ndarray]
    w: list[np.ndarray]
    irls: list[np.ndarray]
    g: np.ndarray | None = None
    H_blocks: dict[tuple[int, int], np.ndarray | sp.csr_array] = field(default_factory=dict)
    H_diag: np.ndarray | None = None  # diag(H), kept by matrix-free ("cgnr") linearisations
    Jw: list[dict[int, Jacobian]] = field(default_factory=list)


class _CompiledProblem:
    """The compiled view of one ``solve`` call: names, sizes, column offsets, term bookkeeping."""

    def __init__(
        self,
        terms: Sequence[Term],
        blocks: Mapping[str, ParameterBlock],
        optimize: Sequence[str],
        options: SolverOptions,
    ) -> None:
        self.terms = list(terms)
        self.options = options
        self.optimize = tuple(optimize)
        if len(set(self.optimize)) != len(self.optimize):
            raise ConfigError(f"optimize names a block twice: {list(self.optimize)}")
        for name in self.optimize:
            if name not in blocks:
                raise ConfigError(f"optimize names unknown parameter block {name!r}; known: {sorted(blocks)}")
        self.sizes = [blocks[name].size for name in self.optimize]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)]).astype(int)
        self.n = int(self.offsets[-1])
        self.index = {name: i for i, name in enumerate(self.optimize)}
        if options.schur_block is not None and options.schur_block not in self.index:
            raise ConfigError(f"schur_block {options.schur_block!r} is not among the optimised blocks {list(self.optimize)}")
        if options.step_block is not None and options.step_block not in self.index:
            raise ConfigError(f"step_block {options.step_block!r} is not among the optimised blocks {list(self.optimize)}")
        self.term_names: list[str] = []
        self.term_active: list[tuple[int, ...]] = []
        for i, term in enumerate(self.terms):
            if not isinstance(term, Term):
                raise ConfigError(f"terms[{i}] is a {type(term).__name__}, expected a Term")
            check_loss(term.loss, term.f_scale)
            name = term.name or f"term{i}"
            if name in self.term_names:
                name = f"{name}#{i}"
            self.term_names.append(name)
            names = tuple(term.block.parameter_names)
            for p in names:
                if p not in blocks:
                    raise ConfigError(f"term {name!r} depends on unknown parameter block {p!r}")
            self.term_active.append(tuple(sorted(self.index[p] for p in set(names) if p in self.index)))
        self.term_m: list[int | None] = [None] * len(self.terms)
        self.matrix_free = options.linear_solver == "cgnr"
        self.n_evaluations = 0
        self.n_jacobian_evaluations = 0

    def slices(self) -> dict[str, slice]:
        return {name: slice(int(self.offsets[i]), int(self.offsets[i + 1])) for i, name in enumerate(self.optimize)}

    def _weights(self, k: int, term: Term, values: Mapping[str, np.ndarray], m: int) -> np.ndarray:
        spec = term.weight
        w = spec(values) if callable(spec) else spec
        w = np.asarray(w, dtype=float)
        if w.ndim == 0:
            w = np.full(m, float(w))
        if w.shape != (m,):
            raise ConfigError(f"term {self.term_names[k]!r}: weight has shape {w.shape}, expected a scalar or ({m},)")
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ConfigError(f"term {self.term_names[k]!r}: weights must be finite and >= 0")
        return w

    def evaluate(
        self,
        values: Mapping[str, np.ndarray],
        want_jacobians: bool,
        fixed_weights: list[np.ndarray] | None,
        where: str,
    ) -> _Linearisation:
        """Evaluate every term; with Jacobians, also assemble g and the blocks of H."""
        names = self.optimize
        lin = _Linearisation(cost=0.0, term_costs=[], r=[], w=[], irls=[])
        if want_jacobians:
            lin.g = np.zeros(self.n)
            if self.matrix_free:
                lin.H_diag = np.zeros(self.n)
            self.n_jacobian_evaluations += 1
        self.n_evaluations += 1
        for k, term in enumerate(self.terms):
            tname = self.term_names[k]
            active_idx = self.term_active[k]
            active = {names[i] for i in active_idx}
            r, jacs = term.block.evaluate(values, want_jacobians and bool(active), active)
            r = np.asarray(r, dtype=float)
            if r.ndim != 1:
                raise ValueError(f"term {tname!r}: residuals must be 1-D, got shape {r.shape}")
            m = r.size
            if self.term_m[k] is None:
                self.term_m[k] = m
            elif self.term_m[k] != m:
                raise ValueError(f"term {tname!r}: residual count changed from {self.term_m[k]} to {m} within one solve")
            bad = ~np.isfinite(r)
            if np.any(bad):
                raise DivergedError(
                    f"term {tname!r} returned {int(bad.sum())} non-finite residual(s) of {m} at {where} "
                    f"(first at index {int(np.flatnonzero(bad)[0])})"
                )
            w = fixed_weights[k] if fixed_weights is not None else self._weights(k, term, values, m)
            e = w * r
            cost_k, irls = evaluate_loss(e, term.loss, term.f_scale)
            lin.cost += cost_k
            lin.term_costs.append(cost_k)
            lin.r.append(r)
            lin.w.append(w)
            lin.irls.append(irls)
            if not want_jacobians:
                continue
            sqrt_irls = np.sqrt(irls)
            sw = w * sqrt_irls
            ew = sqrt_irls * e
            Jw_k: dict[int, Jacobian] = {}
            for i in active_idx:
                name = names[i]
                if name not in jacs:
                    raise ValueError(f"term {tname!r} returned no Jacobian for active block {name!r}")
                J = jacs[name]
                if J.shape != (m, self.sizes[i]):
                    raise ValueError(
                        f"term {tname!r}: Jacobian for {name!r} has shape {J.shape}, expected ({m}, {self.sizes[i]})"
                    )
                if sp.issparse(J):
                    J = sp.csr_array(J)
                    finite = np.all(np.isfinite(J.data))
                else:
                    J = np.asarray(J, dtype=float)
                    finite = np.all(np.isfinite(J))
                    if J.shape[1] > _DENSE_MAX_COLUMNS:
                        J = sp.csr_array(J)
                if not finite:
                    raise DivergedError(f"term {tname!r} returned a non-finite Jacobian for block {name!r} at {where}")
                Jw_k[i] = _scale_rows(J, sw)
            assert lin.g is not None  # set above: the Jacobians were asked for
            for a, i in enumerate(active_idx):
                Ji = Jw_k[i]
                gi = Ji.T @ ew
                lin.g[self.offsets[i] : self.offsets[i + 1]] += np.asarray(gi).ravel()
                if self.matrix_free:
                    assert lin.H_diag is not None
                    lin.H_diag[self.offsets[i] : self.offsets[i + 1]] += _column_sq_norms(Ji)
                    continue
                for j in active_idx[a:]:
                    lin.H_blocks[(i, j)] = _add_block(lin.H_blocks.get((i, j)), _tmul(Ji, Jw_k[j]))
            lin.Jw.append(Jw_k)
        return lin

    # -- assembled matrices --------------------------------------------------------------------
    def _block(self, lin: _Linearisation, i: int, j: int) -> np.ndarray | sp.csr_array | None:
        if i <= j:
            return lin.H_blocks.get((i, j))
        b = lin.H_blocks.get((j, i))
        return None if b is None else b.T

    def assemble(self, lin: _Linearisation, idx: Sequence[int]) -> sp.csr_array:
        """Sparse H restricted to the blocks ``idx`` (in that order)."""
        grid = [[None] * len(idx) for _ in idx]
        for a, i in enumerate(idx):
            for b, j in enumerate(idx):
                blk = self._block(lin, i, j)
                if blk is not None:
                    grid[a][b] = sp.coo_array(blk)
        for a, i in enumerate(idx):
            if grid[a][a] is None:
                grid[a][a] = sp.coo_array((self.sizes[i], self.sizes[i]))
        return sp.csr_array(sp.block_array(grid, format="csr"))

    def assemble_dense(self, lin: _Linearisation, idx: Sequence[int]) -> np.ndarray:
        """Dense H restricted to the blocks ``idx`` (small problems only)."""
        offs = np.concatenate([[0], np.cumsum([self.sizes[i] for i in idx])]).astype(int)
        out = np.zeros((offs[-1], offs[-1]))
        for a, i in enumerate(idx):
            for b, j in enumerate(idx):
                blk = self._block(lin, i, j)
                if blk is not None:
                    out[offs[a] : offs[a + 1], offs[b] : offs[b + 1]] = blk.toarray() if _issparse(blk) else blk
        return out

    def hess_vec(self, lin: _Linearisation, dx: np.ndarray) -> np.ndarray:
        out = np.zeros(self.n)
        if self.matrix_free:  # H dx = sum_k Jw_k^T (Jw_k dx), H never formed
            for Jw_k in lin.Jw:
                if not Jw_k:
                    continue
                Jv = sum(Jw_k[i] @ dx[self.offsets[i] : self.offsets[i + 1]] for i in Jw_k)
                for i, J in Jw_k.items():
                    out[self.offsets[i] : self.offsets[i + 1]] += np.asarray(J.T @ Jv).ravel()
            return out
        for (i, j), blk in lin.H_blocks.items():
            si, sj = slice(self.offsets[i], self.offsets[i + 1]), slice(self.offsets[j], self.offsets[j + 1])
            out[si] += blk @ dx[sj]
            if i != j:
                out[sj] += blk.T @ dx[si]
        return out

    def jacobian(self, lin: _Linearisation) -> sp.csr_array:
        rows = []
        for k, Jw_k in enumerate(lin.Jw):
            m = lin.r[k].size
            row = [sp.csr_array(Jw_k[i]) if i in Jw_k else sp.csr_array((m, self.sizes[i])) for i in range(len(self.sizes))]
            rows.append(sp.hstack(row, format="csr") if row else sp.csr_array((m, 0)))
        return sp.csr_array(sp.vstack(rows, format="csr"))


class _StepSolver:
    """Solves ``(H + lambda D) dx = -g`` at one linearisation point, fully or by Schur complement."""

    def __init__(self, problem: _CompiledProblem, lin: _Linearisation) -> None:
        self.problem = problem
        self.lin = lin
        opt = problem.options
        n = problem.n
        assert lin.g is not None, "a step needs a linearisation with Jacobians"
        if problem.matrix_free:
            assert lin.H_diag is not None
            diag = lin.H_diag
        else:
            diag = np.zeros(n)
            for i in range(len(problem.sizes)):
                blk = lin.H_blocks.get((i, i))
                if blk is not None:
                    diag[problem.offsets[i] : problem.offsets[i + 1]] = blk.diagonal()
        self.H_diag = diag
        if opt.damping == "marquardt":
            self.D = np.clip(diag, opt.min_diagonal, opt.max_diagonal)
        else:
            self.D = np.ones(n)
        self.g = lin.g
        nb = len(problem.sizes)
        if problem.matrix_free:
            self.schur = False
            self.matrix_free = True
            return
        self.matrix_free = False
        if opt.schur_block is not None and nb > 1:
            s = problem.index[opt.schur_block]
            others = [i for i in range(nb) if i != s]
            self.s_slice = slice(problem.offsets[s], problem.offsets[s + 1])
            self.o_index = np.concatenate([np.arange(problem.offsets[i], problem.offsets[i + 1]) for i in others])
            Hss = problem._block(lin, s, s)
            self.H_ss = np.zeros((problem.sizes[s],) * 2) if Hss is None else (Hss.toarray() if _issparse(Hss) else Hss)
            cols = []
            for i in others:
                blk = problem._block(lin, s, i)
                cols.append(np.zeros((problem.sizes[s], problem.sizes[i])) if blk is None else (blk.toarray() if _issparse(blk) else np.asarray(blk)))
            self.H_so = np.hstack(cols)
            self.dense = self._use_dense(int(self.o_index.size))
            self.H_oo = problem.assemble_dense(lin, others) if self.dense else problem.assemble(lin, others)
            self.schur = True
        else:
            self.dense = self._use_dense(n)
            self.H = problem.assemble_dense(lin, range(nb)) if self.dense else problem.assemble(lin, range(nb))
            self.schur = False

    def _use_dense(self, size: int) -> bool:
        opt = self.problem.options
        return opt.linear_solver == "dense" or (opt.linear_solver == "auto" and size <= opt.dense_max_size)

    def _add_damping(self, A: np.ndarray | sp.csr_array, damp: np.ndarray) -> np.ndarray | sp.csr_array:
        if self.dense:
            out = A.copy()
            out[np.diag_indices_from(out)] += damp
            return out
        return A + sp.diags_array(damp, format="csr")

    def _factor(self, A: np.ndarray | sp.csr_array) -> tuple[SpdSolve, str]:
        opt = self.problem.options
        return factorize_spd(
            A,
            cast(SpdMethod, opt.linear_solver),  # never "cgnr": a matrix-free step factorises nothing
            block_diagonal_max=opt.block_diagonal_max,
            dense_max_size=opt.dense_max_size,
            cg_rtol=opt.cg_rtol,
            cg_maxiter=opt.cg_maxiter,
        )

    def step(self, lam: float) -> np.ndarray:
        """The damped step; raises numpy.linalg.LinAlgError when the system is singular."""
        damp = lam * self.D
        if self.matrix_free:
            return -self._cgnr(damp)
        if not self.schur:
            solve_fn, _ = self._factor(self._add_damping(self.H, damp))
            return -solve_fn(self.g)
        s, o = self.s_slice, self.o_index
        g_s, g_o = self.g[s], self.g[o]
        solve_oo, _ = self._factor(self._add_damping(self.H_oo, damp[o]))
        k = self.H_ss.shape[0]
        Y = solve_oo(np.column_stack([self.H_so.T, g_o]))
        X, y = Y[:, :k], Y[:, k]
        S = self.H_ss + np.diag(damp[s]) - self.H_so @ X
        S = 0.5 * (S + S.T)
        dx_s = -scipy.linalg.solve(S, g_s - self.H_so @ y, assume_a="pos")
        dx = np.empty(self.problem.n)
        dx[s] = dx_s
        dx[o] = -y - X @ dx_s
        return dx


    def _cgnr(self, damp: np.ndarray) -> np.ndarray:
        """``(H + damp) x = g`` by Jacobi-preconditioned CG with matrix-free products."""
        n = self.problem.n
        opt = self.problem.options
        A = scipy.sparse.linalg.LinearOperator(
            (n, n), matvec=lambda v: self.problem.hess_vec(self.lin, v) + damp * v, dtype=float
        )
        inverse_diagonal = 1.0 / (self.H_diag + damp)
        M = scipy.sparse.linalg.LinearOperator((n, n), matvec=lambda v: v * inverse_diagonal, dtype=float)
        count = [0]

        def counted(_: np.ndarray) -> None:
            count[0] += 1

        x, info = scipy.sparse.linalg.cg(A, self.g, rtol=opt.cg_rtol, maxiter=opt.cg_maxiter or 10 * n, M=M,
                                         callback=counted)
        logger.debug("CG: %d iteration(s) for %d unknowns (%s)", count[0], n, "converged" if info == 0 else "at maxiter")
        if info < 0:
            raise np.linalg.LinAlgError(f"CG breakdown (info {info})")
        return x


def _column_sq_norms(J: Jacobian) -> np.ndarray:
    """(n,) squared column norms of a dense or CSR matrix: ``diag(J^T J)``."""
    if sp.issparse(J):
        csr = sp.csr_array(J)
        return _column_sq_sums(csr.indices, csr.data, csr.shape[1])
    return np.einsum("ij,ij->j", J, J)


def _as_blocks(values: Mapping[str, ParameterBlock | np.ndarray] | Sequence[ParameterBlock]) -> dict[str, ParameterBlock]:
    if isinstance(values, Mapping):
        out = {}
        for name, v in values.items():
            if isinstance(v, ParameterBlock):
                if v.name != name:
                    raise ConfigError(f"parameter block stored under {name!r} is named {v.name!r}")
                out[name] = v
            else:
                out[name] = ParameterBlock(name, v)
        return out
    out = {}
    for b in values:
        if not isinstance(b, ParameterBlock):
            raise ConfigError(f"expected ParameterBlock items, got {type(b).__name__}")
        if b.name in out:
            raise ConfigError(f"parameter block {b.name!r} given twice")
        out[b.name] = b
    return out


def solve(
    terms: Sequence[Term],
    values: Mapping[str, ParameterBlock | np.ndarray] | Sequence[ParameterBlock],
    optimize: Sequence[str],
    options: SolverOptions = SolverOptions(),
) -> SolveResult:
    """Minimise ``sum_terms 0.5 f^2 sum rho((w r / f)^2)`` over the blocks in ``optimize``.

    Parameters
    ----------
    terms : residual terms (see :class:`Term`).
    values : all parameter blocks the terms need: ``{name: ParameterBlock}`` (plain arrays are
        taken as Euclidean blocks) or a sequence of ParameterBlock.
    optimize : names of the blocks to optimise, in column order; all others are held fixed.
    options : :class:`SolverOptions`.

    Returns
    -------
    SolveResult
        Final values (fixed blocks untouched), outcome, cost history, per-iteration records,
        the normal equations at the final point, and the final residuals, weights and IRLS
        weights with each term's rows under ``term.name`` (``term<i>`` when unnamed).

    Raises
    ------
    ConfigError : improper input (unknown names, bad options, bad weights).
    DivergedError : a residual or Jacobian became non-finite.
    """
    t0 = time.perf_counter()
    options.validate()
    blocks = _as_blocks(values)
    if not optimize:
        raise ConfigError("optimize is empty: name at least one parameter block to optimise")
    problem = _CompiledProblem(terms, blocks, optimize, options)
    lin = problem.evaluate({name: b.value for name, b in blocks.items()}, True, None, "the initial point")
    state = _LMState(x={name: b.value for name, b in blocks.items()}, lin=lin, lam=options.initial_lambda,
                     cost_history=[lin.cost])
    logger.info(
        "LM: %d term(s), %d residuals, %d parameters in %s, initial cost %.6e",
        len(problem.terms), sum(r.size for r in lin.r), problem.n, list(problem.optimize), lin.cost,
    )
    status = _iterate(problem, [blocks[name] for name in problem.optimize], state, options)
    return _solve_result(problem, blocks, state, status, options, t0)


@dataclass
class _LMState:
    """The iterate of one LM run: point, its linearisation, damping, history."""

    x: dict[str, np.ndarray]
    lin: _Linearisation
    lam: float
    cost_history: list[float]
    nu: float = 2.0
    it: int = 0
    records: list[IterationRecord] = field(default_factory=list)


def _damping_after(state: _LMState, accepted: bool, ratio: float, opt: SolverOptions) -> None:
    """Update lambda (and nu) after a step: Nielsen's rule or fixed factors."""
    if accepted:
        if opt.lambda_rule == "nielsen":
            state.lam *= max(1.0 / 3.0, 1.0 - (2.0 * min(ratio, 1.0) - 1.0) ** 3)
            state.nu = 2.0
        else:
            state.lam *= opt.lambda_down
        state.lam = max(state.lam, opt.lambda_min)
    else:
        if opt.lambda_rule == "nielsen":
            state.lam *= state.nu
            state.nu *= 2.0
        else:
            state.lam *= opt.lambda_up
        state.lam = min(state.lam, opt.lambda_max)


def _iterate(problem: _CompiledProblem, opt_blocks: list[ParameterBlock], state: _LMState,
             opt: SolverOptions) -> int:
    """Run LM iterations on ``state`` until a stopping rule; returns the status (:data:`STATUS_MESSAGES`)."""

    def retract(xv: Mapping[str, np.ndarray], dx: np.ndarray) -> dict[str, np.ndarray]:
        out = dict(xv)
        for i, b in enumerate(opt_blocks):
            out[b.name] = b.manifold.retract(xv[b.name], dx[problem.offsets[i] : problem.offsets[i + 1]])
        return out

    def x_norm(xv: Mapping[str, np.ndarray]) -> float:
        return float(np.sqrt(sum(b.manifold.norm(xv[b.name]) ** 2 for b in opt_blocks)))

    def block_step(dx: np.ndarray) -> tuple[float, float]:
        """(deg, m) that ``dx`` turns and moves ``opt.step_block`` by."""
        i = problem.index[cast(str, opt.step_block)]
        d = dx[problem.offsets[i] : problem.offsets[i + 1]]
        rho, phi = (np.zeros(3), d) if d.size == 3 else (d[:3], d[3:])  # a rotation-only block: phi
        return float(np.degrees(np.linalg.norm(phi))), float(np.linalg.norm(rho))

    step_solver: _StepSolver | None = None
    small_steps = 0
    while True:
        lin = state.lin
        assert lin.g is not None  # the iterate is linearised with Jacobians
        g_norm = float(np.max(np.abs(lin.g))) if problem.n else 0.0
        if g_norm <= opt.gtol:
            return 1
        if state.it >= opt.max_iterations:
            return 0
        state.it += 1
        it = state.it
        if step_solver is None:
            step_solver = _StepSolver(problem, lin)
        try:
            dx = step_solver.step(state.lam)
            ok = bool(np.all(np.isfinite(dx)))
        except np.linalg.LinAlgError as exc:
            logger.debug("LM iteration %d: damped system singular at lambda=%g (%s)", it, state.lam, exc)
            ok = False
        if not ok:
            state.records.append(IterationRecord(it, lin.cost, np.inf, np.nan, state.lam, -np.inf, False, g_norm))
            state.lam = min(state.lam * (state.nu if opt.lambda_rule == "nielsen" else opt.lambda_up), opt.lambda_max)
            state.nu *= 2
            continue
        x_trial = retract(state.x, dx)
        trial = problem.evaluate(x_trial, False, lin.w, f"LM iteration {it} (trial point)")
        predicted = -float(lin.g @ dx + 0.5 * dx @ problem.hess_vec(lin, dx))
        actual = lin.cost - trial.cost
        ratio = actual / predicted if predicted > 0 else (np.inf if actual > 0 and predicted == 0 else -np.inf)
        step_norm = float(np.linalg.norm(dx))
        accepted = ratio > opt.min_step_quality and actual > 0
        state.records.append(IterationRecord(it, lin.cost, trial.cost, step_norm, state.lam, ratio, accepted, g_norm))
        logger.debug(
            "LM iteration %d: cost %.6e -> %.6e, |dx| %.3e, lambda %.3e, ratio %.3f, %s",
            it, lin.cost, trial.cost, step_norm, state.lam, ratio, "accepted" if accepted else "rejected",
        )
        ftol_ok = actual < opt.ftol * lin.cost and ratio > 0.25
        xtol_ok = step_norm < opt.xtol * (opt.xtol + x_norm(state.x))
        if accepted and opt.max_step_extension > 1:
            extended = _extended_step(problem, lin, state, dx, trial, retract, opt, it)
            if extended is not None:
                dx, x_trial, trial = extended
                actual = lin.cost - trial.cost
        if opt.step_block is not None:
            deg, metres = block_step(dx)
            small = deg < opt.step_rotation_deg and metres < opt.step_translation_m and actual < opt.step_relative_cost * lin.cost
            small_steps = small_steps + 1 if accepted and small else 0
            logger.debug("LM iteration %d: %s step %.2e deg / %.2e m, relative cost decrease %.2e", it,
                         opt.step_block, deg, metres, actual / lin.cost if lin.cost > 0 else 0.0)
        stop = _stop_status(ftol_ok, xtol_ok, small_steps >= opt.step_patience)
        if accepted and not opt.final_linearisation and (stop is not None or state.it >= opt.max_iterations):
            state.x, state.lin = x_trial, trial  # the run ends here: nothing reads Jacobians at this point
            state.cost_history.append(trial.cost)
            return 0 if stop is None else stop
        if accepted:
            state.x = x_trial
            state.lin = problem.evaluate(state.x, True, None, f"LM iteration {it} (accepted point)")
            step_solver = None
            state.cost_history.append(state.lin.cost)
        _damping_after(state, accepted, ratio, opt)
        if stop is not None:
            return stop


def _stop_status(ftol_ok: bool, xtol_ok: bool, small_steps_ok: bool) -> int | None:
    """The status of a stopping rule met after an iteration (:data:`STATUS_MESSAGES`), or ``None``."""
    if ftol_ok and xtol_ok:
        return 4
    if ftol_ok:
        return 2
    if xtol_ok:
        return 3
    if small_steps_ok:
        return 5
    return None


def _extended_step(problem: _CompiledProblem, lin: _Linearisation, state: _LMState, dx: np.ndarray,
                   trial: _Linearisation, retract: Callable[[Mapping[str, np.ndarray], np.ndarray], dict[str, np.ndarray]],
                   opt: SolverOptions, it: int) -> tuple[np.ndarray, dict[str, np.ndarray], _Linearisation] | None:
    """A longer step along an accepted ``dx`` that the cost fell along by more than the model said.

    The parabola through ``F(0)``, its slope ``s = g . dx`` and ``F(dx)`` has its minimum at
    ``alpha = -s / (2 (F(dx) - F(0) - s))``; past 1.25 the point ``alpha dx`` (alpha at most
    ``opt.max_step_extension``) is evaluated once and kept when its cost is lower. Returns
    ``(alpha dx, point, its evaluation)`` or ``None``.
    """
    assert lin.g is not None
    slope = float(lin.g @ dx)
    curvature = trial.cost - lin.cost - slope
    if slope >= 0:
        return None
    alpha = opt.max_step_extension if curvature <= 0 else min(-slope / (2.0 * curvature), opt.max_step_extension)
    if alpha < 1.25:
        return None
    x_ext = retract(state.x, alpha * dx)
    ext = problem.evaluate(x_ext, False, lin.w, f"LM iteration {it} (extended step)")
    logger.debug("LM iteration %d: step extended x%.2f: cost %.6e -> %.6e, %s", it, alpha, trial.cost, ext.cost,
                 "kept" if ext.cost < trial.cost else "dropped")
    if not ext.cost < trial.cost:
        return None
    return alpha * dx, x_ext, ext


def _solve_result(problem: _CompiledProblem, blocks: Mapping[str, ParameterBlock], state: _LMState, status: int,
                  opt: SolverOptions, t0: float) -> SolveResult:
    """Assemble the :class:`SolveResult` of a finished run (normal equations at the final point)."""
    lin, x = state.lin, state.x
    info = None if lin.g is None else NormalEquations(  # no g: the last point was left unlinearised
        H=None if problem.matrix_free else problem.assemble(lin, range(len(problem.sizes))),
        g=lin.g.copy(),
        block_slices=MappingProxyType(problem.slices()),
        jacobian=problem.jacobian(lin) if opt.keep_jacobian else None,
        residuals=np.concatenate([np.sqrt(ir) * w * r for ir, w, r in zip(lin.irls, lin.w, lin.r)]) if lin.r else np.zeros(0),
    )
    term_slices: dict[str, slice] = {}
    row = 0
    for name, r in zip(problem.term_names, lin.r):
        term_slices[name] = slice(row, row + r.size)
        row += r.size
    final_blocks = {name: (replace(b, value=x[name]) if name in problem.index else b) for name, b in blocks.items()}
    wall = time.perf_counter() - t0
    initial_cost = state.cost_history[0]
    logger.info(
        "LM: %s cost %.6e -> %.6e after %d iteration(s), %d evaluation(s), %.3f s",
        STATUS_MESSAGES[status], initial_cost, lin.cost, state.it, problem.n_evaluations, wall,
    )

    def concat(arrs: Sequence[np.ndarray]) -> np.ndarray:
        return np.concatenate(arrs) if arrs else np.zeros(0)

    return SolveResult(
        values=MappingProxyType(dict(x)),
        blocks=MappingProxyType(final_blocks),
        optimized=problem.optimize,
        status=status,
        message=STATUS_MESSAGES[status],
        success=status > 0,
        cost=lin.cost,
        initial_cost=initial_cost,
        cost_history=tuple(state.cost_history),
        n_iterations=state.it,
        n_evaluations=problem.n_evaluations,
        n_jacobian_evaluations=problem.n_jacobian_evaluations,
        iterations=tuple(state.records),
        information=info,
        residuals=concat(lin.r),
        weights=concat(lin.w),
        robust_weights=concat(lin.irls),
        robust_curvature=concat(
            [curvature_weights(w * r, t.loss, t.f_scale) for t, w, r in zip(problem.terms, lin.w, lin.r)]
        ),
        term_slices=MappingProxyType(term_slices),
        term_costs=MappingProxyType(dict(zip(problem.term_names, lin.term_costs))),
        wall_time_s=wall,
    )
