"""Pictures: LiDAR points projected on images, coloured by depth."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .camera import Camera
from .errors import InputError
from .geometry import transform_points


def project_scan(camera: Camera, T_cam_lidar: np.ndarray, points_lidar: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project LiDAR points into the camera, keeping those in front and inside the image.

    Parameters
    ----------
    camera : intrinsics.
    T_cam_lidar : (4, 4) extrinsic, LiDAR -> camera.
    points_lidar : (N, >=3) points in the LiDAR frame, metres (extra columns ignored).

    Returns
    -------
    uv : (M, 2) pixels of the visible points.
    depth : (M,) their depth along the camera z axis, metres.
    """
    p_cam = transform_points(T_cam_lidar, np.asarray(points_lidar)[:, :3])
    _, uv, depth = camera.visible(p_cam)
    return uv, depth


def depth_colours(depth: np.ndarray, max_depth: float = 50.0) -> np.ndarray:
    """(N, 3) uint8 RGB colours of depths (N,) m: jet colour map, near red, ``max_depth`` and beyond blue."""
    import cv2

    level = 255.0 * (1.0 - np.clip(np.asarray(depth, dtype=float) / max_depth, 0.0, 1.0))
    bgr = cv2.applyColorMap(level.round().astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_JET).reshape(-1, 3)
    return bgr[:, ::-1].copy()


def overlay_points(
    image_rgb: np.ndarray,
    uv: np.ndarray,
    depth: np.ndarray,
    max_depth: float = 50.0,
    radius: int = 1,
) -> np.ndarray:
    """Draw points on a copy of an image, coloured by depth; nearer points cover farther ones.

    Parameters
    ----------
    image_rgb : (H, W, 3) uint8 image.
    uv : (N, 2) pixels (points outside the image are skipped).
    depth : (N,) metres, for the colour (see :func:`depth_colours`).
    max_depth : depth (m) mapped to the far end (blue) of the colour map.
    radius : disc radius in pixels (0: single pixels).

    Returns
    -------
    (H, W, 3) uint8 image.
    """
    out = np.array(image_rgb, dtype=np.uint8, copy=True)
    height, width = out.shape[:2]
    uv = np.asarray(uv, dtype=float).reshape(-1, 2)
    depth = np.asarray(depth, dtype=float).reshape(-1)
    if len(uv) == 0:
        return out
    order = np.argsort(depth, kind="stable")  # near first: np.unique keeps the first hit per pixel
    u0 = np.rint(uv[order, 0]).astype(np.int64)
    v0 = np.rint(uv[order, 1]).astype(np.int64)
    colours = depth_colours(depth[order], max_depth)
    r = int(radius)
    du, dv = np.mgrid[-r : r + 1, -r : r + 1]
    disc = du * du + dv * dv <= r * r
    du, dv = du[disc], dv[disc]
    # (offset, point) grids flattened point-major so that every pixel's first hit is its nearest point
    u = (u0[:, None] + du[None, :]).ravel()
    v = (v0[:, None] + dv[None, :]).ravel()
    point = np.repeat(np.arange(len(u0)), len(du))
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    pixel = v[inside] * width + u[inside]
    _, first = np.unique(pixel, return_index=True)
    hit = pixel[first]
    out.reshape(-1, 3)[hit] = colours[point[inside][first]]
    return out


