"""Low-level readers for scans, images and transforms, with input validation.

Every problem is raised as :class:`lsq_calib.errors.InputError` naming the file.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError

#: tolerance of :func:`require_rigid` on ``R^T R - I`` and ``det R - 1``: KITTI's stored rotations
#: are orthonormal only to about 1e-6, so this is loose; a scale, a shear or a reflection is far off
RIGID_TOLERANCE = 1e-3


def read_text_file(path: str | Path, what: str = "file") -> str:
    """The text of ``path`` (UTF-8); :class:`InputError` naming the file when it is missing, a
    folder, unreadable, binary or not UTF-8."""
    path = Path(path)
    if path.is_dir():
        raise InputError(path, f"{what} is a folder, not a file")
    if not path.is_file():
        raise InputError(path, f"{what} not found")
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise InputError(path, f"cannot read {what} ({exc.strerror or exc})") from None
    if b"\0" in data:
        raise InputError(path, f"{what} is binary, not text")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(path, f"{what} is not UTF-8 text (byte {exc.start}: {data[exc.start:exc.start + 1]!r})") from None


def rigid_problem(T: np.ndarray, atol: float = RIGID_TOLERANCE) -> str | None:
    """Why the 4x4 ``T`` is not a rigid transform (``None`` when it is): its 3x3 part must be a
    rotation (``R^T R = I`` within ``atol``, ``det R = +1``) and its last row ``0 0 0 1``."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return "has NaN or infinite values" if T.shape == (4, 4) else f"has shape {T.shape}, not 4x4"
    R = T[:3, :3]
    det = float(np.linalg.det(R))
    if det <= 0:
        kind = "a reflection" if det < 0 else "singular"
        return f"its 3x3 part has determinant {det:.3g}: {kind}, not a rotation"
    deviation = float(np.abs(R.T @ R - np.eye(3)).max())
    if deviation > atol or abs(det - 1.0) > atol:
        return (f"its 3x3 part is not a rotation (R^T R deviates from I by {deviation:.3g}, det {det:.6g}; "
                f"tolerance {atol:g}): a scale or shear?")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=atol):
        return f"its last row is {' '.join(f'{v:g}' for v in T[3])}, not 0 0 0 1"
    return None


def require_rigid(T: np.ndarray, path: str | Path, what: str, atol: float = RIGID_TOLERANCE) -> np.ndarray:
    """``T`` (4, 4) as float when it is a rigid transform, else :class:`InputError` naming ``path`` and ``what``."""
    problem = rigid_problem(T, atol)
    if problem is not None:
        raise InputError(path, f"{what} is not a rigid transform: {problem}")
    return np.asarray(T, dtype=float)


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
    check_regular_file(path, "scan file")
    size = path.stat().st_size
    if size % 16 != 0:
        raise InputError(path, f"size {size} bytes is not a multiple of 16 (float32 x, y, z, reflectance): truncated scan?")
    pts = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    return _check_points(path, pts)


def check_regular_file(path: Path, what: str) -> None:
    """:class:`InputError` unless ``path`` is a regular file (a folder, a dangling link or a
    missing file is named as such)."""
    if path.is_file():
        return
    if path.is_symlink() and not path.exists():
        raise InputError(path, f"{what} is a dangling link (its target {path.readlink()} does not exist)")
    if path.is_dir():
        raise InputError(path, f"{what} is a folder, not a file")
    if path.exists():
        raise InputError(path, f"{what} is not a regular file")
    raise InputError(path, f"{what} not found")


_PLY_SIZES = {"char": 1, "int8": 1, "uchar": 1, "uint8": 1, "short": 2, "int16": 2, "ushort": 2, "uint16": 2,
              "int": 4, "int32": 4, "uint": 4, "uint32": 4, "float": 4, "float32": 4, "double": 8, "float64": 8}


