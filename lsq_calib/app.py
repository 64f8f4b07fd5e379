"""The application layer shared by ``lsq-calib`` and ``lsq-calib eval``.

What both command lines and both drivers (:mod:`lsq_calib.pipeline`, :mod:`lsq_calib.eval`) do
the same way: open a dataset (:func:`open_sequence`), create a result folder
(:func:`prepare_out_dir`) and write JSON into it (:func:`write_json`), set up the log for a
command (:func:`command_logging`) and format ``--help`` (:class:`HelpFormatter`,
:class:`ArgumentParser`). The config file and the ablations have their own modules
(:mod:`lsq_calib.config_file`, :mod:`lsq_calib.ablations`).
"""
from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import warnings
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .errors import ConfigError, InputError

if TYPE_CHECKING:
    from .datasets.base import Sequence
    from .datasets.synthetic import SyntheticConfig
    from .odometry import OdometryConfig, OdometryResult

#: the format of log lines on the terminal
LOG_FORMAT = "%(levelname)s %(name)s: %(message)s"

#: dataset kinds the command lines accept
DATASET_KINDS = ("synthetic", "kitti", "kitti-raw", "kitti360", "folder", "rosbag")


def default_camera(kind: str) -> str:
    """The camera a dataset kind calibrates when none is named: KITTI's cam2, KITTI-360's cam0."""
    return "cam0" if kind == "kitti360" else "cam2"

#: ``pose_source`` of a sequence whose LiDAR poses come from :mod:`lsq_calib.odometry`
ODOMETRY_POSE_SOURCE = "lidar odometry (scan-to-map point-to-plane ICP)"


# ------------------------------------------------------------------------------ command lines
class HelpFormatter(argparse.HelpFormatter):
    """Adds ``(default: X)`` to an option's help where the default says something (not None,
    False or a counter's 0) and the help text does not already name it."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        quiet = (action.default is None or action.default is False or action.default == argparse.SUPPRESS
                 or isinstance(action, argparse._CountAction))
        if "default" in text or quiet or not action.option_strings:
            return text
        return text + " (default: %(default)s)"


class ArgumentParser(argparse.ArgumentParser):
    """Usage errors are bad options: a one-line message ``"<prog>: error: ..."`` and exit code 3
    (:class:`~lsq_calib.errors.ConfigError`), as for every other bad option."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        self.print_usage(sys.stderr)
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(ConfigError.exit_code)


@contextlib.contextmanager
def command_logging(verbose: int, progress_bars: bool = False, progress_lines: bool = False) -> Iterator[None]:
    """The log of one command, for the duration of the ``with`` block.

    Parameters
    ----------
    verbose : 0: the library's messages stay quiet (errors only: its findings reach the user
        through the summary and the result files); 1: INFO; 2 and more: DEBUG.
    progress_bars : tqdm bars are drawn: log lines go above them, not through them.
    progress_lines : at ``verbose`` 0, the ``lsq_calib.progress`` log still shows (one line per
        step of a long command, where no bar is drawn).

    Log lines go to ``sys.stderr`` (as it is when the block starts) in :data:`LOG_FORMAT`. The
    root logger's handlers and level and the package logger's level are put back afterwards, so
    in-process callers (tests, notebooks) keep their logging.
    """
    # numba falls back from an old TBB to OpenMP and says so on every run: not the user's concern
    warnings.filterwarnings("ignore", message="The TBB threading layer requires")
    level = logging.WARNING if verbose <= 0 else logging.INFO if verbose == 1 else logging.DEBUG
    root, package = logging.getLogger(), logging.getLogger("lsq_calib")
    saved = (list(root.handlers), root.level, package.level)
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter(LOG_FORMAT))
    for old in saved[0]:
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(level)
    package.setLevel(logging.ERROR if verbose <= 0 else level)
    progress = logging.getLogger("lsq_calib.progress")
    saved_progress = progress.level
    if progress_lines:
        progress.setLevel(logging.INFO)
    redirect: contextlib.AbstractContextManager = contextlib.nullcontext()
    if progress_bars and verbose > 0:
        from tqdm.contrib.logging import logging_redirect_tqdm

        redirect = logging_redirect_tqdm()
    try:
        with redirect:
            yield
    finally:
        root.removeHandler(handler)
        for old in saved[0]:
            root.addHandler(old)
        root.setLevel(saved[1])
        package.setLevel(saved[2])
        progress.setLevel(saved_progress)


# ------------------------------------------------------------------------------ data and folders
def camera_names(text: str) -> list[str]:
    """``"cam2,cam3"`` -> ``["cam2", "cam3"]`` (cameras, or a bag's topics, of a rig run);
    :class:`ConfigError` for an empty name or a repeat."""
    names = [part.strip() for part in str(text).split(",")]
    if any(not n for n in names):
        raise ConfigError(f"'{text}': an empty name (write e.g. cam2,cam3)")
    if len(set(names)) != len(names):
        raise ConfigError(f"'{text}' names a camera twice")
    return names