def save_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an RGB uint8 image (H, W, 3) as PNG, creating parent folders; returns the path."""
    import cv2

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"save_png needs an (H, W, 3) uint8 image, got {rgb.shape} {rgb.dtype}")
    ok, encoded = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise InputError(path, "cannot encode PNG")
    try:  # written by Python: cv2.imwrite mishandles some non-UTF-8 file names
        path.write_bytes(encoded.tobytes())
    except OSError as exc:
        raise InputError(path, f"cannot write PNG ({exc.strerror or exc})") from None
    return path


# ------------------------------------------------------------------------ labels and layout
def label_image(image_rgb: np.ndarray, text: str, height: int = 18) -> np.ndarray:
    """The image with a black banner of ``height`` pixels above it holding ``text`` (white)."""
    import cv2

    image_rgb = np.asarray(image_rgb, dtype=np.uint8)
    banner = np.zeros((height, image_rgb.shape[1], 3), np.uint8)
    # HERSHEY_SIMPLEX at scale 0.5 is about 7 px per character: shrink the text to fit the width
    scale = max(0.25, min(0.5, height / 36.0, 0.5 * (image_rgb.shape[1] - 8) / (7.0 * max(len(text), 1))))
    cv2.putText(banner, text, (4, height - 5), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return np.vstack([banner, image_rgb])


def stack_labelled(images: list[np.ndarray], labels: list[str]) -> np.ndarray:
    """Images (each (H_i, W, 3) uint8, same width) stacked top to bottom, each under its label."""
    return np.vstack([label_image(img, text) for img, text in zip(images, labels)])


# ------------------------------------------------------------------------------ edge views
def image_edges(image_rgb: np.ndarray, low: float = 40.0, high: float = 120.0, blur_sigma: float = 1.0) -> np.ndarray:
    """(H, W) bool Canny edges of the grey image (8-bit gradient thresholds ``low``, ``high``);
    at the defaults, the edges the calibration's edge-alignment term uses."""
    import cv2

    from .features.edges import canny_edges

    gray = cv2.cvtColor(np.asarray(image_rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    return canny_edges(gray, low, high, blur_sigma)


def zbuffer_depth_image(camera: Camera, T_cam_world: np.ndarray, p_world: np.ndarray, fill_px: int = 2,
                        min_depth: float = 1.0) -> np.ndarray:
    """Depth image of a point cloud: nearest point per pixel, small holes closed.

    Parameters
    ----------
    camera : intrinsics.
    T_cam_world : (4, 4) camera pose.
    p_world : (K, >=3) points, m.
    fill_px : radius (px) of a morphological closing on the inverse depth: fills the gaps between
        LiDAR rings without moving the depth boundaries (a plain dilation would grow near objects).
    min_depth : points nearer than this (m) are dropped.

    Returns
    -------
    (H, W) depth in metres, 0 where no point falls.
    """
    import cv2

    from .sampling import dense_inverse_depth_image

    inv = dense_inverse_depth_image(camera, T_cam_world, p_world, min_depth=min_depth).astype(np.float32)
    if fill_px > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * fill_px + 1, 2 * fill_px + 1))
        inv = cv2.morphologyEx(inv, cv2.MORPH_CLOSE, kernel)
    depth = np.zeros(inv.shape, dtype=float)
    valid = inv > 0
    depth[valid] = 1.0 / inv[valid]
    return depth


def depth_discontinuities(depth: np.ndarray, rel_jump: float = 0.1) -> np.ndarray:
    """(H, W) bool: pixels on the near side of a depth jump of more than ``rel_jump`` (relative).

    Only pairs of horizontally or vertically neighbouring pixels that both hold a depth (> 0)
    count: the border of the LiDAR's field of view (against no data) is not an edge.
    """
    depth = np.asarray(depth, dtype=float)
    out = np.zeros(depth.shape, dtype=bool)
    ratio = 1.0 + rel_jump
    for axis in (0, 1):
        a = depth[:-1, :] if axis == 0 else depth[:, :-1]
        b = depth[1:, :] if axis == 0 else depth[:, 1:]
        both = (a > 0) & (b > 0)
        jump_a_near = both & (b > a * ratio)  # a is the occluding (near) side
        jump_b_near = both & (a > b * ratio)
        if axis == 0:
            out[:-1, :] |= jump_a_near
            out[1:, :] |= jump_b_near
        else:
            out[:, :-1] |= jump_a_near
            out[:, 1:] |= jump_b_near
    return out


def edge_alignment_px(image_edge_mask: np.ndarray, lidar_edge_mask: np.ndarray, max_px: float = 10.0) -> float:
    """Mean distance (px) from LiDAR depth-edge pixels to the nearest image edge, each clipped at
    ``max_px``; NaN when either mask is empty. Lower is better aligned."""
    import cv2

    image_edge_mask = np.asarray(image_edge_mask, dtype=bool)
    lidar_edge_mask = np.asarray(lidar_edge_mask, dtype=bool)
    if not image_edge_mask.any() or not lidar_edge_mask.any():
        return float("nan")
    dist = cv2.distanceTransform((~image_edge_mask).astype(np.uint8), cv2.DIST_L2, 5)
    return float(np.minimum(dist[lidar_edge_mask], max_px).mean())


