"""Residual blocks: Jacobians vs central finite differences, zero residuals at a synthetic truth,
the volumetric soft mask, block selection, and the proxy <-> solver value mapping."""
from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from lsq_calib.camera import Camera
from lsq_calib.errors import ConfigError
from lsq_calib.geometry import se3_exp, se3_from_rt, se3_inverse, so3_exp, transform_points
from lsq_calib.proxy import GaussianProxy
from lsq_calib.render import RenderConfig, render
from lsq_calib.residuals import (
    APPEARANCE_BLOCKS,
    EXTRINSIC,
    GEOMETRY_BLOCKS,
    PROXY_BLOCKS,
    DenseDepthResidual,
    FrameSamples,
    PhotometricResidual,
    SharedVisibility,
    SparseDepthResidual,
    proxy_from_values,
    proxy_values,
    split_param_jacobian,
    virtual_pose,
)
from lsq_calib.sampling import lidar_inverse_depth_samples

CAM = Camera(40.0, 42.0, 19.5, 14.2, 40, 30)
# smooth settings for finite differences: wide footprints whose edge is ~1e-14, no early termination
SMOOTH = RenderConfig(alpha_min=0.0, footprint_sigma=8.0, transmittance_min=0.0)
# LiDAR x forward, y left, z up -> camera x right, y down, z forward, plus a small offset
R_CAM_LIDAR0 = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
T_CAM_LIDAR = se3_from_rt(so3_exp(np.array([0.02, -0.03, 0.01])) @ R_CAM_LIDAR0, np.array([0.05, -0.08, -0.12]))
T_WORLD_LIDAR = np.stack([se3_exp(np.array([0.3 * i, 0.05 * i, 0.01 * i, 0.0, 0.01 * i, 0.02 * i])) for i in range(3)])
EXPOSURE = np.array([[1.0, 0.0], [1.2, -0.1], [0.9, 0.05]])


def T_cam_world(t: int, T_cam_lidar: np.ndarray = T_CAM_LIDAR) -> np.ndarray:
    return T_cam_lidar @ se3_inverse(T_WORLD_LIDAR[t])


def random_scene(rng: np.random.Generator, G: int = 60, C: int = 1) -> GaussianProxy:
    """G Gaussians 3.5-6 m in front of camera 0 (also seen by the other frames and virtual views)."""
    p_cam = np.column_stack([rng.uniform(-1.6, 1.6, G), rng.uniform(-1.2, 1.2, G), rng.uniform(3.5, 6.0, G)])
    p_cam[:, :2] *= p_cam[:, 2:3] / 4.0
    op = rng.uniform(0.3, 0.9, G)
    return GaussianProxy(
        means=transform_points(se3_inverse(T_cam_world(0)), p_cam),
        log_scales=np.log(rng.uniform(0.15, 0.4, (G, 3))),
        rotations=rng.normal(size=(G, 3)),
        opacity_logits=np.log(op / (1 - op)),
        colors=rng.uniform(0, 1, (G, C)),
        exposure=EXPOSURE,
    )


def plane_scene(z0: float, T_cam_world_plane: np.ndarray, spacing: float = 0.2, C: int = 1) -> GaussianProxy:
    """Opaque disc Gaussians whose means lie on the plane z = z0 of the camera ``T_cam_world_plane``.

    Every mean has the same camera depth, so that camera renders ``depth / alpha = z0`` exactly.
    """
    x, y = np.meshgrid(np.arange(-4.0, 4.0 + 1e-9, spacing), np.arange(-3.0, 3.0 + 1e-9, spacing))
    p_cam = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z0)])
    G = len(p_cam)
    return GaussianProxy(
        means=transform_points(se3_inverse(T_cam_world_plane), p_cam),
        log_scales=np.log(np.full((G, 3), 1.2 * spacing)),
        rotations=np.zeros((G, 3)),
        opacity_logits=np.full(G, np.log(0.95 / 0.05)),
        colors=np.full((G, C), 0.5),
        exposure=EXPOSURE,
    )


def values_of(proxy: GaussianProxy, T_cam_lidar: np.ndarray = T_CAM_LIDAR) -> dict[str, np.ndarray]:
    values = proxy_values(proxy)
    values[EXTRINSIC] = T_cam_lidar
    return values


