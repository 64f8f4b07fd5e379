"""Photo-consistency at the Gaussian centres: Jacobians vs finite differences, visibility from the
rendered depth, the colours' closed-form start, the exposure gauge, and the signal at the truth."""
from __future__ import annotations

import numpy as np
import pytest

from test_residuals import CAM, SMOOTH, T_CAM_LIDAR, T_WORLD_LIDAR, T_cam_world, plane_scene, random_scene

from lsq_calib.errors import ConfigError
from lsq_calib.features import Observations, select_observations
from lsq_calib.geometry import se3_exp, se3_from_rt, se3_inverse, transform_points
from lsq_calib.observability import photo_consistency_information
from lsq_calib.residuals import EXTRINSIC, ExposureGaugeResidual, PhotoConsistencyResidual, fitted_colors, proxy_values
from lsq_calib.sampling import sample_image


def smooth_image(t: int) -> np.ndarray:
    """A smooth (H, W) test image per frame (so central differences match the interpolant)."""
    v, u = np.mgrid[0 : CAM.height, 0 : CAM.width].astype(float)
    return 0.5 + 0.3 * np.sin(0.21 * u + 0.4 * t) * np.cos(0.17 * v - 0.3 * t)


IMAGES = {t: smooth_image(t) for t in range(3)}


def linear_image(t: int) -> np.ndarray:
    """An image linear in (u, v): bilinear interpolation and central differences are both exact."""
    v, u = np.mgrid[0 : CAM.height, 0 : CAM.width].astype(float)
    return 0.2 + 0.1 * t + (0.011 - 0.003 * t) * u + (0.007 + 0.002 * t) * v


LINEAR = {t: linear_image(t) for t in range(3)}


def all_observations(proxy, in_image_at: np.ndarray | None = None) -> Observations:
    """Every Gaussian in every frame (no visibility test), for the Jacobian checks; with
    ``in_image_at`` (a T_cam_lidar) only the views that project into the image under it, as
    the observation selection keeps them."""
    G = len(proxy.means)
    frame = np.repeat(np.arange(3), G)
    gaussian = np.tile(np.arange(G), 3)
    if in_image_at is not None:
        keep = np.zeros(3 * G, dtype=bool)
        for t in range(3):
            p = transform_points(in_image_at @ se3_inverse(T_WORLD_LIDAR[t]), proxy.means)
            uv, z = CAM.project(p)
            keep[t * G:(t + 1) * G] = (z > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] <= CAM.width - 1) \
                & (uv[:, 1] >= 0) & (uv[:, 1] <= CAM.height - 1)
        frame, gaussian = frame[keep], gaussian[keep]
    return Observations(frame, gaussian, np.zeros((len(frame), 2)))


def fd_jacobian(block, values, name, eps):
    base = values[name]
    if name == EXTRINSIC:
        cols = []
        for k in range(6):
            d = np.zeros(6)
            d[k] = eps
            v_p, v_m = dict(values), dict(values)
            v_p[name] = se3_exp(d) @ base
            v_m[name] = se3_exp(-d) @ base
            cols.append((block.evaluate(v_p, False, frozenset())[0] - block.evaluate(v_m, False, frozenset())[0]) / (2 * eps))
        return np.column_stack(cols)
    cols = []
    for k in range(base.size):
        v_p, v_m = dict(values), dict(values)
        x = base.copy()
        x[k] += eps
        v_p[name] = x
        x = base.copy()
        x[k] -= eps
        v_m[name] = x
        cols.append((block.evaluate(v_p, False, frozenset())[0] - block.evaluate(v_m, False, frozenset())[0]) / (2 * eps))
    return np.column_stack(cols)