def open_sequence(kind: str, *, synthetic: SyntheticConfig | None = None, root: Path | None = None,
                  seq: str | int | None = None, path: Path | None = None, camera: str = "cam2",
                  frames: str | None = None, name: str | None = None, drive: str | int | None = None,
                  need_ground_truth: bool = False, options: dict[str, Any] | None = None) -> Sequence:
    """The sequence a command names, frame selection applied, with at least 2 frames.

    Parameters
    ----------
    kind : ``"synthetic"`` (the built-in scene of ``synthetic``, the default preset when
        ``None``) or a kind of :mod:`lsq_calib.datasets.registry`.
    root, seq, path, camera, drive : as :func:`lsq_calib.datasets.registry.open_dataset` takes them.
    frames : frame selection ``"start:stop:step"`` (``None``: all).
    name : how messages name the dataset (default: the sequence's name).
    need_ground_truth : the sequence must have a ground-truth extrinsic (the evaluation
        measures errors against it).
    options : keyword options of the kind's opener (the topics of ``"rosbag"``).

    Raises
    ------
    ConfigError : unknown kind, bad frame selection, fewer than 2 frames, or no ground truth
        where one is needed.
    InputError : from the adaptor, naming the file or folder.
    """
    if kind == "synthetic":
        from .datasets.synthetic import PRESETS, load_synthetic

        sequence = load_synthetic(PRESETS["default"] if synthetic is None else synthetic, frames=frames, camera=camera)
    else:
        from .datasets.registry import open_dataset

        sequence = open_dataset(kind, root=root, seq=seq, camera=camera, frames=frames, path=path, drive=drive,
                                **(options or {}))
    label = name or sequence.name
    if need_ground_truth and sequence.T_cam_lidar_gt is None:
        raise ConfigError(f"{label} ({sequence.name}) has no ground-truth extrinsic: "
                          "the evaluation measures errors against one")
    if len(sequence) < 2:
        raise ConfigError(f"{label}: calibration needs at least 2 frames, the selection has {len(sequence)}")
    check_input_files(sequence)
    return sequence


def check_input_files(sequence: Sequence) -> None:
    """Every selected frame's scan read and checked, and its image's size (from a PNG header, else
    by decoding it) compared with the camera, so that a bad file stops a command before odometry runs or a
    result folder is made. Raises :class:`InputError` naming the file (a scan's reader's own
    checks: truncated, empty, NaN, unreadable; an image that is not a regular file, is cut short or
    has another size)."""
    from .datasets.io import decode_image
    from .datasets.kitti import png_complete, png_size

    height, width = sequence.recorded_shape
    for i in range(len(sequence)):
        sequence.scan(i)
        image_path = Path(sequence.image_paths[i])
        size = png_size(image_path)
        if size is None:  # not a PNG: decoded once, to be sure it is an image
            image = decode_image(image_path)
            size = (int(image.shape[1]), int(image.shape[0]))
        elif not png_complete(image_path):
            raise InputError(image_path, "PNG is cut short (no IEND chunk at its end): a truncated copy?")
        if size != (width, height):
            raise InputError(image_path, f"image is {size[0]}x{size[1]} but the camera expects {width}x{height}")


def with_odometry_poses(sequence: Sequence, cache: Path, config: OdometryConfig,
                        progress: Any = None) -> tuple[Sequence, OdometryResult]:
    """``sequence`` with LiDAR poses from :func:`lsq_calib.odometry.cached_lidar_poses` (cached in
    ``cache``: reused when it matches the scans and ``config``), and the odometry result.

    ``progress`` is called with ``(frames done, frames)``. Raises what the odometry raises
    (:class:`~lsq_calib.errors.DegenerateError`, ...).
    """
    from . import odometry

    cache.parent.mkdir(parents=True, exist_ok=True)
    odo = odometry.cached_lidar_poses(sequence, cache, config, progress)
    return sequence.with_poses(odo.T_world_lidar, ODOMETRY_POSE_SOURCE), odo


def prepare_out_dir(out: Path | None, prefix: str, force: bool) -> Path:
    """Create the result folder (``None``: ``outputs/<prefix>-<time>``); refuse an existing
    non-empty one unless ``force`` (:class:`InputError`)."""
    if out is None:
        out = Path("outputs") / f"{prefix}-{datetime.now():%Y%m%d-%H%M%S}"
    out = Path(out)
    try:
        if out.exists() and not out.is_dir():
            raise InputError(out, "result path exists and is not a folder")
        if out.is_dir() and any(out.iterdir()) and not force:
            raise InputError(out, "result folder exists and is not empty; choose another --out or pass --force")
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".lsq_calib_write_test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise InputError(out, f"cannot create or write the result folder: {_os_problem(exc, out)}") from None
    return out


def _os_problem(exc: OSError, named: Path) -> str:
    """An OSError's reason, with the path it concerns when that is not the one already named."""
    where = f" ({exc.filename})" if exc.filename is not None and str(exc.filename) != str(named) else ""
    return f"{exc.strerror or exc}{where}"


def os_error_message(exc: OSError) -> str:
    """The one-line message of an OSError that reached a command line: ``"<path>: <reason>"``."""
    return f"{exc.filename}: {exc.strerror or exc}" if exc.filename is not None else str(exc)


def write_json(path: Path, data: Any) -> Path:
    """Write ``data`` as indented JSON (NaN and infinities as ``null``); returns the path."""
    from .report import to_jsonable

    path.write_text(json.dumps(to_jsonable(data), indent=2, allow_nan=False) + "\n")
    return path
