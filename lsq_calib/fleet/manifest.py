"""The batch manifest: one row per calibration job, read from YAML or CSV into :class:`Job` items.

A row holds the options of one ``lsq-calib`` run, under these column names:

``dataset`` (required)
    a dataset spec as ``lsq-calib eval`` takes it (:func:`lsq_calib.eval.specs.parse_dataset_spec`):
    ``synthetic[:PRESET]``, ``kitti:SEQ`` (with ``root``) or ``kitti:SEQUENCE_DIR``,
    ``kitti-raw:DRIVE_DIR``, ``kitti360:ROOT``, ``folder:DIR``.
``frames``, ``camera``, ``drive``, ``root``, ``config``, ``init``, ``init_uncertainty``, ``starts``, ``seed``, ``ablation``
    as the options of the same name (``--frames`` ...; ``root`` is ``--root``).
``reference``
    optional: a file with the extrinsic the result is compared with (the one in service; any
    form ``--init FILE`` reads).
``vehicle``, ``date``
    optional: which vehicle, and the ISO date (``2026-12-01``, or a date and time) of the drive;
    with both, the batch draws the extrinsic of each vehicle over time.
``name``
    optional: the job's result folder under ``OUT/jobs/`` (default ``<vehicle>_<date>`` when both
    are given, else ``row<N>_<dataset>``); names are unique within a manifest.

YAML: a list of mappings, or a mapping with ``jobs`` (that list) and optional ``defaults`` (a
mapping of columns every job starts from). CSV: a header row of column names, one row per job;
an empty cell is a missing value. Relative paths (dataset folders, ``root``, ``config``, an
``init`` file, ``reference``) are taken from the manifest's folder.

Every row is checked when the manifest is read (spec, files, options, the config file), so a
bad row fails the batch before anything runs, with a one-line message naming the manifest row;
a dataset that exists but cannot be read fails its own job only, when it runs.
"""
from __future__ import annotations

import argparse
import csv
import hashlib
import json
import re
from dataclasses import asdict, dataclass, replace
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, InputError, LsqCalibError
from ..eval.specs import DatasetSpec, parse_dataset_spec
from ..pipeline import RunConfig

#: columns a manifest row may have
COLUMNS = ("name", "dataset", "frames", "camera", "drive", "root", "config", "init", "init_uncertainty", "starts",
           "seed", "ablation", "reference", "vehicle", "date")
#: ``init`` values that are modes, not files
INIT_MODES = ("auto", "axis-aligned", "gt", "perturb")


@dataclass(frozen=True)
class Job:
    """One row of a manifest, checked.

    Attributes
    ----------
    name : result folder name under ``OUT/jobs/`` (unique in the manifest).
    row : 1-based position of the row in the manifest (for messages).
    where : ``"fleet.csv row 3"``: how messages name the row.
    dataset : the dataset spec as given; ``label`` its short name (:attr:`DatasetSpec.label`).
    run : the run's settings, as the command line would build them (``out`` and ``force`` are set
        by the batch).
    reference : (4, 4) extrinsic to compare the result with, or ``None``.
    vehicle, date : as given (``date`` in ISO form), or ``None``.
    """

    name: str
    row: int
    where: str
    dataset: str
    label: str
    run: RunConfig
    reference: np.ndarray | None = None
    vehicle: str | None = None
    date: str | None = None

    def fingerprint(self) -> str:
        """Hash of everything the run depends on (settings, config file already merged, an
        ``init`` file's content): a finished folder counts as this job's only when it matches."""
        from ..report import to_jsonable

        settings = {k: v for k, v in asdict(self.run).items() if k not in ("out", "force")}
        init = Path(self.run.init)
        if self.run.init not in INIT_MODES and not self.run.init.startswith("perturb") and init.is_file():
            settings["init_file_sha256"] = hashlib.sha256(init.read_bytes()).hexdigest()
        text = json.dumps(to_jsonable(settings), sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def read_manifest(path: str | Path) -> list[Job]:
    """The jobs of a YAML (``.yaml``, ``.yml``) or CSV (``.csv``) manifest, every row checked.

    Raises
    ------
    InputError : the manifest is missing or unreadable, or a row names a missing file (the
        message names the manifest row).
    ConfigError : an unknown column, a bad dataset spec or option, a duplicate name (naming the row).
    """
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "manifest not found")
    rows = _read_rows(path)
    if not rows:
        raise InputError(path, "manifest holds no jobs")
    jobs = [_job(path, k + 1, row) for k, row in enumerate(rows)]
    seen: dict[str, Job] = {}
    for job in jobs:
        if job.name in seen:
            raise ConfigError(f"{job.where}: job name '{job.name}' is already used by row {seen[job.name].row}; "
                              "give the rows distinct 'name' values")
        seen[job.name] = job
    return jobs


