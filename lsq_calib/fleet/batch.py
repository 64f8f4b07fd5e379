"""Many calibrations on a Dask cluster: :func:`calibrate_many`.

Each :class:`~lsq_calib.fleet.manifest.Job` runs :func:`lsq_calib.pipeline.run` on a Dask
worker and writes its own result folder ``OUT/jobs/<name>/`` (the files of ``lsq-calib``) plus
``job.json``: the job's fingerprint, its state (``running``, ``finished`` or ``error``) and its
:class:`JobRecord`. A job that raises is recorded (``status`` ``error`` and the message) and the
others go on; a worker that dies (out of memory) is recorded the same way.

Resume: a job whose folder holds a ``finished`` ``job.json`` with the same fingerprint (same
settings) and a ``result.json`` is skipped and its record read back. A folder left ``running``
(an interrupted batch) or ``error`` is this batch's own and is run again. Any other non-empty
folder, or a finished one of other settings, is not overwritten without ``force``: the batch
stops before running anything.

The engine is Dask distributed: an in-process ``LocalCluster`` (one single-threaded worker
process per job slot, a memory limit per worker) unless a ``distributed.Client`` is given (for
example one connected to a multi-machine cluster with ``Client("tcp://scheduler:8786")``; its
workers need lsq_calib installed and the data and ``OUT`` at the same paths).
"""
from __future__ import annotations

import contextlib
import logging
import math
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ..app import prepare_out_dir, write_json
from ..errors import InputError, LsqCalibError
from .manifest import Job

log = logging.getLogger(__name__)

#: ``job.json`` and the batch's own marker file
JOB_FILE, BATCH_FILE = "job.json", "batch.json"
#: the batch folder of :func:`calibrate_many` when none is given
DEFAULT_OUT = Path("outputs") / "batch"
#: ``status`` of a job that raised (the others are the verdict's: calibrated, poorly_constrained, failed)
ERROR = "error"

_NAN3 = (math.nan,) * 3


@dataclass(frozen=True)
class JobRecord:
    """The outcome of one job (one row of ``fleet.csv``).

    Attributes
    ----------
    name, row, dataset, vehicle, date : the job's (see :class:`~lsq_calib.fleet.manifest.Job`).
    status : the result's verdict (``calibrated``, ``poorly_constrained``, ``failed``) or
        ``error`` (the job raised; ``message`` says what).
    message : the verdict's first reason, or the error (one line); empty when calibrated.
    T_cam_lidar : (16,) the estimate, row-major (NaN for an error).
    covariance : (36,) its covariance, row-major, over ``xi = [rho (m), phi (rad)]`` (left
        perturbation, camera frame; NaN when undetermined).
    std_translation_m, std_rotation_deg : (3,) per-axis sigmas (camera x, y, z).
    n_frames : frames of the dataset.
    time_s : wall time of the run, s.
    out_dir : the job's result folder.
    resumed : the record was read back from a finished folder, not run now.
    """

    name: str
    row: int
    dataset: str
    vehicle: str | None
    date: str | None
    status: str
    message: str
    T_cam_lidar: tuple[float, ...] = (math.nan,) * 16
    covariance: tuple[float, ...] = (math.nan,) * 36
    std_translation_m: tuple[float, ...] = _NAN3
    std_rotation_deg: tuple[float, ...] = _NAN3
    n_frames: int = 0
    time_s: float = math.nan
    out_dir: str = ""
    resumed: bool = False

    @property
    def ok(self) -> bool:
        """The job produced a result (whatever its verdict)."""
        return self.status != ERROR

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> JobRecord:
        def floats(v: Any) -> tuple[float, ...]:
            return tuple(math.nan if x is None else float(x) for x in v)

        known = {f for f in cls.__dataclass_fields__}
        values = {k: v for k, v in data.items() if k in known}
        for key in ("T_cam_lidar", "covariance", "std_translation_m", "std_rotation_deg"):
            if key in values:
                values[key] = floats(values[key])
        return cls(**values)


