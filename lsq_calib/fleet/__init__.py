"""Fleet scale: many calibrations on Dask, and a quick check of a calibration in service.

* :func:`calibrate_many` (:mod:`.batch`): the jobs of a manifest (:func:`read_manifest`,
  :mod:`.manifest`) on a Dask cluster, each into its own result folder, failures recorded,
  finished jobs skipped on a rerun; then the fleet table and plot (:mod:`.table`).
* :func:`check` (:mod:`.drift`): a short local fit from the extrinsic in service; the change,
  its covariance and Mahalanobis distance, and ``consistent`` / ``drifted`` / ``cannot tell``.

Command lines: ``lsq-calib batch MANIFEST`` and ``lsq-calib check --extrinsic FILE``
(:mod:`.cli`); the workflow is described in ``docs/fleet.md``.
"""
from __future__ import annotations

from .batch import JobRecord, calibrate_many, plan_batch, run_job
from .change import Change, change_between, mahalanobis
from .drift import CANNOT_TELL, CONSISTENT, DRIFTED, CheckConfig, CheckResult, check, judge_change
from .manifest import COLUMNS, Job, read_manifest

__all__ = ["CANNOT_TELL", "COLUMNS", "CONSISTENT", "DRIFTED", "Change", "CheckConfig", "CheckResult", "Job",
           "JobRecord", "calibrate_many", "change_between", "check", "judge_change", "mahalanobis", "plan_batch",
           "read_manifest", "run_job"]