@pytest.mark.parametrize("name", [EXTRINSIC, "means", "colors", "exposure"])
def test_jacobians_match_finite_differences(rng, name):
    proxy = random_scene(rng, G=25)
    block = PhotoConsistencyResidual(proxy, CAM, T_WORLD_LIDAR, all_observations(proxy), LINEAR)
    values = proxy_values(proxy)
    values[EXTRINSIC] = T_CAM_LIDAR
    r, jac = block.evaluate(values, True, frozenset([name]))
    rows = block.in_front(values)
    assert rows.mean() > 0.5  # most Gaussians project into every frame
    J = jac[name].toarray() if hasattr(jac[name], "toarray") else jac[name]
    J_fd = fd_jacobian(block, values, name, 1e-6)
    np.testing.assert_allclose(J[rows], J_fd[rows], rtol=1e-6, atol=1e-7)
    assert np.all(J[~rows] == 0) and np.all(r[~rows] == 0)


def test_residual_is_zero_when_colours_are_the_image_at_the_centres(rng):
    proxy = random_scene(rng, G=30)
    obs = Observations(np.zeros(30, dtype=np.int64), np.arange(30), np.zeros((30, 2)))
    block = PhotoConsistencyResidual(proxy, CAM, T_WORLD_LIDAR, obs, IMAGES)
    values = proxy_values(proxy)
    values[EXTRINSIC] = T_CAM_LIDAR
    values["colors"] = fitted_colors(block, values)
    r, _ = block.evaluate(values, False, frozenset())
    # one view per Gaussian: the least-squares colour explains it exactly, exposure included
    inside = block.in_front(values)
    np.testing.assert_allclose(r[inside], 0.0, atol=1e-12)
    p = (T_cam_world(0) @ np.c_[proxy.means, np.ones(30)].T).T[:, :3]
    uv, _ = CAM.project(p)
    c = values["colors"].reshape(-1)[inside]
    np.testing.assert_allclose(c, sample_image(IMAGES[0], uv[inside]), atol=1e-12)  # frame 0 has gain 1, bias 0


def test_selection_drops_occluded_and_contour_views():
    # a front plane at 4 m covering the left half of camera 0, a back plane at 8 m behind it
    front = plane_scene(4.0, T_cam_world(0), spacing=0.2)
    keep = (front.means @ T_cam_world(0)[:3, :3].T + T_cam_world(0)[:3, 3])[:, 0] < 0
    back = plane_scene(8.0, T_cam_world(0), spacing=0.3)
    from dataclasses import replace

    proxy = replace(front, means=np.vstack([front.means[keep], back.means]),
                    log_scales=np.vstack([front.log_scales[keep], back.log_scales]),
                    rotations=np.vstack([front.rotations[keep], back.rotations]),
                    opacity_logits=np.concatenate([front.opacity_logits[keep], back.opacity_logits]),
                    colors=np.vstack([front.colors[keep], back.colors]))
    n_front = int(keep.sum())
    images = {0: IMAGES[0]}
    obs = select_observations(proxy, CAM, {0: T_cam_world(0)}, images, 10_000, np.random.default_rng(0),
                              min_views=1, min_gradient=0.0, render_config=SMOOTH, edge_window_px=0)
    seen_back = obs.gaussian[obs.gaussian >= n_front] - n_front
    p_back = back.means[seen_back] @ T_cam_world(0)[:3, :3].T + T_cam_world(0)[:3, 3]
    assert len(seen_back) > 20
    assert np.all(p_back[:, 0] > -0.3)  # back-plane Gaussians behind the front plane are occluded
    with_window = select_observations(proxy, CAM, {0: T_cam_world(0)}, images, 10_000, np.random.default_rng(0),
                                      min_views=1, min_gradient=0.0, render_config=SMOOTH, edge_window_px=5)
    assert 0 < len(with_window) < len(obs)  # views next to the occluding contour are dropped
    u_edge = CAM.cx  # the contour projects near the principal point's column
    assert np.min(np.abs(with_window.pixel[:, 0] - u_edge)) > 1.0
    # min_views counts frames: one frame cannot give two views
    none = select_observations(proxy, CAM, {0: T_cam_world(0)}, images, 10_000, np.random.default_rng(0),
                               min_views=2, min_gradient=0.0, render_config=SMOOTH)
    assert len(none) == 0