@dataclass(frozen=True)
class BatchPlan:
    """What a batch will do: the jobs to run (with whether their folder may be written into)
    and the finished ones it skips."""

    to_run: tuple[tuple[Job, bool], ...]
    skipped: tuple[JobRecord, ...]
    out: Path
    jobs: tuple[Job, ...] = field(repr=False, default=())


def job_folder(out: Path, job: Job) -> Path:
    return Path(out) / "jobs" / job.name


def _error_record(job: Job, message: str, folder: Path, time_s: float) -> JobRecord:
    return JobRecord(job.name, job.row, job.dataset, job.vehicle, job.date, ERROR, message.splitlines()[0],
                     time_s=time_s, out_dir=str(folder))


def _write_job_file(folder: Path, job: Job, state: str, record: JobRecord | None, **extra: Any) -> None:
    write_json(folder / JOB_FILE, {"name": job.name, "manifest_row": job.row, "fingerprint": job.fingerprint(),
                                   "state": state, "record": None if record is None else asdict(record), **extra})


def run_job(job: Job, folder: Path, may_overwrite: bool) -> JobRecord:
    """Run one job into ``folder`` (on a worker); never raises for a calibration problem.

    ``job.json`` says ``running`` during the run and ``finished`` or ``error`` after it.
    """
    from ..pipeline import run

    t0 = time.perf_counter()
    folder = Path(folder)
    try:
        prepare_out_dir(folder, "job", may_overwrite)
        _write_job_file(folder, job, "running", None)
        summary = run(replace(job.run, out=folder, force=True), show_progress=False)
    except Exception as exc:  # a bug in one job must not stop the fleet either: recorded with its traceback
        record = _error_record(job, f"{type(exc).__name__}: {exc}", folder, time.perf_counter() - t0)
        # only into a folder this job has claimed (not a foreign one prepare_out_dir refused)
        if (folder / JOB_FILE).is_file():
            extra = {} if isinstance(exc, LsqCalibError) else {"traceback": traceback.format_exc()}
            _write_job_file(folder, job, ERROR, record, **extra)
        return record
    r = summary.result
    record = JobRecord(
        job.name, job.row, job.dataset, job.vehicle, job.date, r.status, r.verdict.reasons[0] if r.verdict.reasons else "",
        T_cam_lidar=tuple(float(v) for v in np.ravel(r.T_cam_lidar)),
        covariance=tuple(float(v) for v in np.ravel(r.covariance)),
        std_translation_m=tuple(float(v) for v in r.std_translation_m),
        std_rotation_deg=tuple(float(v) for v in r.std_rotation_deg),
        n_frames=summary.n_frames, time_s=time.perf_counter() - t0, out_dir=str(folder))
    _write_job_file(folder, job, "finished", record)
    return record


def _read_job_file(folder: Path) -> dict[str, Any] | None:
    import json

    try:
        data = json.loads((folder / JOB_FILE).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def plan_batch(jobs: list[Job], out: Path, force: bool = False) -> BatchPlan:
    """Which jobs run and which are skipped as finished; refuses folders that are not this batch's.

    Raises
    ------
    InputError : ``out`` is a non-empty folder that is not a batch's, or a job's folder holds
        something other than this batch's job (without ``force``); nothing has run then.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise InputError(out, "batch result path exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / BATCH_FILE).is_file() and not force:
        raise InputError(out, "folder exists, is not empty and is not a batch's result folder; "
                              "choose another --out or pass --force")
    to_run: list[tuple[Job, bool]] = []
    skipped: list[JobRecord] = []
    for job in jobs:
        folder = job_folder(out, job)
        if not folder.is_dir() or not any(folder.iterdir()):
            to_run.append((job, False))
            continue
        data = _read_job_file(folder)
        state = None if data is None else data.get("state")
        same = data is not None and data.get("fingerprint") == job.fingerprint()
        if state == "finished" and same and (folder / "result.json").is_file() and data is not None:
            skipped.append(replace(JobRecord.from_dict(data["record"]), resumed=True, out_dir=str(folder)))
        elif state in ("running", ERROR) or force:
            to_run.append((job, True))
        elif state == "finished":
            raise InputError(folder, f"{job.where}: holds a finished job with other settings; "
                                     "remove the folder or pass --force to run it again")
        else:
            raise InputError(folder, f"{job.where}: result folder exists and is not a job of this batch; "
                                     "choose another --out or pass --force")
    return BatchPlan(tuple(to_run), tuple(skipped), out, tuple(jobs))


@contextlib.contextmanager
def local_client(workers: int, memory_per_worker: str | None) -> Iterator[Any]:
    """A ``distributed.Client`` on an in-process ``LocalCluster``: ``workers`` single-threaded
    worker processes, each limited to ``memory_per_worker`` (``"2GiB"``; ``None``: Dask's share of
    the machine); closed, processes and all, on leaving."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                      memory_limit=memory_per_worker or "auto", dashboard_address=None,
                      silence_logs=logging.ERROR) as cluster, Client(cluster) as client:
        yield client


