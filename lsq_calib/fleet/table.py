"""The fleet table (``fleet.csv``, ``fleet.md``) and the plot of each vehicle's extrinsic over time.

``fleet.csv`` has one row per job: the job, its status and message, the extrinsic
(``T_cam_lidar``'s translation in m, ``T_lidar_cam``'s roll/pitch/yaw in degrees, as the
summary of ``lsq-calib`` prints them, and the full matrix), the per-axis sigmas (camera frame),
the change against the row's reference (degrees, metres, and its Mahalanobis distance under the
result's covariance) and the time. ``fleet.md`` shows the same as a table.

``fleet_extrinsics.png`` (drawn with OpenCV, when jobs have both a vehicle and a date): for each
of the six axes of the covariance (``rho_x, rho_y, rho_z`` in cm, ``phi_x, phi_y, phi_z`` in
degrees), each vehicle's estimates over time as points with 1-sigma error bars, taken relative
to that vehicle's base: the reference of its earliest job that has one, else its earliest
result. Jobs that raised are marked by a red cross on the time axis.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from ..eval.tables import _md_table, _write_csv, fmt
from ..report import rotation_to_rpy_deg
from .batch import JobRecord
from .change import Change, change_between
from .manifest import Job, parse_date

AXES = ("tx", "ty", "tz", "rx", "ry", "rz")
PLOT_FILE = "fleet_extrinsics.png"


def _T(record: JobRecord) -> np.ndarray:
    return np.asarray(record.T_cam_lidar, float).reshape(4, 4)


def _cov(record: JobRecord) -> np.ndarray:
    return np.asarray(record.covariance, float).reshape(6, 6)


def reference_change(record: JobRecord, job: Job) -> Change | None:
    """The result's change against the job's reference (``None``: no reference, or an error)."""
    if job.reference is None or not record.ok:
        return None
    return change_between(_T(record), job.reference, _cov(record))


def fleet_rows(records: list[JobRecord], jobs: list[Job]) -> list[dict[str, Any]]:
    """The rows of ``fleet.csv``."""
    by_name = {j.name: j for j in jobs}
    rows = []
    for r in records:
        T = _T(r)
        finite = bool(np.all(np.isfinite(T)))
        rpy = rotation_to_rpy_deg(np.linalg.inv(T)[:3, :3]) if finite else np.full(3, math.nan)
        change = reference_change(r, by_name[r.name])
        row: dict[str, Any] = {"name": r.name, "manifest_row": r.row, "vehicle": r.vehicle or "", "date": r.date or "",
                               "dataset": r.dataset, "status": r.status, "message": r.message}
        row.update({f"t{a}_m": float(v) for a, v in zip("xyz", T[:3, 3])})
        row.update({f"{a}_deg": float(v) for a, v in zip(("roll", "pitch", "yaw"), rpy)})
        row.update({f"std_t{a}_m": v for a, v in zip("xyz", r.std_translation_m)})
        row.update({f"std_r{a}_deg": v for a, v in zip("xyz", r.std_rotation_deg)})
        row.update({"ref_change_deg": math.nan if change is None else change.rotation_deg,
                    "ref_change_m": math.nan if change is None else change.translation_m,
                    "ref_change_sigmas": math.nan if change is None else change.sigmas})
        row.update({"time_s": r.time_s, "resumed": int(r.resumed), "n_frames": r.n_frames, "out_dir": r.out_dir,
                    "T_cam_lidar_row_major": " ".join(f"{v:.9g}" for v in r.T_cam_lidar)})
        rows.append(row)
    return rows


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """``fleet.md``: the table and what its columns mean."""
    def cells(row: dict[str, Any]) -> list[str]:
        t = ", ".join(fmt(row[f"t{a}_m"], 3) for a in "xyz")
        rpy = ", ".join(fmt(row[f"{a}_deg"], 2) for a in ("roll", "pitch", "yaw"))
        st = ", ".join(fmt(100 * row[f"std_t{a}_m"], 1) for a in "xyz")
        sr = ", ".join(fmt(row[f"std_r{a}_deg"], 3) for a in "xyz")
        change = ("-" if not math.isfinite(row["ref_change_deg"]) else
                  f"{row['ref_change_deg']:.3f} deg / {100 * row['ref_change_m']:.1f} cm "
                  f"({fmt(row['ref_change_sigmas'], 1)} sigma)")
        message = str(row["message"]).replace("|", "/")
        message = message if len(message) <= 90 else message[:87] + "..."
        time_text = fmt(row["time_s"], 1) + (" (resumed)" if row["resumed"] else "")
        return [row["name"], row["vehicle"] or "-", row["date"] or "-", row["dataset"], f"**{row['status']}**",
                t, rpy, st, sr, change, time_text, message or "-"]

    n_ok = sum(r["status"] != "error" for r in rows)
    lines = [f"# Fleet calibration: {len(rows)} jobs, {n_ok} with a result", ""]
    lines += _md_table(("job", "vehicle", "date", "dataset", "status", "t [m] (x, y, z)", "roll, pitch, yaw [deg]",
                        "sigma t [cm]", "sigma rot [deg]", "change vs reference", "time [s]", "message"),
                       [cells(r) for r in rows])
    lines += ["", "t: translation of T_cam_lidar; roll/pitch/yaw: of T_lidar_cam (T_cam_lidar's sit near gimbal "
              "lock); sigmas: per axis of the covariance of xi = [rho, phi], left perturbation, camera frame; "
              "change vs reference: E_r / E_t of the result against the row's reference, and its Mahalanobis "
              "distance under the result's covariance; status error: the job raised (message), the others are "
              "the verdict of lsq-calib.", ""]
    return "\n".join(lines)


def write_fleet_outputs(records: list[JobRecord], jobs: list[Job], out: Path) -> list[Path]:
    """``fleet.csv``, ``fleet.md`` and, with vehicles and dates, the plot; returns the paths."""
    rows = fleet_rows(records, jobs)
    out = Path(out)
    _write_csv(out / "fleet.csv", rows)
    (out / "fleet.md").write_text(markdown_table(rows))
    paths = [out / "fleet.csv", out / "fleet.md"]
    plot = extrinsic_plot(records, jobs)
    if plot is not None:
        from ..viz import save_png

        paths.append(save_png(out / PLOT_FILE, plot))
    elif (out / PLOT_FILE).exists():
        (out / PLOT_FILE).unlink()  # an old plot would no longer match the table
    return paths


# ------------------------------------------------------------------------------ the plot
#: vehicle colours (RGB), cycled
COLOURS = ((31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207))


def plot_series(records: list[JobRecord], jobs: list[Job]) -> dict[str, list[tuple[float, np.ndarray, np.ndarray]]]:
    """Per vehicle, ``(time (days since the first job), xi (6,) in cm and deg, sigma (6,) in cm and
    deg)`` of each result relative to the vehicle's base (see the module docstring); an error job
    has NaN values. Only jobs with a vehicle and a date."""
    by_name = {j.name: j for j in jobs}
    dated = [(parse_date(r.date), r) for r in records if r.vehicle and r.date]
    if not dated:
        return {}
    t0 = min(d for d, _ in dated)
    series: dict[str, list[tuple[float, np.ndarray, np.ndarray]]] = {}
    for vehicle in dict.fromkeys(r.vehicle for _, r in sorted(dated, key=lambda x: x[0]) if r.vehicle):
        mine = sorted(((d, r) for d, r in dated if r.vehicle == vehicle), key=lambda x: x[0])
        refs = [by_name[r.name].reference for _, r in mine if by_name[r.name].reference is not None]
        results = [_T(r) for _, r in mine if r.ok]
        base = refs[0] if refs else results[0] if results else None
        points = []
        for d, r in mine:
            days = (d - t0).total_seconds() / 86400.0
            if base is None or not r.ok:
                points.append((days, np.full(6, math.nan), np.full(6, math.nan)))
                continue
            xi = change_between(_T(r), base, _cov(r)).xi_display
            scale = np.r_[100.0, 100.0, 100.0, 1.0, 1.0, 1.0]
            sigma = np.r_[r.std_translation_m, r.std_rotation_deg]
            points.append((days, xi * scale, sigma * scale))
        series[vehicle] = points
    return series


def extrinsic_plot(records: list[JobRecord], jobs: list[Job], width: int = 1200, height: int = 820
                   ) -> np.ndarray | None:
    """(height, width, 3) uint8 RGB picture of :func:`plot_series` (``None`` without vehicles and dates)."""
    import cv2

    from ..viz import put_text

    series = plot_series(records, jobs)
    if not series:
        return None
    dated = [parse_date(r.date) for r in records if r.vehicle and r.date]
    t0, t1 = min(dated), max(dated)
    span = max((t1 - t0).total_seconds() / 86400.0, 1e-9)
    img = np.full((height, width, 3), 255, np.uint8)
    put_text(img, "extrinsic per vehicle over time: xi = log(T_cam_lidar inv(T_base)), camera frame, 1-sigma bars "
          "(base: the vehicle's reference, else its first result)", (20, 22), 0.46)
    left, right, top, bottom = 70, width - 170, 45, height - 45
    cols, rows_n = 3, 2
    gap_x, gap_y = 60, 60
    pw = (right - left - (cols - 1) * gap_x) // cols
    ph = (bottom - top - (rows_n - 1) * gap_y) // rows_n
    names = ("rho_x [cm]", "rho_y [cm]", "rho_z [cm]", "phi_x [deg]", "phi_y [deg]", "phi_z [deg]")
    colour = {v: COLOURS[k % len(COLOURS)] for k, v in enumerate(series)}
    for axis in range(6):
        x0 = left + (axis % cols) * (pw + gap_x)
        y0 = top + (axis // cols) * (ph + gap_y) + 14
        x1, y1 = x0 + pw, y0 + ph - 14
        cv2.rectangle(img, (x0, y0), (x1, y1), (120, 120, 120), 1)
        put_text(img, names[axis], (x0, y0 - 6), 0.45)
        lo_hi = [v for pts in series.values() for _, xi, s in pts for v in (xi[axis] - s[axis], xi[axis] + s[axis])
                 if math.isfinite(v)]
        lo, hi = (min(lo_hi), max(lo_hi)) if lo_hi else (-1.0, 1.0)
        pad = max(0.1 * (hi - lo), 1e-3)
        lo, hi = lo - pad, hi + pad

        def px(days: float, value: float, x0: int = x0, x1: int = x1, y0: int = y0, y1: int = y1,
               lo: float = lo, hi: float = hi) -> tuple[int, int]:
            x = x0 + 20 + (x1 - x0 - 40) * (days / span if span > 1e-6 else 0.5)
            return int(round(x)), int(round(y1 - (value - lo) / (hi - lo) * (y1 - y0)))

        for value in (lo + pad, 0.0, hi - pad) if lo < 0 < hi else (lo + pad, hi - pad):
            y = px(0.0, value)[1]
            cv2.line(img, (x0, y), (x1, y), (225, 225, 225) if value else (170, 170, 170), 1)
            put_text(img, f"{value:.3g}", (x0 - 52, y + 4), 0.36)
        for vehicle, pts in series.items():
            c = colour[vehicle]
            drawn = [(px(d, xi[axis]), s[axis]) for d, xi, s in pts if math.isfinite(xi[axis])]
            if len(drawn) > 1:
                cv2.polylines(img, [np.array([p for p, _ in drawn], np.int32)], False, c, 1, cv2.LINE_AA)
            for d, xi, s in pts:
                if not math.isfinite(xi[axis]):
                    x, _ = px(d, lo)
                    cv2.drawMarker(img, (x, y1 - 6), (214, 39, 40), cv2.MARKER_TILTED_CROSS, 10, 2)
                    continue
                p = px(d, xi[axis])
                if math.isfinite(s[axis]):
                    ya, yb = px(d, xi[axis] - s[axis])[1], px(d, xi[axis] + s[axis])[1]
                    cv2.line(img, (p[0], ya), (p[0], yb), c, 1, cv2.LINE_AA)
                    cv2.line(img, (p[0] - 4, ya), (p[0] + 4, ya), c, 1)
                    cv2.line(img, (p[0] - 4, yb), (p[0] + 4, yb), c, 1)
                cv2.circle(img, p, 4, c, -1, cv2.LINE_AA)
        put_text(img, f"{t0:%Y-%m-%d}", (x0, y1 + 16), 0.36, (90, 90, 90))
        if span > 1e-6:
            put_text(img, f"{t1:%Y-%m-%d}", (x1 - 75, y1 + 16), 0.36, (90, 90, 90))
    for k, vehicle in enumerate(series):
        y = top + 20 + 20 * k
        cv2.circle(img, (right + 25, y - 4), 5, colour[vehicle], -1, cv2.LINE_AA)
        put_text(img, vehicle[:18], (right + 36, y), 0.42)
    y = top + 20 + 20 * len(series)
    cv2.drawMarker(img, (right + 25, y - 4), (214, 39, 40), cv2.MARKER_TILTED_CROSS, 10, 2)
    put_text(img, "job error", (right + 36, y), 0.42)
    return img
