"""Covariance: Schur marginal vs full inverse, sandwich estimator, Monte-Carlo honesty, eigen report."""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pytest
import scipy.sparse as sp

from lsq_calib.covariance import (
    POSE_NAMES,
    block_covariance,
    correlation_inflation,
    eigen_report,
    marginal_covariance,
    residual_variance,
    robust_information,
    sandwich_covariance,
)
from lsq_calib.errors import ConfigError, DegenerateError
from lsq_calib.geometry import se3_exp, se3_inverse, se3_log, transform_points
from lsq_calib.solver import FunctionBlock, ParameterBlock, SolverOptions, Term, solve


def arrow_information(rng: np.random.Generator, n_app: int = 300, k: int = 6) -> sp.csr_array:
    """``J^T J`` of a random pose + block-structured appearance Jacobian (arrow-shaped H)."""
    m = 8 * n_app
    groups = rng.integers(0, n_app // 5, m)
    cols = groups[:, None] * 5 + np.arange(5)[None, :]
    J_app = sp.csr_array((rng.standard_normal(m * 5), cols.ravel(), np.arange(0, m * 5 + 1, 5)), shape=(m, n_app))
    J_pose = rng.standard_normal((m, k))
    J = sp.hstack([sp.csr_array(J_pose), J_app], format="csr")
    return sp.csr_array(J.T @ J)


class LinearBlock:
    """``r = A x + B z - y``: ``x`` (kept, k), ``z`` (nuisance)."""

    def __init__(self, A: np.ndarray, B: np.ndarray, y: np.ndarray) -> None:
        self.A, self.B, self.y = A, B, y
        self.parameter_names = ("x", "z")

    def evaluate(self, values: Mapping[str, np.ndarray], want_jacobians: bool, active: set[str]):
        r = self.A @ values["x"] + self.B @ values["z"] - self.y
        jac = {}
        if want_jacobians:
            if "x" in active:
                jac["x"] = self.A
            if "z" in active:
                jac["z"] = sp.csr_array(self.B)
        return r, jac


def fit_linear(A: np.ndarray, B: np.ndarray, y: np.ndarray, weight: float = 1.0, loss: str = "linear"):
    block = LinearBlock(A, B, y)
    values = {"x": np.zeros(A.shape[1]), "z": np.zeros(B.shape[1])}
    return solve([Term(block, weight=weight, loss=loss)], values, ["x", "z"], SolverOptions(keep_jacobian=True, schur_block="x"))


# ---------------------------------------------------------------------------------------------
# Schur marginal vs full inverse
# ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["auto", "splu", "cg", "dense"])
def test_marginal_equals_block_of_full_inverse(method: str, rng: np.random.Generator) -> None:
    H = arrow_information(rng)
    full_inv = np.linalg.inv(H.toarray())
    cov = marginal_covariance(H, slice(0, 6), method=method)
    rtol = 1e-7 if method == "cg" else 1e-10
    np.testing.assert_allclose(cov, full_inv[:6, :6], rtol=rtol, atol=0)
    # A block in the middle, given as indices, dense input, and a scale.
    keep = np.arange(100, 110)
    cov_mid = marginal_covariance(H.toarray(), keep, scale=2.5)
    np.testing.assert_allclose(cov_mid, 2.5 * full_inv[np.ix_(keep, keep)], rtol=1e-10, atol=0)


def test_marginal_ignores_unobserved_parameters(rng: np.random.Generator) -> None:
    H = arrow_information(rng).toarray()
    H_pad = np.zeros((H.shape[0] + 3,) * 2)
    H_pad[:-3, :-3] = H  # three parameters that no residual touches
    cov = marginal_covariance(sp.csr_array(H_pad), slice(0, 6))
    np.testing.assert_allclose(cov, np.linalg.inv(H)[:6, :6], rtol=1e-10)


def test_block_covariance_dof_ignores_untouched_parameters(rng: np.random.Generator) -> None:
    # 30 residuals, 3 observed parameters and 100 that no residual touches (as for Gaussians
    # outside every sampled pixel): the variance must use m - 3 degrees of freedom, not m - 103
    A = rng.normal(size=(30, 3))
    y = A @ np.array([1.0, -2.0, 0.5]) + 0.1 * rng.normal(size=30)
    block = FunctionBlock(
        ("x", "unused"),
        lambda v: A @ v["x"] - y,
        lambda v, active: {n: (A if n == "x" else sp.csr_array((30, 100))) for n in active},
    )
    res = solve([Term(block)], {"x": np.zeros(3), "unused": np.zeros(100)}, ["x", "unused"],
                SolverOptions(linear_solver="splu"))
    cov = block_covariance(res, "x", variance="classic")
    r = A @ res.values["x"] - y
    expected = (r @ r) / (30 - 3) * np.linalg.inv(A.T @ A)
    np.testing.assert_allclose(cov.cov, expected, rtol=1e-8)
    assert cov.dof == 27


def test_marginal_raises_on_unconstrained_direction(rng: np.random.Generator) -> None:
    J = rng.standard_normal((50, 6))
    J[:, 4] = 0.0
    with pytest.raises(DegenerateError, match="singular"):
        marginal_covariance(J.T @ J, slice(0, 6))
    with pytest.raises(ConfigError):
        marginal_covariance(J.T @ J, slice(6, 8))


# ---------------------------------------------------------------------------------------------
# Residual variance and the sandwich estimator
# ---------------------------------------------------------------------------------------------
def test_residual_variance_classic_and_mad(rng: np.random.Generator) -> None:
    r = 0.3 * rng.standard_normal(20000)
    assert residual_variance(r, 10) == pytest.approx(0.09, rel=0.03)
    assert residual_variance(r, 10, method="mad") == pytest.approx(0.09, rel=0.05)
    r_out = r.copy()
    r_out[:1000] = 50.0
    assert residual_variance(r_out, 10) > 10 * 0.09
    assert residual_variance(r_out, 10, method="mad") == pytest.approx(0.09, rel=0.15)
    with pytest.raises(DegenerateError):
        residual_variance(r[:5], 5)


def test_sandwich_matches_dense_formula(rng: np.random.Generator) -> None:
    m, n = 400, 12
    J = sp.csr_array(sp.random_array((m, n), density=0.4, random_state=3) + sp.csr_array(np.eye(m, n)))
    e = rng.standard_normal(m)
    groups = rng.integers(0, 40, m)
    H = sp.csr_array(J.T @ J)
    Hinv = np.linalg.inv(H.toarray())
    Jd = J.toarray()
    scores = np.zeros((40, n))
    np.add.at(scores, groups, Jd * e[:, None])
    full = Hinv @ (scores.T @ scores) @ Hinv
    keep = slice(3, 7)
    got = sandwich_covariance(H, keep, J, e, groups, small_sample=False)
    np.testing.assert_allclose(got, full[keep, keep], rtol=1e-10)
    got_cr1 = sandwich_covariance(H, keep, J, e, groups)
    np.testing.assert_allclose(got_cr1, full[keep, keep] * 40 / 39 * (m - 1) / (m - n), rtol=1e-10)
    with pytest.raises(ConfigError, match="group_ids"):
        sandwich_covariance(H, keep, J, e, groups[:-1])


def correlated_problem(rng: np.random.Generator, n_groups: int, per_group: int, rho: float, sigma: float = 0.2):
    """Linear model whose regressors and noise are both shared within groups (like neighbouring pixels)."""
    m = n_groups * per_group
    gid = np.repeat(np.arange(n_groups), per_group)
    A_group = rng.standard_normal((n_groups, 3))
    A = A_group[gid] + 0.3 * rng.standard_normal((m, 3))
    B = np.zeros((m, 0))
    noise = sigma * (np.sqrt(rho) * rng.standard_normal(n_groups)[gid] + np.sqrt(1 - rho) * rng.standard_normal(m))
    x_true = np.array([1.0, -2.0, 0.5])
    return A, B, A @ x_true + noise, x_true, gid


def test_sandwich_equals_plain_for_iid_residuals(rng: np.random.Generator) -> None:
    A, B, y, _, gid = correlated_problem(rng, n_groups=2000, per_group=10, rho=0.0)
    res = fit_linear(A, B, y)
    plain = block_covariance(res, "x", method="plain")
    sand = block_covariance(res, "x", method="sandwich", group_ids=gid)
    np.testing.assert_allclose(np.diag(sand.cov), np.diag(plain.cov), rtol=0.12)
    assert 0.85 < sand.inflation < 1.2
    assert plain.variance_scale == pytest.approx(0.04, rel=0.05)
    assert sand.n_groups == 2000 and sand.method == "sandwich"


def test_sandwich_larger_for_correlated_residuals(rng: np.random.Generator) -> None:
    A, B, y, _, gid = correlated_problem(rng, n_groups=400, per_group=25, rho=0.8)
    res = fit_linear(A, B, y)
    plain = block_covariance(res, "x", method="plain")
    sand = block_covariance(res, "x", method="sandwich", group_ids=gid)
    ungrouped = block_covariance(res, "x", method="sandwich")
    assert sand.inflation > 5.0
    assert np.all(np.diag(sand.cov) > 4.0 * np.diag(plain.cov))
    # Without groups the sandwich cannot see the correlation.
    assert correlation_inflation(plain.cov, ungrouped.cov) < 1.5
    with pytest.raises(ConfigError, match="keep_jacobian"):
        block_covariance(solve([Term(LinearBlock(A, B, y))], {"x": np.zeros(3), "z": np.zeros(0)}, ["x"]), "x", method="sandwich")


def test_monte_carlo_nees_linear_gaussian(rng: np.random.Generator) -> None:
    """Normalised error e^T Sigma^-1 e averages to the dimension (6) with nuisance parameters."""
    m, k, q, sigma = 300, 6, 20, 0.5
    A = rng.standard_normal((m, k))
    B = sp.random_array((m, q), density=0.2, random_state=5).toarray() + 0.1 * rng.standard_normal((m, q))
    x_true = rng.standard_normal(k)
    z_true = rng.standard_normal(q)
    nees_known, nees_est = [], []
    for _ in range(300):
        y = A @ x_true + B @ z_true + sigma * rng.standard_normal(m)
        res = fit_linear(A, B, y, weight=1.0 / sigma)
        err = res.values["x"] - x_true
        known = block_covariance(res, "x", variance="none").cov
        est = block_covariance(res, "x", variance="classic").cov
        nees_known.append(err @ np.linalg.solve(known, err))
        nees_est.append(err @ np.linalg.solve(est, err))
    assert np.mean(nees_known) == pytest.approx(6.0, abs=0.6)
    assert np.mean(nees_est) == pytest.approx(6.0, abs=0.7)


def test_monte_carlo_nees_correlated_groups(rng: np.random.Generator) -> None:
    """Plain covariance is over-confident with correlated residuals; the grouped sandwich is honest."""
    nees_plain, nees_sand = [], []
    for _ in range(150):
        A, B, y, x_true, gid = correlated_problem(rng, n_groups=150, per_group=20, rho=0.7)
        res = fit_linear(A, B, y)
        err = res.values["x"] - x_true
        plain = block_covariance(res, "x").cov
        sand = block_covariance(res, "x", method="sandwich", group_ids=gid).cov
        nees_plain.append(err @ np.linalg.solve(plain, err))
        nees_sand.append(err @ np.linalg.solve(sand, err))
    assert np.mean(nees_plain) > 4 * 3.0
    assert 2.4 < np.mean(nees_sand) < 3.9


def test_pose_covariance_is_left_perturbation(rng: np.random.Generator) -> None:
    """Point alignment: xi = log(T_true inv(T_hat)) has covariance block_covariance (NEES ~ 6)."""
    p_a = rng.uniform(-2, 2, (60, 3)) + np.array([0.0, 0.0, 4.0])
    T_true = se3_exp(np.array([0.3, -0.2, 1.0, 0.3, 0.2, -0.5]))
    sigma = 0.02

    def make_block(q_b: np.ndarray) -> FunctionBlock:
        def fun(v: Mapping[str, np.ndarray]) -> np.ndarray:
            return (transform_points(v["T"], p_a) - q_b).ravel()

        def jac(v: Mapping[str, np.ndarray], active: set[str]) -> dict[str, np.ndarray]:
            return {"T": transform_points(v["T"], p_a, with_jacobian=True)[1].reshape(-1, 6)}

        return FunctionBlock(("T",), fun, jac)

    nees = []
    for _ in range(200):
        q_b = transform_points(T_true, p_a) + sigma * rng.standard_normal(p_a.shape)
        res = solve([Term(make_block(q_b), weight=1.0 / sigma)], {"T": ParameterBlock.se3("T", np.eye(4))}, ["T"])
        xi = se3_log(T_true @ se3_inverse(res.values["T"]))
        cov = block_covariance(res, "T", variance="none").cov
        nees.append(xi @ np.linalg.solve(cov, xi))
    assert np.mean(nees) == pytest.approx(6.0, abs=0.7)


@pytest.mark.parametrize("variance", ["classic", "mad"])
def test_monte_carlo_nees_huber_with_outliers(variance: str, rng: np.random.Generator) -> None:
    """Huber fit with 5 % gross outliers: the M-estimator covariance is honest (NEES ~ 3)."""
    m, sigma = 800, 0.1
    A = rng.standard_normal((m, 3))
    B = np.zeros((m, 0))
    x_true = np.array([1.0, 2.0, 3.0])
    nees = []
    for _ in range(200):
        y = A @ x_true + sigma * rng.standard_normal(m)
        out = rng.choice(m, m // 20, replace=False)
        y[out] += rng.choice([-1, 1], out.size) * rng.uniform(2.0, 5.0, out.size)  # 20 to 50 sigma
        block = LinearBlock(A, B, y)
        res = solve(
            [Term(block, weight=1.0 / sigma, loss="huber", f_scale=1.5)],
            {"x": np.zeros(3), "z": np.zeros(0)},
            ["x"],
            SolverOptions(keep_jacobian=True),
        )
        err = res.values["x"] - x_true
        nees.append(err @ np.linalg.solve(block_covariance(res, "x", variance=variance).cov, err))
    if variance == "classic":
        assert np.mean(nees) == pytest.approx(3.0, abs=0.45)
    else:  # the MAD of contaminated residuals is a little too large: slightly conservative
        assert 2.2 < np.mean(nees) < 3.45


def test_robust_covariance_without_jacobian_falls_back(rng: np.random.Generator, caplog: pytest.LogCaptureFixture) -> None:
    m = 200
    A = rng.standard_normal((m, 3))
    y = A @ np.ones(3) + 0.1 * rng.standard_normal(m)
    y[:10] += 5.0
    block = LinearBlock(A, np.zeros((m, 0)), y)
    values = {"x": np.zeros(3), "z": np.zeros(0)}
    kept = solve([Term(block, weight=10.0, loss="huber")], values, ["x"], SolverOptions(keep_jacobian=True))
    bare = solve([Term(block, weight=10.0, loss="huber")], values, ["x"])
    B, psi1, exact = robust_information(kept)
    assert exact and np.all(psi1[:10] < 1e-12)  # huber outliers carry no curvature
    _, _, exact_bare = robust_information(bare)
    assert not exact_bare and "keep_jacobian" in caplog.text
    cov_kept = block_covariance(kept, "x").cov
    cov_bare = block_covariance(bare, "x").cov
    assert np.all(np.diag(cov_kept) > 0) and np.all(np.diag(cov_bare) > 0)


# ---------------------------------------------------------------------------------------------
# Eigen report
# ---------------------------------------------------------------------------------------------
def line_alignment_covariance(spread: float, rng: np.random.Generator) -> np.ndarray:
    """Pose covariance of aligning points spread along x with thickness ``spread`` (m)."""
    n = 80
    p_a = np.column_stack([rng.uniform(-5, 5, n), spread * rng.standard_normal(n), spread * rng.standard_normal(n)])
    _, J = transform_points(np.eye(4), p_a, with_jacobian=True)
    J = J.reshape(-1, 6) / 0.01  # 1 cm noise
    return marginal_covariance(J.T @ J, slice(0, 6))


def test_eigen_report_flags_unconstrained_rotation(rng: np.random.Generator) -> None:
    cov = line_alignment_covariance(1e-3, rng)
    rep = eigen_report(cov, max_condition=1e6)
    assert eigen_report(cov).condition_number == pytest.approx(rep.condition_number)
    assert not any("condition number" in w for w in eigen_report(cov).warnings)  # default 1e8
    assert rep.names == POSE_NAMES and rep.units == ("m", "m", "m", "deg", "deg", "deg")
    np.testing.assert_allclose(rep.std[3:], np.degrees(np.sqrt(np.diag(cov)[3:])))
    np.testing.assert_allclose(rep.std[:3], np.sqrt(np.diag(cov)[:3]))
    assert len(rep.poorly_constrained) == 1
    j = rep.poorly_constrained[0]
    assert j == 0 and abs(rep.eigenvectors[3, j]) > 0.99  # rotation about the line (phi_x)
    assert not rep.ok
    assert any("phi_x" in w and "poorly constrained" in w for w in rep.warnings)
    assert any("condition number" in w for w in rep.warnings)
    assert "phi_x" in rep.format()
    # The displacement column is the 1-sigma move along the eigenvector, in display units.
    d = rep.displacements[:, j]
    assert abs(d[3]) == pytest.approx(np.sqrt(rep.eigenvalues[j]) * 0.5 * abs(rep.eigenvectors[3, j]))


def test_eigen_report_quiet_on_well_constrained_problem(rng: np.random.Generator) -> None:
    cov = line_alignment_covariance(2.0, rng)
    rep = eigen_report(cov)
    assert rep.ok and rep.poorly_constrained == ()
    assert np.all(rep.std < rep.thresholds)
    # Tight thresholds turn the same covariance into warnings.
    strict = eigen_report(cov, thresholds=[1e-5] * 3 + [1e-4] * 3)
    assert len(strict.poorly_constrained) == 6


def test_eigen_report_generic_block_and_errors() -> None:
    rep = eigen_report(np.diag([4.0, 0.25]), names=["gain", "bias"], units=["", ""], thresholds=[1.0, 1.0])
    assert rep.poorly_constrained == (0,)
    np.testing.assert_allclose(rep.std, [2.0, 0.5])
    assert rep.condition_number == pytest.approx(16.0)
    with pytest.raises(ConfigError):
        eigen_report(np.eye(3), names=["a", "b"])
    with pytest.raises(ConfigError):
        eigen_report(np.full((2, 2), np.nan))