def _point_cloud_header_problem(path: Path, suffix: str) -> str | None:
    """Why ``path`` is not a PCD / PLY file whose body holds what its header declares (``None``
    when it looks right): open3d returns the declared number of points, zero-filled, with only
    a warning when the body is cut short, so a truncated file would be read as a wrong scan."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        head = fh.read(65536)
    if not head:
        return "file is empty (0 bytes)"
    if suffix == ".ply":
        if not head.startswith(b"ply"):
            return "not a PLY file (it does not start with 'ply')"
        return _ply_body_problem(head, size)
    return _pcd_body_problem(head, size)


def _ply_body_problem(head: bytes, size: int) -> str | None:
    end = head.find(b"end_header")
    if end < 0:
        return "not a PLY file (no end_header line in its first 64 KiB)"
    body_start = head.find(b"\n", end) + 1
    lines = [ln.split() for ln in head[:end].decode("latin-1").splitlines() if ln.strip()]
    fmt = next((ln[1] for ln in lines if ln[0] == "format" and len(ln) > 1), None)
    elements: list[list[Any]] = []  # [name, count, stride or None for list properties]
    try:
        for ln in lines:
            if ln[0] == "element":
                elements.append([ln[1], int(ln[2]), 0])
            elif ln[0] == "property" and elements:
                elements[-1][2] = None if ln[1] == "list" or elements[-1][2] is None else elements[-1][2] + _PLY_SIZES[ln[1]]
    except (IndexError, KeyError, ValueError):
        return "PLY header is malformed (an element or property line it cannot read)"
    if fmt is None or not any(e[0] == "vertex" for e in elements):
        return "PLY header lacks its format or vertex element"
    if fmt == "ascii":
        needed = sum(e[1] for e in elements)
        with_body = len([ln for ln in head[body_start:].splitlines() if ln.strip()]) if size <= len(head) else needed
        if with_body < needed:
            return f"PLY body is cut short: {with_body} lines for the {needed} its header declares"
        return None
    if all(e[2] is not None for e in elements):
        needed = sum(e[1] * e[2] for e in elements)
        if size - body_start < needed:
            return f"PLY body is cut short: {size - body_start} bytes for the {needed} its header declares"
    return None


def _pcd_body_problem(head: bytes, size: int) -> str | None:
    fields: dict[str, list[str]] = {}
    body_start = -1
    offset = 0
    for raw in head.splitlines(keepends=True):
        offset += len(raw)
        words = raw.decode("latin-1").split()
        if not words or words[0].startswith("#"):
            continue
        fields[words[0].upper()] = words[1:]
        if words[0].upper() == "DATA":
            body_start = offset
            break
    if "FIELDS" not in fields or body_start < 0:
        return "not a PCD file (its header lacks the FIELDS and DATA lines)"
    try:
        points = int(fields["POINTS"][0]) if "POINTS" in fields else int(fields["WIDTH"][0]) * int(fields["HEIGHT"][0])
        sizes = [int(v) for v in fields.get("SIZE", [])]
        counts = [int(v) for v in fields.get("COUNT", ["1"] * len(sizes))]
    except (KeyError, IndexError, ValueError):
        return "PCD header is malformed (POINTS, WIDTH, HEIGHT, SIZE or COUNT unreadable)"
    data = (fields["DATA"] or ["?"])[0].lower()
    if data == "binary" and sizes and len(counts) == len(sizes):
        needed = points * sum(s * c for s, c in zip(sizes, counts))
        if size - body_start < needed:
            return f"PCD body is cut short: {size - body_start} bytes for the {needed} its header declares"
    elif data == "ascii" and size <= len(head):
        lines = len([ln for ln in head[body_start:].splitlines() if ln.strip()])
        if lines < points:
            return f"PCD body is cut short: {lines} lines for the {points} points its header declares"
    return None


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
    check_regular_file(path, "scan file")
    problem = _point_cloud_header_problem(path, suffix)
    if problem is not None:
        raise InputError(path, problem)
    import open3d as o3d

    try:
        pcd = o3d.t.io.read_point_cloud(str(path))  # type: ignore[arg-type]  # open3d's stub says PathLike; it takes str
    except Exception as exc:
        raise InputError(path, f"cannot read point cloud ({exc})") from None
    if "positions" not in pcd.point:
        raise InputError(path, f"no points could be read: an empty scan, or a {suffix[1:].upper()} body "
                               "that does not match its header")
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
    img = decode_image(path)
    if img.ndim == 3 and img.shape[2] == 1:
        img = img[:, :, 0]
    if img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] not in (3, 4)):
        raise InputError(path, f"image has shape {img.shape}; expected grey, RGB or RGBA")
    if img.dtype not in (np.uint8, np.uint16):
        raise InputError(path, f"image has {img.dtype} pixels; expected 8 or 16 bit")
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


def decode_image(path: Path) -> np.ndarray:
    """The image at ``path`` as OpenCV decodes it (``IMREAD_UNCHANGED``): bytes read by Python,
    decoded with ``cv2.imdecode`` (``cv2.imread`` crashes on some non-UTF-8 file names)."""
    import cv2

    check_regular_file(path, "image file")
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as exc:
        raise InputError(path, f"cannot read image ({exc.strerror or exc})") from None
    if data.size == 0:
        raise InputError(path, "image file is empty (0 bytes)")
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None or img.size == 0:
        raise InputError(path, "cannot decode image (corrupt or not an image)")
    return img


def read_key_value_file(path: str | Path) -> dict[str, np.ndarray]:
    """Read a KITTI-style ``key: v1 v2 ...`` text file into float arrays (non-numeric lines skipped;
    :func:`require_matrix` tells a non-numeric field from a missing one)."""
    path = Path(path)
    text = read_text_file(path, "calibration file")
    out: dict[str, np.ndarray] = {}
    for line in text.splitlines():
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
        raw = _raw_field(Path(path), key)
        if raw is not None:
            raise InputError(path, f"field '{key}' is not numeric: '{raw[:40]}'")
        raise InputError(path, f"lacks the field '{key}'")
    arr = values[key]
    if arr.size != int(np.prod(shape)):
        raise InputError(path, f"field '{key}' has {arr.size} numbers, expected {int(np.prod(shape))}")
    if not np.all(np.isfinite(arr)):
        raise InputError(path, f"field '{key}' has non-finite values")
    return arr.reshape(shape)


def _raw_field(path: Path, key: str) -> str | None:
    """The text after ``key:`` in a key-value file, or ``None`` when no line has the key."""
    try:
        text = read_text_file(path, "calibration file")
    except InputError:
        return None
    for line in text.splitlines():
        name, colon, value = line.partition(":")
        if colon and name.strip() == key:
            return value.strip()
    return None


def read_pose_rows(path: Path, n_numbers: int, layout: str) -> np.ndarray:
    """(N, n_numbers) finite rows of a text pose file, or :class:`InputError` naming the file."""
    text = read_text_file(path, "pose file")
    lines = [ln for ln in text.splitlines() if ln.split("#", 1)[0].strip()]
    if not lines:
        raise InputError(path, "pose file is empty (no pose lines)")
    try:
        rows = np.loadtxt(lines, dtype=float, ndmin=2)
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
    return require_rigid_poses(T, path)


def require_rigid_poses(T: np.ndarray, path: str | Path) -> np.ndarray:
    """Poses (N, 4, 4) when every one is rigid (:func:`rigid_problem`), else :class:`InputError`
    naming the file and the first pose (counted from 1 over the pose lines) that is not."""
    for k, pose in enumerate(T):
        problem = rigid_problem(pose)
        if problem is not None:
            raise InputError(path, f"pose {k + 1} of {len(T)} is not a rigid transform: {problem}")
    return T


def write_poses_txt(path: str | Path, T: np.ndarray) -> None:
    """Write (N, 4, 4) transforms as KITTI pose lines (row-major 3x4)."""
    T = np.asarray(T, dtype=float)
    np.savetxt(path, T[:, :3, :4].reshape(len(T), 12), fmt="%.12e")