ProgressCallback = Callable[[int, int, JobRecord], None]


def calibrate_many(jobs: list[Job], client: Any = None, *, out: str | Path | None = None, workers: int = 1,
                   memory_per_worker: str | None = None, force: bool = False,
                   progress: ProgressCallback | None = None) -> list[JobRecord]:
    """Run the jobs on Dask, each into ``OUT/jobs/<name>/``, and write the fleet table.

    Parameters
    ----------
    jobs : from :func:`~lsq_calib.fleet.manifest.read_manifest`.
    client : a ``distributed.Client`` (e.g. of a multi-machine cluster); ``None``: a
        ``LocalCluster`` of ``workers`` processes with ``memory_per_worker`` each, started for
        this call and shut down after it.
    out : the batch folder (default :data:`DEFAULT_OUT`; the same folder again resumes):
        ``jobs/``, ``batch.json``, ``fleet.csv``, ``fleet.md`` and, with vehicle and date
        columns, ``fleet_extrinsics.png``.
    force : write into folders that are not this batch's (see :func:`plan_batch`).
    progress : called ``(jobs done, jobs, record)`` after each job, skipped ones first.

    Returns
    -------
    list[JobRecord] : in manifest order; skipped (finished) jobs have ``resumed=True``.

    Raises
    ------
    InputError : a folder conflict (:func:`plan_batch`); nothing has run then.
    """
    from .table import write_fleet_outputs

    plan = plan_batch(jobs, Path(DEFAULT_OUT if out is None else out), force)
    out = plan.out
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / BATCH_FILE, {"jobs": [{"name": j.name, "row": j.row, "where": j.where, "dataset": j.dataset,
                                            "fingerprint": j.fingerprint()} for j in jobs]})
    total = len(jobs)
    records: dict[str, JobRecord] = {}
    say = progress or (lambda done, n, record: None)
    for record in plan.skipped:
        records[record.name] = record
        say(len(records), total, record)
    try:
        if plan.to_run:
            with (contextlib.nullcontext(client) if client is not None
                  else local_client(workers, memory_per_worker)) as c:
                for record in _submit(c, plan, out):
                    records[record.name] = record
                    say(len(records), total, record)
    finally:
        done = [records[j.name] for j in jobs if j.name in records]
        if done:
            write_fleet_outputs(done, jobs, out)
    return [records[j.name] for j in jobs]


def _submit(client: Any, plan: BatchPlan, out: Path) -> Iterator[JobRecord]:
    """Submit the plan's jobs and yield their records as they finish."""
    from distributed import as_completed

    futures = {client.submit(run_job, job, job_folder(out, job), overwrite, key=f"lsq-calib-{job.name}-{job.fingerprint()}",
                             pure=False): job for job, overwrite in plan.to_run}
    try:
        for future in as_completed(futures):
            job = futures[future]
            try:
                yield future.result()
            except Exception as exc:  # the worker died (memory limit) or the cluster lost it
                folder = job_folder(out, job)
                record = _error_record(job, f"worker lost the job: {type(exc).__name__}: {exc}", folder, math.nan)
                if folder.is_dir():
                    _write_job_file(folder, job, "error", record)
                yield record
    finally:
        for future in futures:
            future.cancel()
