"""The casadi projection kernel vs an independent numpy EWA implementation and finite differences."""
from __future__ import annotations

import numpy as np
import pytest

from reference_renderer import ewa_project

from lsq_calib.camera import Camera
from lsq_calib.errors import ConfigError
from lsq_calib.geometry import se3_exp, se3_from_rt, so3_exp
from lsq_calib.projection import N_DIFF, N_OUT, ProjectionKernel

CAM = Camera(700.0, 710.0, 600.0, 180.0, 1242, 375)


def numpy_q(mean, log_scale, rotation, T, dilation=0.3, cam=CAM):
    """(6,) [u, v, depth, conic] and (3,) cov2d from the reference EWA code."""
    u, v, z, conic, cov = ewa_project(mean, log_scale, rotation, T, cam.fx, cam.fy, cam.cx, cam.cy, dilation)
    return np.r_[u, v, z, conic], cov


def scene(rng, G, T):
    p_cam = np.column_stack([rng.uniform(-4, 4, G), rng.uniform(-2, 2, G), rng.uniform(4, 30, G)])
    T_inv = np.linalg.inv(T)
    means = p_cam @ T_inv[:3, :3].T + T_inv[:3, 3]
    return means, np.log(rng.uniform(0.01, 0.5, (G, 3))), rng.normal(scale=1.5, size=(G, 3))