def test_moving_objects_occlude_the_views_behind_them():
    """Points of a moving object (not in the proxy) in front of the left half of the plane drop
    the views they cover; the same points behind the plane drop none."""
    proxy = plane_scene(8.0, T_cam_world(0), spacing=0.3)
    images = {0: IMAGES[0]}
    T = T_cam_world(0)
    plain = select_observations(proxy, CAM, {0: T}, images, 10_000, np.random.default_rng(0), min_views=1,
                                min_gradient=0.0, render_config=SMOOTH, edge_window_px=0)
    # a dense patch of points at 4 m covering the left half of the view, in the world frame
    u, v = np.meshgrid(np.arange(0.0, CAM.cx, 2.0), np.arange(0.0, CAM.height, 2.0))
    rays = np.c_[(u.ravel() - CAM.cx) / CAM.fx, (v.ravel() - CAM.cy) / CAM.fy, np.ones(u.size)]
    T_world_cam = se3_inverse(T)
    for depth, drops in ((4.0, True), (12.0, False)):
        occluders = transform_points(T_world_cam, depth * rays)
        obs = select_observations(proxy, CAM, {0: T}, images, 10_000, np.random.default_rng(0), min_views=1,
                                  min_gradient=0.0, render_config=SMOOTH, edge_window_px=0,
                                  occluders_world={0: occluders})
        if drops:
            assert 0 < len(obs) < len(plain) and np.all(obs.pixel[:, 0] > CAM.cx - 2.0)
        else:
            assert len(obs) == len(plain)


def test_cost_is_lowest_at_the_true_extrinsic():
    # a textured world plane (z = 5 m of camera 0) imaged by the three cameras, Gaussians on it
    proxy = plane_scene(5.0, T_cam_world(0), spacing=0.25)
    T_world_cam0 = se3_inverse(T_cam_world(0))
    p0, normal = T_world_cam0[:3, 3] + 5.0 * T_world_cam0[:3, 2], T_world_cam0[:3, 2]

    def texture(p_world):
        return 0.5 + 0.25 * np.sin(2.1 * p_world[:, 0]) * np.cos(1.7 * p_world[:, 1]) + 0.1 * np.sin(2.3 * p_world[:, 2])

    v, u = np.mgrid[0 : CAM.height, 0 : CAM.width].astype(float)
    rays_cam = CAM.unproject(np.c_[u.ravel(), v.ravel()], np.ones(u.size))
    images = {}
    for t in range(3):
        T_world_cam = se3_inverse(T_cam_world(t))
        d = rays_cam @ T_world_cam[:3, :3].T
        o = T_world_cam[:3, 3]
        hit = o + d * ((p0 - o) @ normal / (d @ normal))[:, None]
        images[t] = texture(hit).reshape(u.shape)
    obs = all_observations(proxy, in_image_at=T_CAM_LIDAR)
    block = PhotoConsistencyResidual(proxy, CAM, T_WORLD_LIDAR, obs, images)
    values = proxy_values(proxy)
    ratios = []
    for axis in range(6):
        costs = []
        for d in (-0.02, 0.0, 0.02):
            xi = np.zeros(6)
            xi[axis] = d
            values[EXTRINSIC] = se3_exp(xi) @ T_CAM_LIDAR
            values["exposure"] = np.tile([1.0, 0.0], 3)  # the images have no exposure change
            values["colors"] = fitted_colors(block, values)
            r, _ = block.evaluate(values, False, frozenset())
            inside = block.in_front(values)
            costs.append(float(np.sum(r[inside] ** 2)) / inside.sum())
        ratios.append(min(costs[0], costs[2]) / costs[1])
    # every rotation changes what the cameras see
    assert min(ratios[3:]) > 2, ratios
    # a translation within the plane maps the plane onto itself, and one along its normal nearly
    # so for cameras moving along it: one plane cannot fix the translation (why the calibration
    # needs structure at several depths and orientations)
    assert max(ratios[:3]) < 2, ratios