def _read_rows(path: Path) -> list[dict[str, Any]]:
    """The rows as mappings (defaults applied), empty values dropped."""
    suffix = path.suffix.lower()
    if suffix == ".csv":
        rows = []
        with path.open(newline="") as f:
            for k, row in enumerate(csv.DictReader(f)):
                if None in row:  # csv puts the cells beyond the header under None
                    raise InputError(path, f"row {k + 1} has more cells than the header has columns")
                rows.append({c.strip(): v.strip() for c, v in row.items() if v is not None and v.strip()})
        return rows
    if suffix not in (".yaml", ".yml"):
        raise InputError(path, f"unsupported manifest format '{suffix}' (use .yaml, .yml or .csv)")
    import yaml

    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise InputError(path, f"cannot parse YAML ({str(exc).splitlines()[0]})") from None
    defaults: dict[str, Any] = {}
    if isinstance(data, dict):
        unknown = sorted(set(data) - {"jobs", "defaults"})
        if unknown:
            raise InputError(path, f"unknown top-level key '{unknown[0]}' (a manifest has 'jobs' and optional 'defaults')")
        defaults = data.get("defaults") or {}
        data = data.get("jobs")
        if not isinstance(defaults, dict):
            raise InputError(path, "'defaults' must be a mapping of columns")
    if not isinstance(data, list):
        raise InputError(path, "a manifest is a list of jobs (or a mapping with 'jobs' and 'defaults')")
    rows = []
    for k, row in enumerate(data):
        if not isinstance(row, dict):
            raise InputError(path, f"row {k + 1} is not a mapping of columns")
        merged = {**defaults, **row}
        rows.append({str(c): v for c, v in merged.items() if v is not None and str(v).strip() != ""})
    return rows


def _job(manifest: Path, row: int, values: dict[str, Any]) -> Job:
    """One checked :class:`Job`; errors name the row."""
    where = f"{manifest.name} row {row}"
    try:
        return _build_job(manifest.parent, row, where, values)
    except InputError as exc:
        raise InputError(exc.path, f"{where}: {exc.problem}") from None
    except LsqCalibError as exc:
        raise type(exc)(f"{where}: {str(exc).splitlines()[0]}") from None