def edge_overlay(image_rgb: np.ndarray, image_edge_mask: np.ndarray, lidar_edge_mask: np.ndarray,
                 thickness: int = 1) -> np.ndarray:
    """Image edges (green) and LiDAR depth edges (magenta; white where both) over the dimmed image.

    Parameters
    ----------
    image_rgb : (H, W, 3) uint8.
    image_edge_mask, lidar_edge_mask : (H, W) bool.
    thickness : LiDAR edges are dilated to this radius (px) for visibility (0: as they are).
    """
    import cv2

    gray = cv2.cvtColor(np.asarray(image_rgb, dtype=np.uint8), cv2.COLOR_RGB2GRAY)
    out = np.repeat((0.45 * gray)[:, :, None], 3, axis=2).astype(np.uint8)
    lidar = np.asarray(lidar_edge_mask, dtype=bool)
    if thickness > 0:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * thickness + 1, 2 * thickness + 1))
        lidar = cv2.dilate(lidar.astype(np.uint8), kernel) > 0
    img = np.asarray(image_edge_mask, dtype=bool)
    out[img] = (0, 230, 0)
    out[lidar] = (255, 0, 255)
    out[img & lidar] = (255, 255, 255)
    return out


# ---------------------------------------------------------------------------- proxy render
def render_pictures(color: np.ndarray, depth: np.ndarray, alpha: np.ndarray, width: int, height: int,
                    max_depth: float = 50.0, min_alpha: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Colour and depth of a full-image render, normalised by the accumulated opacity.

    Parameters
    ----------
    color : (H*W, C) rendered colour (C = 1 or 3), intensity in [0, 1] (``RenderOutput.color``).
    depth : (H*W,) ``sum w_i z_i``, m (not normalised).
    alpha : (H*W,) accumulated opacity.
    width, height : image size, pixels (row-major order of the render).
    max_depth : far end of the depth colour map, m.
    min_alpha : pixels with less opacity are drawn black (nothing rendered there).

    Returns
    -------
    colour_rgb, depth_rgb : (H, W, 3) uint8 each.
    """
    color = np.asarray(color, dtype=float).reshape(height * width, -1)
    alpha = np.asarray(alpha, dtype=float).reshape(-1)
    valid = alpha > min_alpha
    a = np.maximum(alpha, 1e-6)[:, None]
    colour = np.where(valid[:, None], np.clip(color / a, 0.0, 1.0), 0.0)
    if colour.shape[1] == 1:
        colour = np.repeat(colour, 3, axis=1)
    depth_rgb = depth_colours(np.asarray(depth, dtype=float).reshape(-1) / a[:, 0], max_depth)
    depth_rgb[~valid] = 0
    return ((255 * colour).round().astype(np.uint8).reshape(height, width, 3),
            depth_rgb.reshape(height, width, 3))


# --------------------------------------------------------------------------- point colours
def colour_points_from_images(
    p_world: np.ndarray,
    camera: Camera,
    T_cam_world: list[np.ndarray],
    images_rgb: list[np.ndarray],
    rel_tol: float = 0.05,
    abs_tol: float = 0.2,
    fill_px: int = 2,
) -> tuple[np.ndarray, np.ndarray]:
    """Colour a point cloud by projecting it into images, with a z-buffer against occlusion.

    Each point takes its colour from the view where it is nearest among those that see it
    unoccluded: its depth is within ``rel_tol * z + abs_tol`` of the nearest map depth in a
    ``(2 fill_px + 1)`` square around its pixel (the window closes the gaps between LiDAR points,
    so far points do not shine through near surfaces).

    Parameters
    ----------
    p_world : (K, 3) points, m.
    camera : intrinsics of every image.
    T_cam_world : per view, the (4, 4) camera pose.
    images_rgb : per view, (H, W, 3) uint8.
    rel_tol, abs_tol : occlusion tolerance (relative, and m).
    fill_px : half-size of the z-buffer window, pixels.

    Returns
    -------
    colours : (K, 3) uint8 (0 for points no view sees).
    seen : (K,) bool.
    """
    import cv2

    p_world = np.asarray(p_world, dtype=float)[:, :3]
    K = len(p_world)
    colours = np.zeros((K, 3), np.uint8)
    best = np.full(K, np.inf)
    kernel = np.ones((2 * fill_px + 1, 2 * fill_px + 1), np.uint8)
    for T, image in zip(T_cam_world, images_rgb):
        p_cam = transform_points(np.asarray(T, dtype=float), p_world)
        mask, uv, z = camera.visible(p_cam)
        idx = np.flatnonzero(mask)
        if len(idx) == 0:
            continue
        ui = np.clip(np.rint(uv[:, 0]).astype(np.int64), 0, camera.width - 1)
        vi = np.clip(np.rint(uv[:, 1]).astype(np.int64), 0, camera.height - 1)
        flat = vi * camera.width + ui
        zbuf = np.full(camera.width * camera.height, np.inf)
        np.minimum.at(zbuf, flat, z)
        # local minimum depth: erosion of the depth image (inf where empty)
        znear = cv2.erode(zbuf.reshape(camera.height, camera.width).astype(np.float32), kernel).ravel()
        unoccluded = z <= znear[flat] * (1.0 + rel_tol) + abs_tol
        better = unoccluded & (z < best[idx])
        sel = idx[better]
        best[sel] = z[better]
        colours[sel] = np.asarray(image)[vi[better], ui[better]]
    return colours, np.isfinite(best)


def write_ply(path: str | Path, points: np.ndarray, colours_rgb: np.ndarray) -> Path:
    """Write a coloured point cloud as binary PLY (open3d); ``points`` (K, 3) m, ``colours_rgb`` (K, 3) uint8."""
    import open3d as o3d

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=float)[:, :3]))
    pcd.colors = o3d.utility.Vector3dVector(np.asarray(colours_rgb, dtype=float) / 255.0)
    if not o3d.io.write_point_cloud(str(path), pcd, write_ascii=False):
        raise InputError(path, "cannot write PLY (folder not writable or bad file name)")
    return path


# ------------------------------------------------------------------------ convergence plot
STAGE_COLOURS: dict[str, tuple[int, int, int]] = {
    "geometry": (31, 119, 180),
    "appearance+extrinsic": (255, 127, 14),
    "joint": (148, 103, 189),
    "appearance": (44, 160, 44),
}


def _stage_colour(name: str) -> tuple[int, int, int]:
    return STAGE_COLOURS.get(name, (100, 100, 100))


def put_text(img: np.ndarray, text: str, org: tuple[int, int], scale: float = 0.42,
          colour: tuple[int, int, int] = (40, 40, 40)) -> None:
    import cv2

    cv2.putText(img, text, (int(org[0]), int(org[1])), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, 1, cv2.LINE_AA)


def _bar_panel(img: np.ndarray, box: tuple[int, int, int, int], values: np.ndarray, names: list[str],
               title: str, unit: str) -> None:
    """Bars of ``values`` (one per stage) in ``box`` (x0, y0, x1, y1), linear axis from 0."""
    import cv2

    x0, y0, x1, y1 = box
    cv2.rectangle(img, (x0, y0), (x1, y1), (120, 120, 120), 1)
    put_text(img, title, (x0, y0 - 6))
    finite = np.where(np.isfinite(values), values, 0.0)
    top = float(finite.max()) if len(finite) and finite.max() > 0 else 1.0
    put_text(img, f"{top:.3g} {unit}", (x0 - 62, y0 + 10), 0.36)
    put_text(img, f"0 {unit}", (x0 - 40, y1), 0.36)
    n = max(len(values), 1)
    slot = (x1 - x0) / n
    for i, (v, name) in enumerate(zip(finite, names)):
        h = int(round((y1 - y0 - 14) * v / top))
        bx0 = int(x0 + i * slot + 0.2 * slot)
        bx1 = int(x0 + (i + 1) * slot - 0.2 * slot)
        cv2.rectangle(img, (bx0, y1 - h), (max(bx1, bx0 + 1), y1), _stage_colour(name), -1)
        if v > 0 and slot > 28:
            put_text(img, f"{v:.2g}", (bx0, y1 - h - 3), 0.32)
        if slot > 70:
            put_text(img, name.replace("appearance+extrinsic", "app+extr").replace("geometry", "geom"),
                  (bx0, y1 + 12), 0.32, (90, 90, 90))


def convergence_plot(stages: list, width: int = 1000, height: int = 720) -> np.ndarray:
    """Cost per LM iteration of every stage (log axis) and the extrinsic change of each stage.

    Parameters
    ----------
    stages : :class:`~lsq_calib.calibrate.StageRecord` items in schedule order (anything with
        ``stage``, ``level``, ``round``, ``cost_history``, ``delta_rotation_deg``, ``delta_translation_m``).
    width, height : picture size, pixels.

    Returns
    -------
    (height, width, 3) uint8 RGB picture (drawn with OpenCV; matplotlib is not a dependency).
    """
    import cv2

    img = np.full((height, width, 3), 255, np.uint8)
    left, right = 80, width - 20
    top, bottom = 40, int(height * 0.58)
    put_text(img, "cost per LM iteration (log scale); each stage starts at its own initial cost", (left, 22), 0.5)
    cv2.rectangle(img, (left, top), (right, bottom), (120, 120, 120), 1)
    histories = [np.asarray(s.cost_history, dtype=float) for s in stages]
    costs = np.concatenate([h[np.isfinite(h) & (h > 0)] for h in histories]) if histories else np.zeros(0)
    n_points = sum(max(len(h), 1) for h in histories)
    if costs.size:
        lo, hi = np.floor(np.log10(costs.min())), np.ceil(np.log10(costs.max()))
        if hi <= lo:
            hi = lo + 1
        for e in range(int(lo), int(hi) + 1):
            y = int(bottom - (e - lo) / (hi - lo) * (bottom - top))
            cv2.line(img, (left, y), (right, y), (225, 225, 225), 1)
            put_text(img, f"1e{e}", (left - 42, y + 4), 0.4)

        def xy(i: int, c: float) -> tuple[int, int]:
            x = left + 10 + i * (right - left - 20) / max(n_points - 1, 1)
            return int(round(x)), int(round(bottom - (np.log10(c) - lo) / (hi - lo) * (bottom - top)))

        i0 = 0
        previous_level = None
        for s, h in zip(stages, histories):
            if previous_level is not None and s.level != previous_level:
                x = xy(i0, costs.min())[0] - 5
                cv2.line(img, (x, top), (x, bottom), (170, 170, 170), 1)
            if s.level != previous_level:
                put_text(img, f"scale {s.level:g}", (xy(i0, costs.min())[0], top + 14), 0.4, (90, 90, 90))
            previous_level = s.level
            pts = [xy(i0 + k, c) for k, c in enumerate(h) if np.isfinite(c) and c > 0]
            if len(pts) > 1:
                cv2.polylines(img, [np.array(pts, np.int32)], False, _stage_colour(s.stage), 2, cv2.LINE_AA)
            for p in pts:
                cv2.circle(img, p, 3, _stage_colour(s.stage), -1, cv2.LINE_AA)
            i0 += max(len(h), 1)
    put_text(img, "LM iterations, all stages in schedule order", (left + (right - left) // 2 - 150, bottom + 18), 0.42)
    # legend
    kinds = list(dict.fromkeys(s.stage for s in stages))
    for k, name in enumerate(kinds):
        y = top + 18 + 18 * k
        cv2.rectangle(img, (right - 190, y - 9), (right - 178, y + 1), _stage_colour(name), -1)
        put_text(img, name, (right - 172, y), 0.42)
    # extrinsic change per stage
    names = [s.stage for s in stages]
    panel_top = bottom + 60
    mid = left + (right - left) // 2
    rot = np.array([s.delta_rotation_deg for s in stages], dtype=float)
    trans = np.array([s.delta_translation_m for s in stages], dtype=float)
    _bar_panel(img, (left, panel_top, mid - 40, height - 40), rot, names, "extrinsic rotation change per stage", "deg")
    _bar_panel(img, (mid + 60, panel_top, right, height - 40), trans, names, "extrinsic translation change per stage", "m")
    put_text(img, "stages in schedule order", (left, height - 6), 0.38, (90, 90, 90))
    return img