def covered_pixels(rng, proxy, T, n, min_alpha=0.7, margin=3.0) -> np.ndarray:
    """n sub-pixel samples where the proxy renders alpha >= min_alpha from pose T."""
    cand = np.column_stack([rng.uniform(margin, CAM.width - 1 - margin, 20 * n),
                            rng.uniform(margin, CAM.height - 1 - margin, 20 * n)])
    alpha = render(proxy, CAM, T, cand, config=SMOOTH).alpha
    good = cand[alpha >= min_alpha]
    assert len(good) >= n, "test scene too sparse"
    return good[:n]


def smooth_image(shape, phase: float) -> np.ndarray:
    v, u = np.mgrid[0 : shape[0], 0 : shape[1]].astype(float)
    return (0.5 + 0.2 * np.sin(0.11 * u + 0.07 * v + phase) + 0.15 * np.cos(0.09 * v - 0.05 * u)).astype(np.float32)


# --------------------------------------------------------------------------- block factories
def make_block(kind: str, rng: np.random.Generator):
    """(block, values, active names to check) for each residual kind on a random scene."""
    if kind == "photometric3":
        proxy = random_scene(rng, C=3)
    else:
        proxy = random_scene(rng)
    values = values_of(proxy)
    if kind in ("sparse", "dense"):
        samples = [FrameSamples(t, covered_pixels(rng, proxy, virtual_pose(T_CAM_LIDAR, se3_inverse(T_WORLD_LIDAR[t])), 25),
                                rng.uniform(0.15, 0.3, 25)) for t in (0, 1)]
        if kind == "sparse":
            block = SparseDepthResidual(proxy, CAM, T_WORLD_LIDAR, samples, SMOOTH)
        else:
            block = DenseDepthResidual(proxy, CAM, T_WORLD_LIDAR, samples, beta=5.0, tau=0.05, render_config=SMOOTH)
    elif kind.startswith("photometric"):
        C = proxy.n_channels
        samples = [FrameSamples(t, covered_pixels(rng, proxy, T_cam_world(t), 20, min_alpha=0.0),
                                rng.uniform(0, 1, (20, C))) for t in (1, 2)]
        block = PhotometricResidual(proxy, CAM, T_WORLD_LIDAR, samples, SMOOTH)
    return block, values


def fd_extrinsic(block, values, eps=1e-6) -> np.ndarray:
    cols = []
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        vp, vm = dict(values), dict(values)
        vp[EXTRINSIC] = se3_exp(d) @ values[EXTRINSIC]
        vm[EXTRINSIC] = se3_exp(-d) @ values[EXTRINSIC]
        cols.append((block.evaluate(vp, False, set())[0] - block.evaluate(vm, False, set())[0]) / (2 * eps))
    return np.column_stack(cols)


def fd_direction(block, values, name, direction, eps=1e-6) -> np.ndarray:
    vp, vm = dict(values), dict(values)
    vp[name] = values[name] + eps * direction
    vm[name] = values[name] - eps * direction
    return (block.evaluate(vp, False, set())[0] - block.evaluate(vm, False, set())[0]) / (2 * eps)


def dense(J) -> np.ndarray:
    return J.toarray() if sp.issparse(J) else np.asarray(J)


KINDS = ["sparse", "dense", "photometric", "photometric3"]