def _build_job(base: Path, row: int, where: str, values: dict[str, Any]) -> Job:
    unknown = [c for c in values if c not in COLUMNS]
    if unknown:
        raise ConfigError(f"unknown column '{unknown[0]}' (columns: {', '.join(COLUMNS)})")
    if "dataset" not in values:
        raise ConfigError("no 'dataset' (a dataset spec such as synthetic:default or folder:DIR)")
    text = str(values["dataset"]).strip()
    root = _path(base, values.get("root"))
    spec = _resolved(parse_dataset_spec(text, root), base)
    _check_exists(spec)
    init = str(values.get("init", "auto")).strip()
    if init.split(":")[0] not in INIT_MODES:
        init_path = _path(base, init)
        if init_path is None or not init_path.is_file():
            raise InputError(init_path or Path(init), "init file not found")
        init = str(init_path)
    from ..datasets.base import parse_frame_selection

    parse_frame_selection(_text(values.get("frames")))
    config = _path(base, values.get("config"))
    if config is not None and not config.is_file():
        raise InputError(config, "config file not found")
    args = argparse.Namespace(
        dataset=spec.kind, synthetic=spec.preset or "default", seq=spec.seq or "0", root=spec.root, path=spec.path,
        frames=_text(values.get("frames")), camera=_text(values.get("camera")), drive=_text(values.get("drive")),
        init=init, init_uncertainty=_text(values.get("init_uncertainty")), starts=_int(values, "starts", 1),
        seed=_int(values, "seed", 0), out=None, force=False, config=config, ablation=_text(values.get("ablation")))
    from ..cli import run_config_from_args

    run = run_config_from_args(args)
    reference = None
    if "reference" in values:
        from ..initial import read_transform_file

        ref_path = _path(base, values["reference"])
        assert ref_path is not None
        reference = read_transform_file(ref_path)
    vehicle = _text(values.get("vehicle"))
    date = _date(values.get("date"))
    name = _text(values.get("name")) or _default_name(row, spec, vehicle, date)
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9_.-]*", name):
        raise ConfigError(f"job name '{name}' must be a plain folder name (letters, digits, '_', '.', '-')")
    return Job(name, row, where, text, spec.label, run, reference, vehicle, date)


def _resolved(spec: DatasetSpec, base: Path) -> DatasetSpec:
    """The spec with its relative folders taken from the manifest's folder."""
    def absolute(p: Path | None) -> Path | None:
        return p if p is None or p.is_absolute() else base / p

    return replace(spec, root=absolute(spec.root), path=absolute(spec.path))


def _check_exists(spec: DatasetSpec) -> None:
    """The folder a spec names must exist (its content is read by the job)."""
    folders = {"kitti-raw": spec.path, "folder": spec.path, "kitti360": spec.root}
    folder = folders.get(spec.kind)
    if spec.kind == "kitti" and spec.root is not None:  # kitti:SEQUENCE_DIR, or kitti:SEQ with a root
        by_number = spec.text.partition(":")[2].strip().isdigit()
        folder = spec.root if by_number else spec.root / "sequences" / str(spec.seq)
    if folder is not None and not folder.is_dir():
        raise InputError(folder, f"dataset folder of '{spec.text}' not found")


def _path(base: Path, value: Any) -> Path | None:
    if value is None or str(value).strip() == "":
        return None
    p = Path(str(value).strip()).expanduser()
    return p if p.is_absolute() else base / p


def _text(value: Any) -> str | None:
    return None if value is None or str(value).strip() == "" else str(value).strip()


def _int(values: dict[str, Any], column: str, default: int) -> int:
    value = values.get(column, default)
    if isinstance(value, bool) or not (isinstance(value, int) or str(value).strip().lstrip("-").isdigit()):
        raise ConfigError(f"'{column}' must be an integer, got {value!r}")
    return int(value)


def _date(value: Any) -> str | None:
    """ISO form of a date or date-time (YAML may already have parsed it)."""
    if value is None:
        return None
    if hasattr(value, "isoformat"):
        return str(value.isoformat())
    text = str(value).strip()
    try:
        datetime.fromisoformat(text)
    except ValueError:
        raise ConfigError(f"date '{text}' is not an ISO date (YYYY-MM-DD, optionally with a time)") from None
    return text


def _default_name(row: int, spec: DatasetSpec, vehicle: str | None, date: str | None) -> str:
    if vehicle and date:
        raw = f"{vehicle}_{date}"
    else:
        raw = f"row{row}_{spec.label}"
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", raw).strip("_.") or f"row{row}"


def parse_date(text: str) -> datetime:
    """A job's ``date`` as a :class:`datetime` (a bare date is midnight)."""
    return datetime.fromisoformat(text)