@pytest.mark.parametrize("jit", [False, True])
def test_kernel_matches_numpy(rng, jit):
    T = se3_from_rt(so3_exp(np.array([0.4, -2.0, 0.7])), np.array([1.0, 2.0, -3.0]))
    means, ls, rot = scene(rng, 200, T)
    rot[0] = 0.0  # identity rotation: the Taylor branch
    rot[1] = [1e-6, -2e-6, 0.0]
    out = ProjectionKernel(jit=jit).project(means, ls, rot, T, CAM, dilation=0.3, want_jacobians=True)
    assert out.jacobian.shape == (200, N_OUT, N_DIFF)
    for g in range(200):
        q, cov = numpy_q(means[g], ls[g], rot[g], T)
        np.testing.assert_allclose(np.r_[out.uv[g], out.depth[g], out.conic[g]], q, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(out.cov2d[g], cov, rtol=1e-10)
    assert np.all(np.isfinite(out.jacobian))


def test_kernel_jacobian_matches_finite_differences(rng):
    T = se3_from_rt(so3_exp(np.radians(170.0) * np.array([0.0, 0.6, 0.8])), np.array([0.5, -1.0, 2.0]))
    means, ls, rot = scene(rng, 20, T)
    rot[0] = 0.0
    kernel = ProjectionKernel(jit=False)
    J = kernel.project(means, ls, rot, T, CAM, want_jacobians=True).jacobian
    eps = 1e-6
    for g in range(20):
        x0 = np.r_[means[g], ls[g], rot[g]]
        num = np.zeros((N_OUT, N_DIFF))
        for j in range(N_DIFF):
            d = np.zeros(N_DIFF)
            d[j] = eps
            qs = []
            for sgn in (1.0, -1.0):
                x = x0 + sgn * d[:9]
                T_pert = se3_exp(sgn * d[9:]) @ T  # left perturbation, as the kernel documents
                qs.append(numpy_q(x[0:3], x[3:6], x[6:9], T_pert)[0])
            num[:, j] = (qs[0] - qs[1]) / (2 * eps)
        scale = np.maximum(1.0, np.abs(num))
        assert np.all(np.abs(J[g] - num) < 1e-5 * scale), f"Gaussian {g}: {np.abs(J[g] - num).max()}"
    # the pose perturbation input of the kernel really is a left perturbation
    xi = np.array([0.01, -0.02, 0.03, 0.02, 0.01, -0.03])
    a = kernel.project(means, ls, rot, T, CAM, xi=xi)
    b = kernel.project(means, ls, rot, se3_exp(xi) @ T, CAM)
    np.testing.assert_allclose(a.uv, b.uv, rtol=1e-12)
    np.testing.assert_allclose(a.conic, b.conic, rtol=1e-9)


@pytest.mark.parametrize("jit", [False, True])
def test_zero_pose_perturbation_kernel_matches_the_general_one(rng, jit):
    """Renders use the kernel with ``xi = 0`` substituted: the same values and Jacobians as the
    general kernel evaluated at ``xi = 0``, pose columns included."""
    T = se3_from_rt(so3_exp(np.array([0.4, -2.0, 0.7])), np.array([1.0, 2.0, -3.0]))
    means, ls, rot = scene(rng, 300, T)
    rot[0] = 0.0
    k = ProjectionKernel(jit=jit)
    at_zero = k.project(means, ls, rot, T, CAM, want_jacobians=True)
    general = k.project(means, ls, rot, T, CAM, want_jacobians=True, xi=np.zeros(6))
    for name in ("uv", "depth", "conic", "cov2d", "jacobian"):
        np.testing.assert_allclose(getattr(at_zero, name), getattr(general, name), rtol=1e-13, atol=1e-13, err_msg=name)
    forward = k.project(means, ls, rot, T, CAM)
    np.testing.assert_array_equal(forward.conic, at_zero.conic)


def test_native_kernel_matches_casadi_evaluation_and_takes_rows(rng):
    """The compiled C path (threads over row ranges) gives casadi's own values to the last bit,
    for all Gaussians or a subset of rows in any order."""
    T = se3_exp(np.array([0.2, 0.1, -0.3, 0.1, 0.2, -0.1]))
    means, ls, rot = scene(rng, 2000, T)
    native = ProjectionKernel(jit=True, n_threads=2)
    if native._native is None:
        pytest.skip("no C compiler: the native projection kernel is not built")
    casadi_only = ProjectionKernel(jit=True, n_threads=1)
    casadi_only._native = None
    rows = rng.permutation(2000)[:777]
    for want in (False, True):
        a = native.project(means, ls, rot, T, CAM, want_jacobians=want, rows=rows)
        b = casadi_only.project(means, ls, rot, T, CAM, want_jacobians=want, rows=rows)
        c = casadi_only.project(means[rows], ls[rows], rot[rows], T, CAM, want_jacobians=want)
        for name in ("uv", "depth", "conic", "cov2d") + (("jacobian",) if want else ()):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
            np.testing.assert_array_equal(getattr(b, name), getattr(c, name), err_msg=name)
    empty = native.project(means, ls, rot, T, CAM, want_jacobians=True, rows=np.zeros(0, dtype=np.int64))
    assert empty.uv.shape == (0, 2) and empty.jacobian.shape == (0, N_OUT, N_DIFF)
    with pytest.raises(ConfigError, match="rows outside"):
        native.project(means, ls, rot, T, CAM, rows=np.array([2000]))


def test_native_kernel_falls_back_to_casadi_without_a_compiler(monkeypatch, caplog):
    monkeypatch.setenv("CC", "/nonexistent/cc")
    from lsq_calib import projection

    with caplog.at_level("WARNING", logger="lsq_calib.projection"):
        assert projection._native_kernel.__wrapped__() is None
    assert "casadi's evaluator" in caplog.text


def test_chunked_evaluation_matches_small_calls(rng):
    """Inputs are padded and evaluated in fixed-size chunks: any size gives the same numbers."""
    T = se3_exp(np.array([0.2, 0.1, -0.3, 0.1, 0.2, -0.1]))
    means, ls, rot = scene(rng, ProjectionKernel.CHUNK_LARGE + 301, T)
    k = ProjectionKernel(jit=False)
    big = k.project(means, ls, rot, T, CAM, want_jacobians=True)
    for lo, hi in [(0, 37), (4000, 4200), (len(means) - 5, len(means))]:
        small = k.project(means[lo:hi], ls[lo:hi], rot[lo:hi], T, CAM, want_jacobians=True)
        np.testing.assert_array_equal(small.jacobian, big.jacobian[lo:hi])
        np.testing.assert_array_equal(small.conic, big.conic[lo:hi])


def test_kernel_handles_empty_input_and_rejects_bad_threads():
    k = ProjectionKernel(jit=False)
    out = k.project(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3)), np.eye(4), CAM, want_jacobians=True)
    assert out.uv.shape == (0, 2) and out.jacobian.shape == (0, N_OUT, N_DIFF)
    with pytest.raises(ConfigError):
        ProjectionKernel(n_threads=0)