@pytest.mark.parametrize("kind", KINDS)
def test_jacobians_match_finite_differences(rng, kind):
    block, values = make_block(kind, rng)
    names = set(block.parameter_names)
    r, J = block.evaluate(values, True, names)
    assert set(J) == names
    m = r.size
    assert m == block.n_residuals
    J_ext = dense(J[EXTRINSIC])
    assert J_ext.shape == (m, 6)
    J_fd = fd_extrinsic(block, values)
    assert np.abs(J_fd).max() > 1e-3  # the residual really depends on the extrinsic
    rtol, atol = 1e-5, 1e-7
    np.testing.assert_allclose(J_ext, J_fd, rtol=rtol, atol=atol * np.abs(J_fd).max())
    for name in sorted(names - {EXTRINSIC}):
        Jb = dense(J[name])
        assert Jb.shape == (m, values[name].size), name
        # a random direction checks every column at once; three single columns check placement
        direction = rng.normal(size=values[name].size)
        fd = fd_direction(block, values, name, direction)
        if kind.startswith("photometric") and name in GEOMETRY_BLOCKS + ("colors", "opacities"):
            assert np.abs(fd).max() > 1e-4, name
        np.testing.assert_allclose(Jb @ direction, fd, rtol=rtol, atol=atol * max(np.abs(fd).max(), 1e-3),
                                   err_msg=name)
        used = np.flatnonzero(np.abs(Jb).sum(axis=0) > 0)
        for j in rng.choice(used, size=min(3, used.size), replace=False):
            e = np.zeros(values[name].size)
            e[j] = 1.0
            np.testing.assert_allclose(Jb[:, j], fd_direction(block, values, name, e), rtol=rtol,
                                       atol=atol * max(np.abs(Jb).max(), 1e-3), err_msg=f"{name}[{j}]")


@pytest.mark.parametrize("kind", ["sparse", "dense"])
def test_depth_jacobian_has_no_translation_columns(rng, kind):
    block, values = make_block(kind, rng)
    _, J = block.evaluate(values, True, {EXTRINSIC})
    assert set(J) == {EXTRINSIC}
    assert np.all(J[EXTRINSIC][:, :3] == 0.0)
    assert np.abs(J[EXTRINSIC][:, 3:]).max() > 1e-3
    # and a translation of the extrinsic indeed leaves the residual unchanged
    moved = dict(values)
    moved[EXTRINSIC] = se3_exp(np.array([0.3, -0.2, 0.5, 0, 0, 0])) @ values[EXTRINSIC]
    np.testing.assert_array_equal(block.evaluate(moved, False, set())[0], block.evaluate(values, False, set())[0])


@pytest.mark.parametrize("kind", ["sparse", "photometric3"])
def test_active_restricts_the_returned_jacobians(rng, kind):
    block, values = make_block(kind, rng)
    r_all, _ = block.evaluate(values, False, set(block.parameter_names))
    for active in ({"means"}, {EXTRINSIC}, {"opacities", "rotations"}, {"exposure", "colors"}, set()):
        r, J = block.evaluate(values, True, active)
        np.testing.assert_array_equal(r, r_all)
        assert set(J) == active & set(block.parameter_names)
    _, J = block.evaluate(values, False, set(block.parameter_names))
    assert J == {}
    # restricting the blocks gives the same numbers as computing all of them
    _, J_all = block.evaluate(values, True, set(block.parameter_names))
    _, J_one = block.evaluate(values, True, {"log_scales"})
    np.testing.assert_array_equal(dense(J_one["log_scales"]), dense(J_all["log_scales"]))


@pytest.mark.parametrize("kind", ["sparse", "dense"])
def test_a_point_rendered_once_gives_the_jacobians_of_a_fresh_render(rng, kind):
    """The forward passes of the last point are reused for its Jacobians (an accepted LM trial),
    with the numbers of a block that never saw the point; a new point is rendered anew."""
    block, values = make_block(kind, rng)
    names = set(block.parameter_names)
    r_trial, _ = block.evaluate(values, False, names)
    r, J = block.evaluate(values, True, names)
    fresh = type(block).__new__(type(block))
    fresh.__dict__.update(block.__dict__, _passes=None, _cache=None)
    r_ref, J_ref = fresh.evaluate(values, True, names)
    np.testing.assert_array_equal(r, r_trial)
    np.testing.assert_array_equal(r, r_ref)
    for name in J_ref:
        np.testing.assert_array_equal(dense(J[name]), dense(J_ref[name]))
    moved = dict(values, means=values["means"] + 0.01)
    r_moved, _ = block.evaluate(moved, True, names)
    r_moved_ref, _ = fresh.evaluate(moved, False, names)
    np.testing.assert_array_equal(r_moved, r_moved_ref)
    assert not np.array_equal(r_moved, r)