def test_exposure_gauge_and_bad_input(rng):
    proxy = random_scene(rng, G=5)
    gauge = ExposureGaugeResidual(proxy, 1)
    values = proxy_values(proxy)
    r, jac = gauge.evaluate(values, True, frozenset(["exposure"]))
    np.testing.assert_allclose(r, [1.2 - 1.0, -0.1])
    assert jac["exposure"].shape == (2, proxy.exposure.size) and jac["exposure"][0, 2] == 1 and jac["exposure"][1, 3] == 1
    with pytest.raises(ConfigError):
        ExposureGaugeResidual(proxy, 7)
    with pytest.raises(ConfigError):
        PhotoConsistencyResidual(proxy, CAM, T_WORLD_LIDAR, Observations(np.array([5]), np.array([0]), np.zeros((1, 2))),
                                 IMAGES)
    with pytest.raises(ConfigError):
        PhotoConsistencyResidual(proxy, CAM, T_WORLD_LIDAR, all_observations(proxy), {0: IMAGES[0]})


def test_groups_are_world_cells(rng):
    proxy = random_scene(rng, G=40)
    obs = all_observations(proxy)
    block = PhotoConsistencyResidual(proxy, CAM, T_WORLD_LIDAR, obs, IMAGES, group_cell_m=0.5)
    groups = block.sample_groups(32)
    assert groups.shape == (len(obs),)
    # every view of one Gaussian is in one group, whatever the frame
    for g in range(40):
        assert len(np.unique(groups[obs.gaussian == g])) == 1
    cells = np.floor(proxy.means / 0.5).astype(int)
    same_cell = np.all(cells[obs.gaussian][:, None] == cells[obs.gaussian][None], axis=2)
    np.testing.assert_array_equal(groups[:, None] == groups[None], same_cell)
    with pytest.raises(ConfigError):
        PhotoConsistencyResidual(proxy, CAM, T_WORLD_LIDAR, obs, IMAGES, group_cell_m=0.0)


def _sliding_plane_setup():
    """A textured plane 5 m in front of the camera, disc Gaussians on it, and five frames of a
    rig that only translates parallel to it; each frame sees the texture with its own amount of
    fine detail (as far views see it blurred). Returns (block, values, R_world_cam)."""
    R_world_cam = se3_inverse(T_CAM_LIDAR)[:3, :3]  # constant: the rig does not rotate
    T_world_lidar = np.stack([se3_from_rt(np.eye(3), R_world_cam @ np.array([0.2 * t, 0.05 * t, 0.0])) for t in range(5)])
    T_world_cam0 = T_world_lidar[0] @ se3_inverse(T_CAM_LIDAR)
    x, y = np.meshgrid(np.arange(-3.0, 3.0 + 1e-9, 0.4), np.arange(-2.0, 2.0 + 1e-9, 0.4))
    p_cam0 = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 5.0)])
    G = len(p_cam0)
    from lsq_calib.geometry import so3_log
    from lsq_calib.proxy import GaussianProxy

    proxy = GaussianProxy(means=transform_points(T_world_cam0, p_cam0),
                          log_scales=np.log(np.tile([0.3, 0.2, 0.01], (G, 1))),
                          rotations=np.tile(so3_log(R_world_cam), (G, 1)),  # third axis: the plane normal
                          opacity_logits=np.full(G, 3.0), colors=np.full((G, 1), 0.5),
                          exposure=np.tile([1.0, 0.0], (5, 1)))
    p0, normal = T_world_cam0[:3, 3] + 5.0 * R_world_cam[:, 2], R_world_cam[:, 2]
    v, u = np.mgrid[0 : CAM.height, 0 : CAM.width].astype(float)
    rays_cam = CAM.unproject(np.c_[u.ravel(), v.ravel()], np.ones(u.size))
    images = {}
    for t in range(5):
        T_world_cam = T_world_lidar[t] @ se3_inverse(T_CAM_LIDAR)
        d = rays_cam @ T_world_cam[:3, :3].T
        o = T_world_cam[:3, 3]
        hit = o + d * ((p0 - o) @ normal / (d @ normal))[:, None]
        coarse, fine = 1.0 - 0.1 * t, 1.0 - 0.2 * t  # contrast left of each texture component
        texture = (0.5 + 0.2 * coarse * np.sin(1.3 * hit[:, 0] + 0.4 * hit[:, 1])
                   + 0.1 * fine * np.sin(4.1 * hit[:, 1] - 3.3 * hit[:, 2]))
        images[t] = texture.reshape(u.shape)
    frames, gaussians = [], []
    for t in range(5):
        uv, z = CAM.project(transform_points(T_CAM_LIDAR @ se3_inverse(T_world_lidar[t]), proxy.means))
        inside = np.flatnonzero((z > 0.1) & CAM.in_image(uv, margin=3.0))
        frames.append(np.full(inside.size, t))
        gaussians.append(inside)
    frame, gaussian = np.concatenate(frames), np.concatenate(gaussians)
    order = np.lexsort((frame, gaussian))
    obs = Observations(frame[order], gaussian[order], np.zeros((len(order), 2)))
    block = PhotoConsistencyResidual(proxy, CAM, T_world_lidar, obs, images)
    values = proxy_values(proxy)
    values[EXTRINSIC] = T_CAM_LIDAR
    values["colors"] = fitted_colors(block, values)
    return block, values, R_world_cam


