"""Fast renderer vs the slow reference, and every Jacobian block vs central finite differences."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from reference_renderer import reference_render

from lsq_calib.camera import Camera
from lsq_calib.errors import ConfigError
from lsq_calib.geometry import se3_exp, se3_from_rt, se3_inverse, so3_exp
from lsq_calib.proxy import GaussianProxy
from lsq_calib.render import OUTPUTS, RenderConfig, render

CAM = Camera(40.0, 42.0, 19.5, 14.2, 40, 30)
# Smooth settings for finite differences: footprints so wide that their edge is ~1e-14, no early
# termination, opacities below the clamp.
SMOOTH = RenderConfig(alpha_min=0.0, footprint_sigma=8.0, transmittance_min=0.0)


def random_scene(rng: np.random.Generator, G: int, T_cam_world: np.ndarray = np.eye(4), C: int = 3,
                 max_opacity: float = 0.9) -> GaussianProxy:
    """G Gaussians 3-6 m in front of the camera, in the image, with random shapes."""
    p_cam = np.column_stack([rng.uniform(-1.6, 1.6, G), rng.uniform(-1.2, 1.2, G), rng.uniform(3.0, 6.0, G)])
    p_cam[:, :2] *= p_cam[:, 2:3] / 4.0
    means = p_cam @ se3_inverse(T_cam_world)[:3, :3].T + se3_inverse(T_cam_world)[:3, 3]
    op = rng.uniform(0.3, max_opacity, G)
    return GaussianProxy(
        means=means,
        log_scales=np.log(rng.uniform(0.08, 0.35, (G, 3))),
        rotations=rng.normal(size=(G, 3)),
        opacity_logits=np.log(op / (1 - op)),
        colors=rng.uniform(0, 1, (G, C)),
        exposure=np.array([[1.0, 0.0], [1.3, -0.1], [0.8, 0.05]]),
    )


def outputs_of(out) -> dict[str, np.ndarray]:
    return {"color": out.color.ravel(), "depth": out.depth, "inv_depth": out.inv_depth, "alpha": out.alpha}


# --------------------------------------------------------------------------- forward
@pytest.mark.parametrize("config", [RenderConfig(), SMOOTH, RenderConfig(transmittance_min=0.05, alpha_max=0.6)])
def test_full_image_matches_reference(rng, config):
    proxy = random_scene(rng, 40, max_opacity=0.99)
    out = render(proxy, CAM, np.eye(4), None, frame_index=1, config=config)
    ref = reference_render(proxy, CAM, np.eye(4), None, frame_index=1, config=config)
    assert out.color.shape == (CAM.width * CAM.height, 3)
    for name in OUTPUTS:
        np.testing.assert_allclose(getattr(out, name), ref[name], atol=1e-9, err_msg=name)
    assert out.alpha.max() > 0.5  # the scene is really rendered
    assert out.n_pairs >= out.n_pairs_used > 0


def test_sampled_pixels_match_reference_and_full_render(rng):
    proxy = random_scene(rng, 30)
    pixels = np.column_stack([rng.uniform(-3, 43, 300), rng.uniform(-3, 33, 300)])  # sub-pixel, some outside
    pixels[:20] = pixels[20:40]  # duplicates are allowed
    out = render(proxy, CAM, np.eye(4), pixels, config=RenderConfig(tile_size=5))
    ref = reference_render(proxy, CAM, np.eye(4), pixels)
    for name in OUTPUTS:
        np.testing.assert_allclose(getattr(out, name), ref[name], atol=1e-9, err_msg=name)
    # integer samples agree with the full image at those pixels
    full = render(proxy, CAM, np.eye(4))
    ij = np.column_stack([rng.integers(0, CAM.width, 200), rng.integers(0, CAM.height, 200)])
    samp = render(proxy, CAM, np.eye(4), ij.astype(float))
    np.testing.assert_allclose(samp.color, full.color[ij[:, 1] * CAM.width + ij[:, 0]], atol=1e-12)


def test_sparse_samples_cull_gaussians_but_keep_the_result(rng):
    """Few samples: most Gaussians are culled on the sample occupancy grid before projection."""
    proxy = random_scene(rng, 50)
    pixels = np.column_stack([rng.uniform(0, 39, 6), rng.uniform(0, 29, 6)])
    out = render(proxy, CAM, np.eye(4), pixels, want_jacobians=True)
    ref = reference_render(proxy, CAM, np.eye(4), pixels)
    for name in OUTPUTS:
        np.testing.assert_allclose(getattr(out, name), ref[name], atol=1e-9, err_msg=name)
    assert 0 < out.n_visible < 50


def test_pyramid_level_renders_same_scene(rng):
    proxy = random_scene(rng, 30)
    half = CAM.scaled(0.5)
    out = render(proxy, half, np.eye(4), None)
    ref = reference_render(proxy, half, np.eye(4), None)
    assert out.alpha.shape == (half.width * half.height,)
    np.testing.assert_allclose(out.color, ref["color"], atol=1e-9)


def test_early_termination_and_clamp_change_the_result(rng):
    proxy = random_scene(rng, 40, max_opacity=0.999)
    a = render(proxy, CAM, np.eye(4), config=RenderConfig(transmittance_min=0.0, alpha_max=0.999))
    b = render(proxy, CAM, np.eye(4), config=RenderConfig(transmittance_min=0.2, alpha_max=0.5))
    assert b.n_pairs_used < a.n_pairs_used
    assert np.abs(a.alpha - b.alpha).max() > 0.1


def test_empty_and_bad_inputs(rng):
    proxy = random_scene(rng, 5)
    behind = se3_from_rt(so3_exp(np.array([0.0, np.pi, 0.0])), np.zeros(3))
    out = render(proxy, CAM, behind, None, frame_index=1, want_jacobians=True)
    assert out.n_pairs == 0 and np.all(out.alpha == 0) and np.allclose(out.color, -0.1)
    assert out.param_jacobians["color"].shape == (CAM.width * CAM.height * 3, proxy.n_params)
    with pytest.raises(ConfigError):
        render(proxy, CAM, np.eye(4), blocks=("nonsense",))
    with pytest.raises(ConfigError):
        render(proxy, CAM, np.eye(4), frame_index=7)
    with pytest.raises(ConfigError):
        render(proxy, CAM, np.eye(4), pixels=np.array([[1e6, 3.0]]))


# --------------------------------------------------------------------------- Jacobians
def fd_param_jacobian(proxy, T, pixels, frame, config, columns):
    """Central differences (n_rows, len(columns)) of every output over flat-vector columns."""
    x0 = proxy.to_vector()
    eps = 1e-6
    cols = {name: [] for name in OUTPUTS}
    for j in columns:
        xp, xm = x0.copy(), x0.copy()
        xp[j] += eps
        xm[j] -= eps
        op = outputs_of(render(proxy.from_vector(xp), CAM, T, pixels, frame, config=config))
        om = outputs_of(render(proxy.from_vector(xm), CAM, T, pixels, frame, config=config))
        for name in OUTPUTS:
            cols[name].append((op[name] - om[name]) / (2 * eps))
    return {name: np.column_stack(c) for name, c in cols.items()}


def fd_pose_jacobian(proxy, T, pixels, frame, config):
    eps = 1e-6
    cols = {name: [] for name in OUTPUTS}
    for j in range(6):
        d = np.zeros(6)
        d[j] = eps
        op = outputs_of(render(proxy, CAM, se3_exp(d) @ T, pixels, frame, config=config))
        om = outputs_of(render(proxy, CAM, se3_exp(-d) @ T, pixels, frame, config=config))
        for name in OUTPUTS:
            cols[name].append((op[name] - om[name]) / (2 * eps))
    return {name: np.column_stack(c) for name, c in cols.items()}


def assert_close(analytic, numeric, what):
    scale = max(1.0, np.abs(numeric).max())
    err = np.abs(analytic - numeric).max()
    assert err < 2e-6 * scale, f"{what}: max error {err:.3g} (scale {scale:.3g})"


@pytest.mark.parametrize("sampled", [False, True])
def test_param_jacobians_match_finite_differences(rng, sampled):
    T = se3_exp(np.array([0.1, -0.05, 0.2, 0.05, -0.1, 0.08]))
    proxy = random_scene(rng, 12, T_cam_world=T)
    pixels = None
    if sampled:
        pixels = np.column_stack([rng.uniform(0, 39, 150), rng.uniform(0, 29, 150)])
    out = render(proxy, CAM, T, pixels, frame_index=2, want_jacobians=True, config=SMOOTH)
    sl = proxy.block_slices()
    # every column of small blocks, a random subset of the large ones
    columns = np.concatenate([rng.choice(np.arange(sl[b].start, sl[b].stop), size=min(12, sl[b].stop - sl[b].start),
                                         replace=False) for b in ("means", "log_scales", "rotations", "opacities",
                                                                  "colors")] + [np.arange(sl["exposure"].start,
                                                                                          sl["exposure"].stop)])
    fd = fd_param_jacobian(proxy, T, pixels, 2, SMOOTH, columns)
    for name in OUTPUTS:
        J = out.param_jacobians[name]
        assert sp.isspmatrix_csr(J) and J.shape[1] == proxy.n_params
        analytic = J[:, columns].toarray()
        assert np.abs(fd[name]).max() > 1e-3, f"{name}: finite differences are all zero: test is vacuous"
        for b in ("means", "log_scales", "rotations", "opacities", "colors", "exposure"):
            m = (columns >= sl[b].start) & (columns < sl[b].stop)
            assert_close(analytic[:, m], fd[name][:, m], f"{name} wrt {b}")


@pytest.mark.parametrize("angle_deg", [10.0, 170.0])
def test_pose_jacobians_match_finite_differences(rng, angle_deg):
    axis = np.array([0.3, -0.8, 0.5]) / np.linalg.norm([0.3, -0.8, 0.5])
    T = se3_from_rt(so3_exp(np.radians(angle_deg) * axis), np.array([2.0, -1.0, 5.0]))
    proxy = random_scene(rng, 15, T_cam_world=T)
    out = render(proxy, CAM, T, None, frame_index=1, want_jacobians=True, config=SMOOTH)
    fd = fd_pose_jacobian(proxy, T, None, 1, SMOOTH)
    for name in OUTPUTS:
        assert np.abs(fd[name]).max() > 1e-2
        assert_close(out.pose_jacobians[name], fd[name], f"pose {name}")


def test_jacobians_with_clamp_and_termination_match_finite_differences(rng):
    """Default settings (clamp, termination, alpha_min footprints): exact for the function as
    evaluated; random points avoid the measure-zero switches, so FD agrees."""
    config = RenderConfig(transmittance_min=0.05, alpha_max=0.8, alpha_min=1e-3, footprint_sigma=4.0)
    proxy = random_scene(rng, 25, max_opacity=0.99)
    pixels = np.column_stack([rng.uniform(0, 39, 120), rng.uniform(0, 29, 120)])
    out = render(proxy, CAM, np.eye(4), pixels, want_jacobians=True, config=config)
    assert out.n_pairs_used < out.n_pairs  # termination really happens in this scene
    fd_pose = fd_pose_jacobian(proxy, np.eye(4), pixels, None, config)
    cols = np.arange(proxy.block_slices()["opacities"].start, proxy.block_slices()["colors"].stop)
    fd_par = fd_param_jacobian(proxy, np.eye(4), pixels, None, config, cols)
    for name in OUTPUTS:
        # loosened for the rare FD step that crosses a footprint edge (jump <= alpha_min)
        err = np.abs(out.pose_jacobians[name] - fd_pose[name])
        assert np.median(err) < 1e-6 and np.mean(err < 1e-4 * max(1, np.abs(fd_pose[name]).max())) > 0.99, name
        err = np.abs(out.param_jacobians[name][:, cols].toarray() - fd_par[name])
        assert np.mean(err < 1e-5) > 0.99, name


def test_block_selection_fills_only_requested_columns(rng):
    proxy = random_scene(rng, 10)
    out = render(proxy, CAM, np.eye(4), None, frame_index=0, want_jacobians=True, config=SMOOTH,
                 blocks=("colors", "exposure"), outputs=("color",))
    assert set(out.param_jacobians) == {"color"} and not out.pose_jacobians
    J = out.param_jacobians["color"].tocoo()
    sl = proxy.block_slices()
    assert J.nnz > 0 and np.all(J.col >= sl["colors"].start)
    # colour is linear in the colours: J_colors @ colors + bias reproduces the render
    x = proxy.to_vector()
    pred = out.param_jacobians["color"][:, sl["colors"]] @ x[sl["colors"]]
    np.testing.assert_allclose(pred, out.color.ravel(), atol=1e-12)