def test_terms_sharing_visibility_render_what_they_render_alone(rng, monkeypatch):
    """A sparse and a dense term pooling their pixels in one SharedVisibility give the residuals
    and Jacobians they give alone, with one visible set per frame and point instead of two."""
    import lsq_calib.residuals.base as base

    proxy = random_scene(rng)
    values = values_of(proxy)

    def samples(seed):
        g = np.random.default_rng(seed)
        return [FrameSamples(t, covered_pixels(g, proxy, virtual_pose(T_CAM_LIDAR, se3_inverse(T_WORLD_LIDAR[t])), 25),
                             g.uniform(0.15, 0.3, 25)) for t in (0, 1)]

    sparse_px, dense_px = samples(1), samples(2)
    shared = SharedVisibility()
    pair = [SparseDepthResidual(proxy, CAM, T_WORLD_LIDAR, sparse_px, SMOOTH, shared),
            DenseDepthResidual(proxy, CAM, T_WORLD_LIDAR, dense_px, beta=5.0, tau=0.05, render_config=SMOOTH,
                               visibility=shared)]
    alone = [SparseDepthResidual(proxy, CAM, T_WORLD_LIDAR, sparse_px, SMOOTH),
             DenseDepthResidual(proxy, CAM, T_WORLD_LIDAR, dense_px, beta=5.0, tau=0.05, render_config=SMOOTH)]
    calls = []
    real = base.visible_gaussians
    monkeypatch.setattr(base, "visible_gaussians", lambda *a, **k: calls.append(1) or real(*a, **k))
    names = set(pair[0].parameter_names)
    for a, b in zip(pair, alone):
        r_a, J_a = a.evaluate(values, True, names)
        r_b, J_b = b.evaluate(values, True, names)
        np.testing.assert_array_equal(r_a, r_b)
        for name in J_b:
            np.testing.assert_array_equal(dense(J_a[name]), dense(J_b[name]))
    assert len(calls) == 2  # one per frame, for both terms


def test_parameter_names():
    assert PROXY_BLOCKS == GEOMETRY_BLOCKS + APPEARANCE_BLOCKS
    assert SparseDepthResidual.parameter_names == (EXTRINSIC,) + GEOMETRY_BLOCKS
    assert DenseDepthResidual.parameter_names == (EXTRINSIC,) + GEOMETRY_BLOCKS
    assert PhotometricResidual.parameter_names == (EXTRINSIC,) + PROXY_BLOCKS


# --------------------------------------------------------------------------- synthetic truth
def test_photometric_is_zero_at_its_own_render_and_sees_exposure(rng):
    proxy = random_scene(rng, C=3)
    px = covered_pixels(rng, proxy, T_cam_world(2), 30, min_alpha=0.0)
    raw = render(proxy, CAM, T_cam_world(2), px, None, config=SMOOTH).color
    target = EXPOSURE[2, 0] * raw + EXPOSURE[2, 1]  # gain and bias of frame 2, applied once
    block = PhotometricResidual(proxy, CAM, T_WORLD_LIDAR, [FrameSamples(2, px, target)], SMOOTH)
    r, _ = block.evaluate(values_of(proxy), False, set())
    np.testing.assert_allclose(r, 0.0, atol=1e-12)
    assert r.shape == (90,)
    # a wrong extrinsic or exposure breaks it
    off = values_of(proxy, se3_exp(np.array([0.05, 0, 0, 0, 0.01, 0])) @ T_CAM_LIDAR)
    assert np.abs(block.evaluate(off, False, set())[0]).max() > 1e-3
    expo = values_of(proxy)
    expo["exposure"] = expo["exposure"] + 0.01
    np.testing.assert_allclose(block.evaluate(expo, False, set())[0], -(0.01 * raw + 0.01).ravel(), atol=1e-12)


