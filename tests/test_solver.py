"""Block Levenberg-Marquardt: scipy.optimize.least_squares as oracle, Schur step, stopping rules."""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pytest
import scipy.sparse as sp
from scipy.optimize import least_squares

from lsq_calib import solver as solver_module
from lsq_calib.errors import ConfigError, DivergedError
from lsq_calib.geometry import is_rigid, se3_exp, se3_from_rt, se3_log, transform_points
from lsq_calib.solver import (
    SE3,
    STATUS_MESSAGES,
    FunctionBlock,
    ParameterBlock,
    ResidualBlock,
    SolverOptions,
    Term,
    cholmod_available,
    factorize_spd,
    solve,
)

TIGHT = SolverOptions(ftol=1e-15, xtol=1e-15, gtol=1e-14, max_iterations=500)
SCIPY_TIGHT = dict(ftol=1e-15, xtol=1e-15, gtol=1e-15, max_nfev=5000)


# ---------------------------------------------------------------------------------------------
# Problems
# ---------------------------------------------------------------------------------------------
def curve_problem(rng: np.random.Generator, n_outliers: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """y = a0 exp(k0 t) + a1 sin(k1 t) + noise (+ gross outliers)."""
    t = np.linspace(0.0, 6.0, 80)
    y = 2.0 * np.exp(-0.6 * t) + 0.7 * np.sin(1.7 * t) + 0.03 * rng.standard_normal(t.size)
    if n_outliers:
        idx = rng.choice(t.size, n_outliers, replace=False)
        y[idx] += rng.choice([-1, 1], n_outliers) * rng.uniform(1.0, 3.0, n_outliers)
    return t, y


def curve_block(t: np.ndarray, y: np.ndarray) -> FunctionBlock:
    """Residual ``model(a, k) - y`` with amplitudes ``a`` (2,) and rates ``k`` (2,) as two blocks."""

    def fun(v: Mapping[str, np.ndarray]) -> np.ndarray:
        a, k = v["a"], v["k"]
        return a[0] * np.exp(k[0] * t) + a[1] * np.sin(k[1] * t) - y

    def jac(v: Mapping[str, np.ndarray], active: set[str]) -> dict[str, np.ndarray]:
        a, k = v["a"], v["k"]
        out = {}
        if "a" in active:
            out["a"] = np.column_stack([np.exp(k[0] * t), np.sin(k[1] * t)])
        if "k" in active:
            out["k"] = np.column_stack([a[0] * t * np.exp(k[0] * t), a[1] * t * np.cos(k[1] * t)])
        return out

    return FunctionBlock(("a", "k"), fun, jac)


def curve_scipy(t: np.ndarray, y: np.ndarray, w: np.ndarray | float = 1.0):
    def f(p: np.ndarray) -> np.ndarray:
        return w * (p[0] * np.exp(p[2] * t) + p[1] * np.sin(p[3] * t) - y)

    def j(p: np.ndarray) -> np.ndarray:
        cols = [np.exp(p[2] * t), np.sin(p[3] * t), p[0] * t * np.exp(p[2] * t), p[1] * t * np.cos(p[3] * t)]
        return np.column_stack(cols) * np.broadcast_to(w, t.shape)[:, None]

    return f, j


def rosenbrock_block(n: int) -> FunctionBlock:
    """Chained Rosenbrock: r = [10 (x_{i+1} - x_i^2), 1 - x_i], minimum at all ones."""

    def fun(v: Mapping[str, np.ndarray]) -> np.ndarray:
        x = v["x"]
        return np.concatenate([10.0 * (x[1:] - x[:-1] ** 2), 1.0 - x[:-1]])

    def jac(v: Mapping[str, np.ndarray], active: set[str]) -> dict[str, np.ndarray]:
        x = v["x"]
        J = np.zeros((2 * (n - 1), n))
        i = np.arange(n - 1)
        J[i, i] = -20.0 * x[:-1]
        J[i, i + 1] = 10.0
        J[n - 1 + i, i] = -1.0
        return {"x": J}

    return FunctionBlock(("x",), fun, jac)


class PointAlignment:
    """Residual ``T_b_a @ p_a + offset - q_b`` (3N,) for an SE(3) block and a Euclidean offset."""

    def __init__(self, p_a: np.ndarray, q_b: np.ndarray) -> None:
        self.p_a, self.q_b = p_a, q_b
        self.parameter_names = ("T_b_a", "offset")

    def evaluate(self, values: Mapping[str, np.ndarray], want_jacobians: bool, active: set[str]):
        p_b, J_pose = transform_points(values["T_b_a"], self.p_a, with_jacobian=True)
        r = (p_b + values["offset"] - self.q_b).ravel()
        jac = {}
        if want_jacobians:
            if "T_b_a" in active:
                jac["T_b_a"] = J_pose.reshape(-1, 6)
            if "offset" in active:
                jac["offset"] = sp.csr_array(np.tile(np.eye(3), (len(self.p_a), 1)))
        return r, jac


def kabsch(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """T minimising sum |T p - q|^2 (Umeyama without scale)."""
    pc, qc = p.mean(0), q.mean(0)
    U, _, Vt = np.linalg.svd((q - qc).T @ (p - pc))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    R = U @ D @ Vt
    return se3_from_rt(R, qc - R @ pc)


class ArrowBlock:
    """Pose-plus-appearance toy: ``r_i = c[cols_i] . a_i + n_i . (T p_i) - y_i``.

    ``cols`` (m, k) are the appearance parameters residual i touches: one group of k for a
    block-diagonal appearance block, overlapping windows for a coupled one.
    """

    def __init__(self, p: np.ndarray, n: np.ndarray, a: np.ndarray, cols: np.ndarray, y: np.ndarray, n_app: int):
        self.p, self.n, self.a, self.cols, self.y, self.n_app = p, n, a, cols, y, n_app
        self.parameter_names = ("T", "c")
        m, k = cols.shape
        self._indptr = np.arange(0, m * k + 1, k)

    def evaluate(self, values: Mapping[str, np.ndarray], want_jacobians: bool, active: set[str]):
        c = values["c"]
        if want_jacobians and "T" in active:
            p_t, J_p = transform_points(values["T"], self.p, with_jacobian=True)
        else:
            p_t = transform_points(values["T"], self.p)
        r = np.einsum("ij,ij->i", c[self.cols], self.a) + np.einsum("ij,ij->i", self.n, p_t) - self.y
        jac = {}
        if want_jacobians:
            if "T" in active:
                jac["T"] = np.einsum("ij,ijk->ik", self.n, J_p)
            if "c" in active:
                m = len(self.y)
                jac["c"] = sp.csr_array((self.a.ravel(), self.cols.ravel(), self._indptr), shape=(m, self.n_app))
        return r, jac


def arrow_problem(rng: np.random.Generator, m: int, n_app: int, k: int = 10, coupled: bool = False, noise: float = 0.01):
    p = rng.uniform(-5, 5, (m, 3)) + np.array([0, 0, 10.0])
    nrm = rng.standard_normal((m, 3))
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    a = rng.uniform(0.5, 1.5, (m, k))
    if coupled:
        start = rng.integers(0, n_app - k, m)
        cols = start[:, None] + np.arange(k)[None, :]
    else:
        groups = rng.integers(0, n_app // k, m)
        cols = groups[:, None] * k + np.arange(k)[None, :]
    T_true = se3_exp(np.array([0.1, -0.05, 0.2, 0.02, -0.03, 0.01]))
    c_true = rng.uniform(0, 1, n_app)
    y = np.einsum("ij,ij->i", c_true[cols], a) + np.einsum("ij,ij->i", nrm, transform_points(T_true, p))
    y += noise * rng.standard_normal(m)
    return ArrowBlock(p, nrm, a, cols, y, n_app), T_true, c_true


# ---------------------------------------------------------------------------------------------
# Agreement with scipy
# ---------------------------------------------------------------------------------------------
def test_function_block_satisfies_protocol() -> None:
    t, y = curve_problem(np.random.default_rng(0))
    assert isinstance(curve_block(t, y), ResidualBlock)


def test_curve_fit_matches_scipy(rng: np.random.Generator) -> None:
    t, y = curve_problem(rng)
    x0 = {"a": np.array([1.0, 1.0]), "k": np.array([-0.3, 1.5])}
    res = solve([Term(curve_block(t, y))], x0, ["a", "k"], TIGHT)
    f, j = curve_scipy(t, y)
    ref = least_squares(f, np.r_[x0["a"], x0["k"]], jac=j, method="lm", **SCIPY_TIGHT)
    np.testing.assert_allclose(np.r_[res.values["a"], res.values["k"]], ref.x, rtol=1e-6)
    assert res.cost == pytest.approx(ref.cost, rel=1e-9)
    assert res.success
    # Cost never increases over accepted steps.
    assert np.all(np.diff(res.cost_history) <= 0)
    assert len(res.cost_history) == 1 + sum(r.accepted for r in res.iterations)
    assert res.n_iterations == len(res.iterations)


def test_curve_fit_with_block_held_fixed(rng: np.random.Generator) -> None:
    t, y = curve_problem(rng)
    k_fixed = np.array([-0.55, 1.65])
    x0 = {"a": np.array([1.0, 1.0]), "k": k_fixed}
    res = solve([Term(curve_block(t, y))], x0, ["a"], TIGHT)
    assert res.values["k"] is k_fixed  # untouched object
    np.testing.assert_array_equal(res.values["k"], np.array([-0.55, 1.65]))
    assert res.optimized == ("a",)
    assert res.information.H.shape == (2, 2)

    def f(a: np.ndarray) -> np.ndarray:
        return a[0] * np.exp(k_fixed[0] * t) + a[1] * np.sin(k_fixed[1] * t) - y

    ref = least_squares(f, x0["a"], method="lm", **SCIPY_TIGHT)
    np.testing.assert_allclose(res.values["a"], ref.x, rtol=1e-6)


def test_per_residual_weights_match_scipy(rng: np.random.Generator) -> None:
    t, y = curve_problem(rng)
    w = rng.uniform(0.2, 3.0, t.size)
    x0 = {"a": np.array([1.0, 1.0]), "k": np.array([-0.3, 1.5])}
    res = solve([Term(curve_block(t, y), weight=w)], x0, ["a", "k"], TIGHT)
    f, j = curve_scipy(t, y, w)
    ref = least_squares(f, np.r_[x0["a"], x0["k"]], jac=j, method="lm", **SCIPY_TIGHT)
    np.testing.assert_allclose(np.r_[res.values["a"], res.values["k"]], ref.x, rtol=1e-6)
    np.testing.assert_array_equal(res.weights, w)


@pytest.mark.parametrize("n", [2, 6])
def test_rosenbrock_matches_scipy(n: int) -> None:
    x0 = np.full(n, -1.2)
    x0[1::2] = 1.0
    res = solve([Term(rosenbrock_block(n))], {"x": x0}, ["x"], TIGHT)
    block = rosenbrock_block(n)
    ref = least_squares(
        lambda x: block.fun({"x": x}), x0, jac=lambda x: block.jac({"x": x}, {"x"})["x"], method="trf", **SCIPY_TIGHT
    )
    np.testing.assert_allclose(res.values["x"], ref.x, rtol=1e-6)
    np.testing.assert_allclose(res.values["x"], np.ones(n), rtol=1e-6)
    assert res.cost < 1e-20


@pytest.mark.parametrize("loss", ["huber", "cauchy", "soft_l1", "arctan"])
def test_robust_losses_match_scipy(loss: str, rng: np.random.Generator) -> None:
    t, y = curve_problem(rng, n_outliers=12)
    sigma = 0.03
    f_scale = 2.0  # in whitened units: 2 sigma
    x0 = {"a": np.array([1.5, 0.5]), "k": np.array([-0.5, 1.6])}
    res = solve([Term(curve_block(t, y), weight=1.0 / sigma, loss=loss, f_scale=f_scale)], x0, ["a", "k"], TIGHT)
    f, j = curve_scipy(t, y, 1.0 / sigma)
    ref = least_squares(f, np.r_[x0["a"], x0["k"]], jac=j, loss=loss, f_scale=f_scale, method="trf", **SCIPY_TIGHT)
    np.testing.assert_allclose(np.r_[res.values["a"], res.values["k"]], ref.x, rtol=1e-6)
    assert res.cost == pytest.approx(ref.cost, rel=1e-9)
    # Outliers got small IRLS weights, inliers weights near 1.
    z = (res.whitened_residuals / f_scale) ** 2
    assert np.all(res.robust_weights[z > 25] < 0.25)
    # And the robust fit is much closer to the truth than the plain one.
    plain = solve([Term(curve_block(t, y), weight=1.0 / sigma)], x0, ["a", "k"], TIGHT)
    truth = np.array([2.0, 0.7, -0.6, 1.7])
    err_robust = np.linalg.norm(np.r_[res.values["a"], res.values["k"]] - truth)
    err_plain = np.linalg.norm(np.r_[plain.values["a"], plain.values["k"]] - truth)
    assert err_robust < 0.5 * err_plain


def test_se3_alignment_matches_kabsch_with_fixed_offset(rng: np.random.Generator) -> None:
    p_a = rng.uniform(-3, 3, (200, 3))
    T_b_a_true = se3_exp(np.array([0.5, -1.0, 2.0, 0.4, -0.8, 1.2]))
    offset = np.array([0.3, -0.2, 0.1])
    q_b = transform_points(T_b_a_true, p_a) + offset + 0.01 * rng.standard_normal(p_a.shape)
    block = PointAlignment(p_a, q_b)
    values = {"T_b_a": ParameterBlock.se3("T_b_a", np.eye(4)), "offset": ParameterBlock("offset", offset)}
    res = solve([Term(block, weight=100.0)], values, ["T_b_a"], TIGHT)
    T_ref = kabsch(p_a, q_b - offset)
    np.testing.assert_allclose(res.values["T_b_a"], T_ref, atol=1e-9)
    assert is_rigid(res.values["T_b_a"])
    assert res.values["offset"] is values["offset"].value
    np.testing.assert_array_equal(res.values["offset"], [0.3, -0.2, 0.1])
    assert res.blocks["offset"] is values["offset"]
    assert res.blocks["T_b_a"].manifold is SE3
    # Also optimising the offset: translation and offset are then not separable -> singular H;
    # LM's damping still returns a finite answer whose residual equals the Kabsch one.
    res_both = solve([Term(block, weight=100.0)], values, ["T_b_a", "offset"], SolverOptions(max_iterations=50))
    assert np.all(np.isfinite(res_both.values["offset"]))
    assert res_both.cost == pytest.approx(res.cost, rel=1e-6)


def test_se3_block_is_rigid_and_sequence_input(rng: np.random.Generator) -> None:
    p_a = rng.uniform(-3, 3, (50, 3))
    T_true = se3_exp(np.array([0.1, 0.2, 0.3, 2.5, 0.1, -0.3]))  # large rotation from identity
    q_b = transform_points(T_true, p_a)
    blocks = [ParameterBlock.se3("T_b_a", np.eye(4)), ParameterBlock("offset", np.zeros(3))]
    res = solve([Term(PointAlignment(p_a, q_b))], blocks, ["T_b_a"], TIGHT)
    np.testing.assert_allclose(res.values["T_b_a"], T_true, atol=1e-9)
    with pytest.raises(ConfigError, match="SE\\(3\\)"):
        ParameterBlock.se3("bad", np.eye(3))


# ---------------------------------------------------------------------------------------------
# Schur complement and linear solvers
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("coupled", [False, True])
@pytest.mark.parametrize("linear_solver", ["auto", "splu", "cg", "dense"])
def test_schur_step_equals_full_step(coupled: bool, linear_solver: str, rng: np.random.Generator) -> None:
    block, T_true, c_true = arrow_problem(rng, m=3000, n_app=400, k=10, coupled=coupled)
    x0 = {"T": ParameterBlock.se3("T", np.eye(4)), "c": ParameterBlock("c", np.full(400, 0.5))}
    one = dict(max_iterations=1, ftol=0, xtol=0, gtol=0, linear_solver=linear_solver, cg_rtol=1e-14, dense_max_size=10)
    full = solve([Term(block)], x0, ["T", "c"], SolverOptions(**one))
    schur = solve([Term(block)], x0, ["T", "c"], SolverOptions(schur_block="T", **one))
    assert full.iterations[0].accepted and schur.iterations[0].accepted
    tol = 1e-7 if linear_solver == "cg" else 1e-10
    np.testing.assert_allclose(schur.values["T"], full.values["T"], atol=tol)
    np.testing.assert_allclose(schur.values["c"], full.values["c"], atol=tol)
    assert schur.iterations[0].step_norm == pytest.approx(full.iterations[0].step_norm, rel=tol)


@pytest.mark.parametrize("coupled", [False, True])
def test_matrix_free_cgnr_step_equals_factorised_step(coupled: bool, rng: np.random.Generator) -> None:
    block, T_true, c_true = arrow_problem(rng, m=3000, n_app=400, k=10, coupled=coupled)
    x0 = {"T": ParameterBlock.se3("T", np.eye(4)), "c": ParameterBlock("c", np.full(400, 0.5))}
    one = dict(max_iterations=1, ftol=0, xtol=0, gtol=0, cg_rtol=1e-14)
    ref = solve([Term(block)], x0, ["T", "c"], SolverOptions(linear_solver="splu", **one))
    free = solve([Term(block)], x0, ["T", "c"], SolverOptions(linear_solver="cgnr", **one))
    assert free.information.H is None and ref.information.H is not None
    np.testing.assert_allclose(free.values["T"], ref.values["T"], atol=1e-8)
    np.testing.assert_allclose(free.values["c"], ref.values["c"], atol=1e-8)
    # and it converges like the factorised solver
    res = solve([Term(block)], x0, ["T", "c"], SolverOptions(linear_solver="cgnr", cg_rtol=1e-12))
    np.testing.assert_allclose(res.values["T"], T_true, atol=1e-3)
    with pytest.raises(ConfigError, match="cgnr"):
        solve([Term(block)], x0, ["T", "c"], SolverOptions(linear_solver="cgnr", schur_block="T"))


def test_schur_solve_recovers_truth(rng: np.random.Generator) -> None:
    block, T_true, c_true = arrow_problem(rng, m=20000, n_app=1000, k=10, noise=0.0)
    x0 = {"T": ParameterBlock.se3("T", np.eye(4)), "c": ParameterBlock("c", np.full(1000, 0.5))}
    res = solve([Term(block)], x0, ["T", "c"], SolverOptions(schur_block="T"))
    assert res.success
    np.testing.assert_allclose(res.values["T"], T_true, atol=1e-7)
    np.testing.assert_allclose(res.values["c"], c_true, atol=1e-6)


def test_factorize_spd_picks_structure(rng: np.random.Generator) -> None:
    n = 300
    d = rng.uniform(1, 2, n)
    blocks = []
    for _ in range(n // 3):
        B = rng.standard_normal((3, 3))
        blocks.append(B @ B.T + 3 * np.eye(3))
    A_block = sp.block_diag(blocks, format="csr")
    perm = rng.permutation(n)
    A_perm = sp.csr_array(A_block)[perm][:, perm]  # block diagonal up to a permutation
    M = sp.random_array((n, n), density=0.005, random_state=1)
    A_general = sp.csr_array(M @ M.T + sp.eye_array(n) * 5)
    # Arrows: 4 dense rows/columns (like pose columns) around a block-diagonal or a general block.
    J_arrow = sp.hstack([sp.csr_array(rng.standard_normal((3 * n, 4))), sp.random_array((3 * n, n), density=0.002, random_state=2)])
    A_arrow = sp.csr_array(sp.block_diag([np.zeros((4, 4)), A_block]) + J_arrow.T @ J_arrow / (3 * n))
    C = np.zeros((n + 4, n + 4))
    C[4:, :4] = 0.1 * rng.standard_normal((n, 4))
    A_arrow_bd = sp.csr_array(sp.block_diag([50 * np.eye(4), A_block]) + sp.csr_array(C + C.T))
    # 4 dense rows around a diagonal (colours coupled only through exposures), dense rows last
    E = np.zeros((n + 4, n + 4))
    E[:n, n:] = 0.1 * rng.standard_normal((n, 4)) * (rng.random((n, 4)) < 0.5)
    A_arrow_diag = sp.csr_array(sp.diags_array(np.r_[d, np.full(4, 50.0)]) + sp.csr_array(E + E.T))
    B = rng.standard_normal((n, 4))
    B_arrow = rng.standard_normal((n + 4, 3))
    general = "cholmod" if cholmod_available() else "splu"
    for A, kind in [(A_arrow, f"arrow+{general}"), (A_arrow_bd, "arrow+block_diagonal"), (A_arrow_diag, "arrow+diagonal")]:
        solve_fn, got = factorize_spd(A, "auto", dense_max_size=10)
        assert got == kind
        np.testing.assert_allclose(A @ solve_fn(B_arrow), B_arrow, atol=1e-8)
    cases = [
        (sp.diags_array(d, format="csr"), "auto", "diagonal"),
        (A_perm, "auto", "block_diagonal"),
        (A_general, "auto", general),
        (A_general, "splu", "splu"),
        (A_general, "cg", "cg"),
        (A_general, "dense", "dense"),
    ]
    for A, method, kind in cases:
        solve_fn, got = factorize_spd(A, method, dense_max_size=10, cg_rtol=1e-13)
        assert got == kind
        X = solve_fn(B)
        np.testing.assert_allclose(A @ X, B, atol=1e-8)
        x1 = solve_fn(B[:, 0])
        np.testing.assert_allclose(A @ x1, B[:, 0], atol=1e-8)
    with pytest.raises(np.linalg.LinAlgError):
        factorize_spd(sp.diags_array(np.r_[1.0, 0.0, 2.0], format="csr"), "auto", dense_max_size=0)


@pytest.mark.skipif(not cholmod_available(), reason="cvxopt (the optional CHOLMOD solver) is not installed")
def test_cholmod_solves_like_splu_and_reports_indefinite_matrices(rng: np.random.Generator,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    n = 400
    M = sp.random_array((n, n), density=0.01, random_state=3)
    A = sp.csr_array(M @ M.T + sp.eye_array(n))
    B = rng.standard_normal((n, 3))
    solve_cholmod, kind = factorize_spd(A, "cholmod")
    assert kind == "cholmod"
    solve_splu, _ = factorize_spd(A, "splu")
    np.testing.assert_allclose(solve_cholmod(B), solve_splu(B), rtol=1e-9, atol=1e-12)
    assert solve_cholmod(B[:, 0]).shape == (n,)
    indefinite = sp.csr_array(A - 2.0 * sp.eye_array(n) * float(A.diagonal().max()))
    with pytest.raises(np.linalg.LinAlgError, match="not positive definite"):
        factorize_spd(indefinite, "cholmod")
    # without cvxopt, "auto" falls back to SuperLU and a forced "cholmod" says what to install
    monkeypatch.setattr(solver_module, "cholmod_available", lambda: False)
    assert factorize_spd(A, "auto", dense_max_size=10)[1] == "splu"
    with pytest.raises(ConfigError, match="cvxopt"):
        factorize_spd(A, "cholmod")
    with pytest.raises(ConfigError, match="cvxopt"):
        SolverOptions(linear_solver="cholmod").validate()


# ---------------------------------------------------------------------------------------------
# Stopping rules, status table, errors
# ---------------------------------------------------------------------------------------------
def linear_block(rng: np.random.Generator, m: int = 40, n: int = 3) -> FunctionBlock:
    A = rng.standard_normal((m, n))
    b = A @ np.arange(1.0, n + 1) + 0.1 * rng.standard_normal(m)
    return FunctionBlock(("x",), lambda v: A @ v["x"] - b, lambda v, a: {"x": A})


def test_status_table_is_scipys() -> None:
    assert set(STATUS_MESSAGES) == {-1, 0, 1, 2, 3, 4, 5}
    for code in (1, 2, 3, 4):
        assert STATUS_MESSAGES[code].startswith("`") or "Both" in STATUS_MESSAGES[code]


def test_status_max_iterations() -> None:
    res = solve([Term(rosenbrock_block(2))], {"x": np.array([-1.2, 1.0])}, ["x"], SolverOptions(max_iterations=3))
    assert res.status == 0 and not res.success and res.n_iterations == 3
    assert res.message == STATUS_MESSAGES[0]


@pytest.mark.parametrize("max_iterations", [3, 100])
def test_final_linearisation_off_skips_the_last_jacobians_only(max_iterations: int) -> None:
    """Without the final linearisation, a run that ends on an accepted step (at its cap of 3, or
    by the ftol/xtol rules within 100; gtol off, as it reads the gradient of a linearised point)
    lands on the same point with the same status, one Jacobian evaluation fewer and no normal
    equations."""
    x0 = {"x": np.array([-1.2, 1.0])}
    full = solve([Term(rosenbrock_block(2))], x0, ["x"], SolverOptions(max_iterations=max_iterations, gtol=0))
    short = solve([Term(rosenbrock_block(2))], x0, ["x"],
                  SolverOptions(max_iterations=max_iterations, gtol=0, final_linearisation=False))
    assert full.iterations[-1].accepted
    assert (full.status == 0) == (max_iterations == 3) and full.status != 1
    np.testing.assert_array_equal(short.values["x"], full.values["x"])
    assert short.cost == full.cost and short.status == full.status
    assert short.n_jacobian_evaluations == full.n_jacobian_evaluations - 1
    assert short.information is None and full.information is not None
    with pytest.raises(ConfigError, match="final_linearisation"):
        solve([Term(rosenbrock_block(2))], x0, ["x"], SolverOptions(final_linearisation=False, keep_jacobian=True))


def test_status_gtol(rng: np.random.Generator) -> None:
    res = solve([Term(linear_block(rng))], {"x": np.zeros(3)}, ["x"], SolverOptions(ftol=0, xtol=0, gtol=1e-9))
    assert res.status == 1 and res.success
    assert np.max(np.abs(res.information.g)) <= 1e-9


def test_status_gtol_at_exact_start(rng: np.random.Generator) -> None:
    A = rng.standard_normal((10, 2))
    block = FunctionBlock(("x",), lambda v: A @ v["x"] - A @ np.ones(2), lambda v, a: {"x": A})
    res = solve([Term(block)], {"x": np.ones(2)}, ["x"])
    assert res.status == 1 and res.n_iterations == 0 and res.cost == 0.0


def test_status_ftol(rng: np.random.Generator) -> None:
    t, y = curve_problem(rng)
    x0 = {"a": np.array([1.0, 1.0]), "k": np.array([-0.3, 1.5])}
    res = solve([Term(curve_block(t, y))], x0, ["a", "k"], SolverOptions(ftol=1e-6, xtol=0, gtol=0))
    assert res.status == 2
    last = res.iterations[-1]
    assert last.cost - last.trial_cost < 1e-6 * last.cost and last.ratio > 0.25


def test_status_xtol(rng: np.random.Generator) -> None:
    t, y = curve_problem(rng)
    x0 = {"a": np.array([1.0, 1.0]), "k": np.array([-0.3, 1.5])}
    res = solve([Term(curve_block(t, y))], x0, ["a", "k"], SolverOptions(ftol=0, xtol=1e-6, gtol=0))
    assert res.status == 3
    x = np.r_[res.values["a"], res.values["k"]]
    assert res.iterations[-1].step_norm < 1e-6 * (1e-6 + np.linalg.norm(x) + 1.0)


def test_status_ftol_and_xtol(rng: np.random.Generator) -> None:
    t, y = curve_problem(rng)
    f, j = curve_scipy(t, y)
    p = least_squares(f, np.array([1.0, 1.0, -0.3, 1.5]), jac=j, method="lm").x
    x0 = {"a": p[:2] * 1.001, "k": p[2:]}
    res = solve([Term(curve_block(t, y))], x0, ["a", "k"], SolverOptions(ftol=1e-2, xtol=1e-2, gtol=0))
    assert res.status == 4 and res.n_iterations == 1


def test_unit_tolerance_rule_stops_a_robust_fit_early_at_the_same_pose(rng: np.random.Generator) -> None:
    """A Huber fit with outliers converges linearly (IRLS); the rule on the pose step in deg and m
    stops it (status 5) well before the iteration cap, at the pose the capped run reaches."""
    block, T_true, _ = arrow_problem(rng, m=4000, n_app=200, k=10, noise=0.01)
    block.y[rng.choice(4000, 400, replace=False)] += rng.normal(0, 0.5, 400)
    x0 = {"T": ParameterBlock.se3("T", se3_exp(np.array([0.05, 0.0, -0.05, 0.02, 0.0, 0.01])) @ T_true),
          "c": ParameterBlock("c", np.full(200, 0.5))}
    term = Term(block, loss="huber", f_scale=0.02)
    capped = solve([term], x0, ["T", "c"], SolverOptions(schur_block="T", max_iterations=60, ftol=0, xtol=0, gtol=0))
    ruled = solve([term], x0, ["T", "c"], SolverOptions(schur_block="T", max_iterations=60, ftol=0, xtol=0, gtol=0,
                                                       step_block="T", step_rotation_deg=1e-4,
                                                       step_translation_m=1e-5, step_relative_cost=1e-6))
    assert capped.status == 0 and ruled.status == 5 and ruled.success
    assert ruled.n_iterations < capped.n_iterations
    diff = se3_log(ruled.values["T"] @ np.linalg.inv(capped.values["T"]))
    assert np.degrees(np.linalg.norm(diff[3:])) < 1e-3 and np.linalg.norm(diff[:3]) < 1e-4
    with pytest.raises(ConfigError, match="step_block 'nope'"):
        solve([term], x0, ["T", "c"], SolverOptions(step_block="nope"))
    with pytest.raises(ConfigError, match="step_patience"):
        solve([term], x0, ["T", "c"], SolverOptions(step_block="T", step_patience=0))


class LocationBlock:
    """``r_i = mu - y_i``: a robust location estimate, where IRLS converges linearly."""

    parameter_names = ("mu",)

    def __init__(self, y: np.ndarray) -> None:
        self.y = y

    def evaluate(self, values: Mapping[str, np.ndarray], want_jacobians: bool, active: set[str]):
        r = values["mu"][0] - self.y
        return r, ({"mu": np.ones((r.size, 1))} if want_jacobians and "mu" in active else {})


def test_extended_steps_reach_the_same_minimum_in_far_fewer_iterations(rng: np.random.Generator) -> None:
    """Most residuals in Huber's linear part: IRLS steps are short (the weights overstate the
    curvature); lengthening them to the parabola's minimum keeps the minimum and cuts the
    iterations and the evaluations."""
    term = Term(LocationBlock(rng.exponential(1.0, 2000)), loss="huber", f_scale=0.05)
    runs = [solve([term], {"mu": np.array([3.0])}, ["mu"],
                  SolverOptions(max_iterations=200, ftol=1e-12, xtol=1e-12, max_step_extension=ext))
            for ext in (1.0, 4.0)]
    plain, extended = runs
    assert plain.success and extended.success
    assert extended.values["mu"][0] == pytest.approx(plain.values["mu"][0], abs=1e-5)
    assert extended.cost <= plain.cost + 1e-9
    assert 2 * extended.n_iterations < plain.n_iterations and 2 * extended.n_evaluations < plain.n_evaluations
    with pytest.raises(ConfigError, match="max_step_extension"):
        solve([term], {"mu": np.array([3.0])}, ["mu"], SolverOptions(max_step_extension=0.5))


def test_diverged_on_nan_residuals() -> None:
    block = FunctionBlock(("x",), lambda v: np.array([v["x"][0], np.nan]), lambda v, a: {"x": np.ones((2, 1))})
    with pytest.raises(DivergedError, match="non-finite residual"):
        solve([Term(block, name="broken")], {"x": np.zeros(1)}, ["x"])


def test_diverged_on_nan_jacobian_and_trial_point() -> None:
    block = FunctionBlock(("x",), lambda v: v["x"] - 1.0, lambda v, a: {"x": np.full((1, 1), np.nan)})
    with pytest.raises(DivergedError, match="non-finite Jacobian"):
        solve([Term(block)], {"x": np.zeros(1)}, ["x"])
    # Residual defined only for x < 0.5; the first step jumps to x = 1.
    def fun(v: Mapping[str, np.ndarray]) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            return np.array([v["x"][0] - 1.0, np.sqrt(0.5 - v["x"][0]) * 1e-3])

    sqrt_block = FunctionBlock(("x",), fun, lambda v, a: {"x": np.array([[1.0], [-0.5e-3 / np.sqrt(0.5 - v["x"][0])]])})
    with pytest.raises(DivergedError, match="trial point"):
        solve([Term(sqrt_block)], {"x": np.zeros(1)}, ["x"], SolverOptions(initial_lambda=1e-12, lambda_min=1e-12))


def test_improper_input_raises(rng: np.random.Generator) -> None:
    block = linear_block(rng)
    with pytest.raises(ConfigError, match="unknown parameter block"):
        solve([Term(block)], {"x": np.zeros(3)}, ["y"])
    with pytest.raises(ConfigError, match="empty"):
        solve([Term(block)], {"x": np.zeros(3)}, [])
    with pytest.raises(ConfigError, match="depends on unknown"):
        solve([Term(block)], {"z": np.zeros(3)}, ["z"])
    with pytest.raises(ConfigError, match="schur_block"):
        solve([Term(block)], {"x": np.zeros(3)}, ["x"], SolverOptions(schur_block="T"))
    with pytest.raises(ConfigError, match="weight has shape"):
        solve([Term(block, weight=np.ones(5))], {"x": np.zeros(3)}, ["x"])
    with pytest.raises(ConfigError, match="ftol"):
        solve([Term(block)], {"x": np.zeros(3)}, ["x"], SolverOptions(ftol=-1))
    with pytest.raises(ConfigError, match="unknown robust loss"):
        solve([Term(block, loss="tukey")], {"x": np.zeros(3)}, ["x"])


def test_callable_weight_evaluated_at_each_linearisation(rng: np.random.Generator) -> None:
    t, y = curve_problem(rng, n_outliers=5)
    calls = []

    def weight(values: Mapping[str, np.ndarray]) -> np.ndarray:
        calls.append(values["a"].copy())
        return np.full(t.size, 2.0)

    x0 = {"a": np.array([1.0, 1.0]), "k": np.array([-0.3, 1.5])}
    res = solve([Term(curve_block(t, y), weight=weight)], x0, ["a", "k"], TIGHT)
    ref = solve([Term(curve_block(t, y), weight=2.0)], x0, ["a", "k"], TIGHT)
    assert len(calls) == res.n_jacobian_evaluations
    np.testing.assert_allclose(res.values["a"], ref.values["a"], rtol=1e-10)


def test_multiple_terms_and_term_bookkeeping(rng: np.random.Generator) -> None:
    """Two terms on one block equal one stacked term; slices and per-term costs add up."""
    t, y = curve_problem(rng)
    half = t.size // 2
    b1, b2 = curve_block(t[:half], y[:half]), curve_block(t[half:], y[half:])
    x0 = {"a": np.array([1.0, 1.0]), "k": np.array([-0.3, 1.5])}
    res = solve([Term(b1, weight=3.0, name="first"), Term(b2, weight=3.0, name="second")], x0, ["a", "k"], TIGHT)
    ref = solve([Term(curve_block(t, y), weight=3.0)], x0, ["a", "k"], TIGHT)
    np.testing.assert_allclose(res.values["k"], ref.values["k"], rtol=1e-9)
    assert res.term_slices["first"] == slice(0, half)
    assert sum(res.term_costs.values()) == pytest.approx(res.cost)


def test_repeated_block_coordinate_calls(rng: np.random.Generator) -> None:
    """Alternating solve() calls on two blocks converge to the joint optimum."""
    t, y = curve_problem(rng)
    blocks = {"a": ParameterBlock("a", np.array([1.0, 1.0])), "k": ParameterBlock("k", np.array([-0.5, 1.6]))}
    terms = [Term(curve_block(t, y))]
    for _ in range(200):
        blocks = dict(solve(terms, blocks, ["a"], TIGHT).blocks)
        blocks = dict(solve(terms, blocks, ["k"], TIGHT).blocks)
    joint = solve(terms, blocks, ["a", "k"], TIGHT)
    np.testing.assert_allclose(blocks["a"].value, joint.values["a"], rtol=1e-5)


@pytest.mark.slow
def test_large_arrow_problem_with_schur(rng: np.random.Generator) -> None:
    """200k residuals, 50k appearance parameters + a pose: Schur path stays sparse and converges."""
    block, T_true, c_true = arrow_problem(rng, m=200_000, n_app=50_000, k=10, noise=0.01)
    x0 = {"T": ParameterBlock.se3("T", np.eye(4)), "c": ParameterBlock("c", np.full(50_000, 0.5))}
    res = solve([Term(block, weight=100.0)], x0, ["T", "c"], SolverOptions(schur_block="T", max_iterations=20))
    assert res.success
    xi_err = np.linalg.norm(np.linalg.inv(T_true) @ res.values["T"] - np.eye(4))
    assert xi_err < 1e-2


def test_rotation_only_block_turns_about_the_target_origin(rng: np.random.Generator) -> None:
    """``ParameterBlock.se3_rotation`` + ``TangentColumns``: the solve matches scipy's over the
    rotation vector alone, and the frame's origin seen from the source frame (``-R^T t``, the
    camera centre in the LiDAR frame for ``T_cam_lidar``) does not move."""
    from lsq_calib.residuals import TangentColumns

    P = rng.uniform(-5, 5, (50, 3))
    T_true = se3_exp(np.r_[0.3, -0.2, 0.1, 0.05, -0.03, 0.02])
    Q = transform_points(T_true, P) + 0.01 * rng.standard_normal((50, 3))
    T0 = se3_exp(np.r_[0.1, 0.1, -0.1, 0.0, 0.0, 0.0])

    def fun(v: Mapping[str, np.ndarray]) -> np.ndarray:
        return (transform_points(v["T"], P) - Q).ravel()

    def jac(v: Mapping[str, np.ndarray], active) -> dict:
        return {"T": transform_points(v["T"], P, with_jacobian=True)[1].reshape(-1, 6)}

    block = TangentColumns(FunctionBlock(("T",), fun, jac), "T", slice(3, 6))
    res = solve([Term(block)], {"T": ParameterBlock.se3_rotation("T", T0)}, ["T"])
    T = res.values["T"]
    centre = lambda X: -X[:3, :3].T @ X[:3, 3]  # noqa: E731
    np.testing.assert_allclose(centre(T), centre(T0), atol=1e-12)
    ref = least_squares(lambda phi: fun({"T": se3_exp(np.r_[0, 0, 0, phi]) @ T0}), np.zeros(3), xtol=1e-14, ftol=1e-14)
    np.testing.assert_allclose(T, se3_exp(np.r_[0, 0, 0, ref.x]) @ T0, atol=1e-7)
    assert res.cost == pytest.approx(ref.cost, rel=1e-8)
