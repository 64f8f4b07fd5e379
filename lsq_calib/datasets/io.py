"""Low-level readers for scans, images and transforms, with input validation.

Every problem is raised as :class:`lsq_calib.errors.InputError` naming the file.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import InputError


def _check_points(path: Path, pts: np.ndarray) -> np.ndarray:
    if pts.shape[0] == 0:
        raise InputError(path, "scan is empty (0 points)")
    bad = ~np.all(np.isfinite(pts[:, :3]), axis=1)
    if bad.any():
        raise InputError(path, f"scan has {int(bad.sum())} NaN or infinite point(s) of {len(pts)}")
    return pts


def read_velodyne_bin(path: str | Path) -> np.ndarray:
    """Read a KITTI-style ``.bin`` scan: float32 records ``(x, y, z, reflectance)``.

    Returns (N, 4) float32, metres. Raises :class:`InputError` for a missing file, a size that
    is not a multiple of 16 bytes, an empty scan or non-finite coordinates.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "scan file not found")
    size = path.stat().st_size
    if size % 16 != 0:
        raise InputError(path, f"size {size} bytes is not a multiple of 16 (float32 x, y, z, reflectance): truncated scan?")
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    return _check_points(path, pts)


def read_point_cloud(path: str | Path) -> np.ndarray:
    """Read a scan from ``.bin`` (KITTI float32 x4), ``.pcd`` or ``.ply``.

    Returns (N, 4) float32 ``(x, y, z, intensity)``; intensity is 0 where the file has none.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".bin":
        return read_velodyne_bin(path)
    if suffix not in (".pcd", ".ply"):
        raise InputError(path, f"unsupported scan format '{suffix}' (use .bin, .pcd or .ply)")
    if not path.is_file():
        raise InputError(path, "scan file not found")
    import open3d as o3d

    try:
        pcd = o3d.t.io.read_point_cloud(str(path))  # type: ignore[arg-type]  # open3d's stub says PathLike; it takes str
    except Exception as exc:
        raise InputError(path, f"cannot read point cloud ({exc})") from None
    if "positions" not in pcd.point:
        raise InputError(path, "scan is empty (0 points)")
    xyz = pcd.point["positions"].numpy().astype(np.float32)
    intensity = np.zeros((len(xyz), 1), np.float32)
    for key in ("intensity", "intensities", "reflectance"):
        if key in pcd.point:
            intensity = pcd.point[key].numpy().astype(np.float32).reshape(-1, 1)
            break
    return _check_points(path, np.hstack([xyz, intensity]))


def read_image(path: str | Path, expected_shape: tuple[int, int] | None = None) -> np.ndarray:
    """Read an image as RGB uint8 (H, W, 3) (grey images are replicated to 3 channels).

    ``expected_shape`` is ``(height, width)``; a different size raises :class:`InputError`.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "image file not found")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(path, "cannot decode image (corrupt or not an image)")
    if img.dtype == np.uint16:
        img = (img / 257.0).round().astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    if expected_shape is not None and tuple(img.shape[:2]) != tuple(expected_shape):
        h, w = expected_shape
        raise InputError(path, f"image is {img.shape[1]}x{img.shape[0]} but the camera expects {w}x{h}")
    return img


def read_key_value_file(path: str | Path) -> dict[str, np.ndarray]:
    """Read a KITTI-style ``key: v1 v2 ...`` text file into float arrays (non-numeric lines skipped)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "calibration file not found")
    out: dict[str, np.ndarray] = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        key, _, value = line.partition(":")
        try:
            out[key.strip()] = np.array([float(x) for x in value.split()], dtype=float)
        except ValueError:
            continue  # e.g. 'calib_time: 15-Mar-2012 11:37:16'
    return out


def require_matrix(values: dict[str, np.ndarray], key: str, shape: tuple[int, ...], path: str | Path) -> np.ndarray:
    """``values[key]`` reshaped to ``shape``; :class:`InputError` when missing, wrongly sized or not finite."""
    if key not in values:
        raise InputError(path, f"lacks the field '{key}'")
    arr = values[key]
    if arr.size != int(np.prod(shape)):
        raise InputError(path, f"field '{key}' has {arr.size} numbers, expected {int(np.prod(shape))}")
    if not np.all(np.isfinite(arr)):
        raise InputError(path, f"field '{key}' has non-finite values")
    return arr.reshape(shape)


def read_pose_rows(path: Path, n_numbers: int, layout: str) -> np.ndarray:
    """(N, n_numbers) finite rows of a text pose file, or :class:`InputError` naming the file."""
    try:
        rows = np.loadtxt(path, dtype=float, ndmin=2)
    except ValueError as exc:
        raise InputError(path, f"cannot parse poses ({exc})") from None
    if rows.shape[1] != n_numbers:
        raise InputError(path, f"each pose line needs {n_numbers} numbers ({layout}), found {rows.shape[1]}")
    if not np.all(np.isfinite(rows)):
        raise InputError(path, "poses contain NaN or infinite values")
    return rows


def read_poses_txt(path: str | Path) -> np.ndarray:
    """Read a KITTI pose file: one row-major 3x4 matrix per line. Returns (N, 4, 4)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "pose file not found")
    rows = read_pose_rows(path, 12, "3x4 row-major")
    T = np.tile(np.eye(4), (len(rows), 1, 1))
    T[:, :3, :4] = rows.reshape(-1, 3, 4)
    return T


def write_poses_txt(path: str | Path, T: np.ndarray) -> None:
    """Write (N, 4, 4) transforms as KITTI pose lines (row-major 3x4)."""
    T = np.asarray(T, dtype=float)
    np.savetxt(path, T[:, :3, :4].reshape(len(T), 12), fmt="%.12e")