def test_sparse_depth_of_a_wall_matches_lidar_through_the_virtual_camera(rng):
    # a wall 5 m ahead of the *virtual* camera of frame 1; the scan sees it from the LiDAR origin
    z0 = 5.0
    T_v1 = virtual_pose(T_CAM_LIDAR, se3_inverse(T_WORLD_LIDAR[1]))
    proxy = plane_scene(z0, T_v1)
    x, y = rng.uniform(-3, 3, 4000), rng.uniform(-2.5, 2.5, 4000)
    p_virtual = np.column_stack([x, y, np.full(x.size, z0)])
    scan_lidar = p_virtual @ T_CAM_LIDAR[:3, :3]  # R^T p: the LiDAR frame (same origin)
    px, inv_depth = lidar_inverse_depth_samples(CAM, T_CAM_LIDAR[:3, :3], scan_lidar)
    assert len(px) > 500
    np.testing.assert_allclose(inv_depth, 1.0 / z0)
    block = SparseDepthResidual(proxy, CAM, T_WORLD_LIDAR, [FrameSamples(1, px, inv_depth)], RenderConfig())
    r, _ = block.evaluate(values_of(proxy), False, set())
    # unnormalised inverse depth: alpha / z0 with alpha ~ 1 - 1e-6 on a dense opaque wall
    assert np.abs(r).max() < 1e-4 / z0
    # the dense block has the same residual (its targets come from the map instead of one scan)
    dense_block = DenseDepthResidual(proxy, CAM, T_WORLD_LIDAR, [FrameSamples(1, px, inv_depth)])
    np.testing.assert_array_equal(dense_block.evaluate(values_of(proxy), False, set())[0], r)
    # rendering from the true camera (with the lever arm) would be off by ~ t_z / z0^2
    true_cam = render(proxy, CAM, T_cam_world(1), px, config=RenderConfig())
    assert np.abs(true_cam.inv_depth - inv_depth).max() > 10 * np.abs(r).max()
    assert np.abs(block.evaluate(values_of(proxy, se3_exp(np.array([0, 0, 0, 0.02, 0, 0])) @ T_CAM_LIDAR),
                                 False, set())[0]).max() > 1e-3


# --------------------------------------------------------------------------- dense-depth weights
def test_dense_weights_follow_the_soft_mask_formula():
    # wall at z0 = 5 m in the virtual view of frame 0: D_rend = depth / alpha = 5 exactly, alpha ~ 1
    z0 = 5.0
    proxy = plane_scene(z0, virtual_pose(T_CAM_LIDAR, se3_inverse(T_WORLD_LIDAR[0])))
    px = np.array([[10.0, 10.0], [20.0, 15.0], [30.0, 20.0]])
    D_dense = np.array([4.0, 5.25, 8.0])  # in front of, at the margin of, and 3 m behind the wall
    block = DenseDepthResidual(proxy, CAM, T_WORLD_LIDAR, [FrameSamples(0, px, 1.0 / D_dense)], beta=5.0, tau=0.05)
    values = values_of(proxy)
    M, W = block.soft_mask(values)
    assert np.all(M)
    # by hand: sigmoid(5 (5 * 1.05 - D)) = sigmoid(6.25), sigmoid(0), sigmoid(-13.75)
    np.testing.assert_allclose(W, [0.99807298, 0.5, 1.0677e-6], rtol=1e-4)
    # sqrt(W / sum W), sum W = 1.49807405
    np.testing.assert_allclose(block.weights(values), [0.81623, 0.57772, 8.4424e-4], rtol=1e-4)
    off = DenseDepthResidual(proxy, CAM, T_WORLD_LIDAR, [FrameSamples(0, px, 1.0 / D_dense)], beta=5.0, tau=0.05,
                             use_soft_mask=False)
    np.testing.assert_allclose(off.weights(values), np.full(3, np.sqrt(1 / 3)), rtol=1e-9)