def test_extrinsic_information_eliminates_colours_and_the_texture_slide():
    block, values, _ = _sliding_plane_setup()
    rng = np.random.default_rng(3)
    w = rng.uniform(0.5, 2.0, block.n_residuals)
    _, jac = block.evaluate(values, True, frozenset([EXTRINSIC, "means", "colors"]))
    J_xi, J_c, J_mu = jac[EXTRINSIC], jac["colors"].toarray(), jac["means"].toarray()
    proxy = block.template
    B = np.zeros((J_mu.shape[1], 2 * len(proxy.means)))  # each Gaussian's two disc axes
    from lsq_calib.geometry import so3_exp
    for g, R in enumerate(so3_exp(proxy.rotations)):
        B[3 * g:3 * g + 3, 2 * g:2 * g + 2] = R[:, :2]

    views = np.bincount(block.obs.gaussian, weights=block.in_front(values).astype(float))
    w_kept = np.where(views[block.obs.gaussian] >= 4, w, 0.0)  # nuisance blocks of full rank

    def schur(N):
        W = w_kept[:, None]
        N = N[:, np.any(W * N != 0, axis=0)]  # the kept Gaussians' nuisances
        return J_xi.T @ (W * J_xi) - J_xi.T @ (W * N) @ np.linalg.solve(N.T @ (W * N), N.T @ (W * J_xi))

    H_image, H_geometric = photo_consistency_information(block, values, w, min_views=4)
    assert 0 < np.count_nonzero(w_kept) < len(w)
    np.testing.assert_allclose(H_image, schur(J_c), rtol=1e-8, atol=1e-8 * np.abs(H_image).max())
    np.testing.assert_allclose(H_geometric, schur(np.hstack([J_c, J_mu @ B])), rtol=1e-7, atol=1e-8 * np.abs(H_image).max())
    assert np.linalg.eigvalsh(H_image - H_geometric).min() > -1e-9 * np.abs(H_image).max()
    with pytest.raises(ConfigError):
        photo_consistency_information(block, values, w[:-1])


def test_translation_parallel_to_a_plane_is_flagged_on_a_drive_without_rotation():
    """Each view sees the texture with its own detail, so the colours alone leave information on a
    camera translation parallel to the plane (the views disagree differently as it slides), but
    all of it is explained by a slide of the texture: exactly those two directions are flagged."""
    from lsq_calib.observability import geometric_support

    block, values, _ = _sliding_plane_setup()
    w = np.ones(block.n_residuals)
    H_image, H_geometric = photo_consistency_information(block, values, w, min_views=4)
    # the colours alone leave information in the plane (rho_x, rho_y); the slide removes all of it
    assert np.linalg.eigvalsh(H_image[:2, :2]).min() > 1e-2 * H_image[2, 2]
    assert np.abs(np.linalg.eigvalsh(H_geometric[:2, :2])).max() < 1e-6 * np.linalg.eigvalsh(H_image[:2, :2]).min()
    # (a translation along the normal is only weakly geometric over this 0.8 m baseline: 5e-4)
    support = geometric_support(H_image, H_geometric, np.linalg.inv(H_image), min_fraction=1e-4)
    assert support.unobserved == (0, 1), support.fractions
    # The two slide directions carry no geometric information in exact arithmetic: their fractions
    # are rounding, which moves with numpy / scipy versions (2.8e-11 here, 9.1e-8 elsewhere). So the
    # bound is relative to the problem: within single-precision rounding of H_geometric over the
    # smallest eigenvalue of H_image, and three orders below the weakest observed direction.
    noise = np.finfo(np.float32).eps * np.linalg.norm(H_geometric, 2) / np.linalg.eigvalsh(H_image).min()
    assert support.fractions[2] > 1e-4
    assert support.fractions[1] < min(noise, 1e-3 * support.fractions[2]), (support.fractions, noise)
    flagged = support.directions[:, :2]
    assert np.abs(flagged[2:]).max() < 1e-3  # rho_x and rho_y only: the plane's own directions
    assert len(support.warnings) == 2 and all("poorly constrained direction" in line for line in support.warnings)


def test_depth_maps_are_reused_only_while_nothing_that_shapes_them_moved():
    """The same geometry and a pose moved by a fraction of a pixel: the kept map, and the same
    observations as with fresh renders; a larger move or new geometry: rendered again."""
    from dataclasses import replace

    from lsq_calib.features import DepthMaps

    proxy = plane_scene(8.0, T_cam_world(0), spacing=0.3)
    images = {0: IMAGES[0]}
    maps = DepthMaps(max_shift_px=0.5)
    T = T_cam_world(0)
    first = maps.depth(proxy, CAM, T, 0, SMOOTH)
    assert maps.renders == 1 and first.max() > 0
    nudged = se3_exp(np.r_[0.0, 0.0, 0.0, 0.0, 0.1 / CAM.fx, 0.0]) @ T  # 0.1 px
    assert maps.depth(proxy, CAM, nudged, 0, SMOOTH) is first and maps.reuses == 1
    kwargs = dict(min_views=1, min_gradient=0.0, render_config=SMOOTH, edge_window_px=0)
    kept = select_observations(proxy, CAM, {0: nudged}, images, 10_000, np.random.default_rng(0), depth_maps=maps,
                               **kwargs)
    fresh = select_observations(proxy, CAM, {0: nudged}, images, 10_000, np.random.default_rng(0), **kwargs)
    np.testing.assert_array_equal(kept.gaussian, fresh.gaussian)
    turned = se3_exp(np.r_[0.0, 0.0, 0.0, 0.0, 2.0 / CAM.fx, 0.0]) @ T  # 2 px
    assert maps.depth(proxy, CAM, turned, 0, SMOOTH) is not first and maps.renders == 2
    view = replace(proxy, means=proxy.means.reshape(-1).reshape(-1, 3))  # a view of the same geometry
    assert maps.depth(view, CAM, turned, 0, SMOOTH) is not first and maps.renders == 2
    moved = replace(proxy, means=proxy.means + 0.0)  # new geometry arrays, even with equal values
    maps.depth(moved, CAM, turned, 0, SMOOTH)
    assert maps.renders == 3
    maps.depth(moved, CAM.scaled(0.5), turned, 0, SMOOTH)  # another pyramid level
    assert maps.renders == 4