def test_dense_weights_zero_where_alpha_is_low(rng):
    proxy = random_scene(rng, G=15)
    T_v = virtual_pose(T_CAM_LIDAR, se3_inverse(T_WORLD_LIDAR[0]))
    px = np.column_stack([rng.uniform(0, 39, 200), rng.uniform(0, 29, 200)])
    target = rng.uniform(0.1, 0.4, 200)
    block = DenseDepthResidual(proxy, CAM, T_WORLD_LIDAR, [FrameSamples(0, px, target)], beta=3.0, tau=0.1,
                               render_config=SMOOTH)
    values = values_of(proxy)
    w = block.weights(values)
    out = render(proxy, CAM, T_v, px, config=SMOOTH)
    M = out.alpha > 0.5
    assert M.any() and (~M).any()
    W = 1.0 / (1.0 + np.exp(-3.0 * (out.depth / out.alpha * 1.1 - 1.0 / target)))
    np.testing.assert_allclose(w, np.sqrt(M * W / (np.sum(M * W) + 1e-9)), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(np.sum(w**2), 1.0, rtol=1e-6)
    # the weight follows the values it is given (a moved scene), not a stale evaluation
    moved = dict(values)
    moved["means"] = values["means"] + np.tile([0.0, 0.0, 0.5], proxy.n_gaussians)
    block.evaluate(values, False, set())
    assert not np.allclose(block.weights(moved), w)
    np.testing.assert_allclose(block.weights(values), w)


# --------------------------------------------------------------------------- values, groups, input checks
def test_proxy_values_round_trip_without_copies(rng):
    a, b = random_scene(rng, G=7, C=3), random_scene(rng, G=7, C=3)
    values = proxy_values(b)
    assert set(values) == set(PROXY_BLOCKS) and all(v.ndim == 1 for v in values.values())
    np.testing.assert_array_equal(np.concatenate([values[n] for n in PROXY_BLOCKS]), b.to_vector())
    c = proxy_from_values(a, values)
    np.testing.assert_array_equal(c.to_vector(), b.to_vector())
    assert np.shares_memory(c.means, values["means"])  # reshaped, not copied
    only = proxy_from_values(a, {"colors": values["colors"], EXTRINSIC: np.eye(4)})
    assert only.means is a.means and np.array_equal(only.colors, b.colors)
    assert proxy_from_values(a, {}) is a
    with pytest.raises(ConfigError):
        proxy_from_values(a, {"means": np.zeros(5)})


def test_split_param_jacobian_columns(rng):
    proxy = random_scene(rng, G=5)
    sl = proxy.block_slices()
    J = sp.random(4, proxy.n_params, density=0.5, random_state=1, format="csr")
    parts = split_param_jacobian(J, sl, ["rotations", "exposure", "nonsense"])
    assert set(parts) == {"rotations", "exposure"}
    np.testing.assert_array_equal(parts["rotations"].toarray(), J.toarray()[:, sl["rotations"]])


def test_sample_groups_follow_frames_and_tiles(rng):
    block, _ = make_block("photometric3", rng)
    groups = block.sample_groups(8)
    assert groups.shape == (block.n_residuals,)
    assert set(np.unique(groups)) == set(range(groups.max() + 1))
    g = groups.reshape(-1, 3)
    assert np.all(g == g[:, :1])  # channels of a pixel share a group
    n0 = block.samples[0].n
    assert not set(g[:n0, 0]) & set(g[n0:, 0])  # frames never share a group
    px = block.samples[0].pixels
    same_tile = np.all(np.floor((px[:, None] + 0.5) / 8) == np.floor((px[None] + 0.5) / 8), axis=2)
    np.testing.assert_array_equal(g[:n0, 0][:, None] == g[:n0, 0][None], same_tile)


def test_bad_inputs_are_config_errors(rng):
    proxy = random_scene(rng, G=5)
    px = np.zeros((3, 2)) + 10
    with pytest.raises(ConfigError):
        PhotometricResidual(proxy, CAM, T_WORLD_LIDAR, [FrameSamples(0, px, np.zeros((3, 3)))])  # C mismatch
    with pytest.raises(ConfigError):
        SparseDepthResidual(proxy, CAM, T_WORLD_LIDAR, [FrameSamples(5, px, np.ones(3))])  # no such frame
    with pytest.raises(ConfigError):
        SparseDepthResidual(proxy, CAM, T_WORLD_LIDAR, [FrameSamples(0, px, np.zeros(3))])  # no inverse depth
    with pytest.raises(ConfigError):
        SparseDepthResidual(proxy, CAM, T_WORLD_LIDAR, [])
    with pytest.raises(ConfigError):
        DenseDepthResidual(proxy, CAM, T_WORLD_LIDAR, [FrameSamples(0, px, np.ones(3))], beta=-1.0, tau=0.05)
    with pytest.raises(ConfigError):
        FrameSamples(0, np.zeros((3, 3)), np.ones(3))
    with pytest.raises(ConfigError):
        FrameSamples(0, px, np.ones(4))
