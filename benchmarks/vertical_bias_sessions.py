"""Where MoRPINet's vertical gyro biases move: per run, per segment, and unit against unit.

Each unit's vertical gyro bias against the RTK course
(``dataset_import.groundtruth.vertical_gyro_bias``) on every run b-r, over the whole run and
over consecutive segments of about 80 s. The four units ride one car, so they all turn at
the same rate: the difference of two units' biases needs no reference at all. A move that
every unit shows at once is in the course or the drive (the reference); one that a unit
shows against the others is that unit's own.

    python -m benchmarks.vertical_bias_sessions --morpinet PATH
"""
from __future__ import annotations

import logging
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from benchmarks.morpinet import CALIBRATION_RUNS, TRAJECTORIES, UNITS, imu_file, study_data
from benchmarks.report import write_result
from dataset_import.groundtruth import to_enu, vertical_gyro_bias
from dataset_import.importers import read_morpinet
from firmware_io.logs import setup_logging

log = logging.getLogger(__name__)

SEGMENT_S = 80.0


def biases_dps(data: Path, run: str, unit: str) -> dict:
    """The vertical bias over the whole run and over each segment, deg/s."""
    raw = read_morpinet(imu_file(data, run, unit))
    gt = to_enu(raw.gt_pos_m, "ned")
    duration = float(raw.t_s[-1] - raw.t_s[0])
    edges = np.linspace(raw.t_s[0], raw.t_s[-1] + 1e-9, max(1, round(duration / SEGMENT_S)) + 1)

    def bias(start: float, end: float) -> float:
        imu, fixes = (raw.t_s >= start) & (raw.t_s < end), (raw.gt_t_s >= start) & (raw.gt_t_s < end)
        fit = vertical_gyro_bias(raw.t_s[imu], raw.gyro_radps[imu], raw.acc_mps2[imu], raw.gt_t_s[fixes], gt[fixes])
        return round(float(np.rad2deg(fit.rate_radps)), 4)

    return {"run": run, "unit": unit, "duration_s": round(duration, 1), "whole_dps": bias(edges[0], edges[-1]),
            "segments_dps": [bias(a, b) for a, b in zip(edges[:-1], edges[1:])]}


def summary(rows: list[dict]) -> dict:
    """Per run: the units' whole-run biases, their move from the calibration (the median over
    b-g), and each unit's bias less the median of the others (the reference cancels)."""
    whole = {(r["run"], r["unit"]): r["whole_dps"] for r in rows}
    calibration = {u: float(np.median([whole[(run, u)] for run in CALIBRATION_RUNS])) for u in UNITS}
    out = {}
    for run in CALIBRATION_RUNS + TRAJECTORIES:
        values = {u: whole[(run, u)] for u in UNITS}
        moved = {u: values[u] - calibration[u] for u in UNITS}
        out[run] = {"bias_dps": values,
                    "moved_from_calibration_dps": {u: round(m, 3) for u, m in moved.items()},
                    "moved_against_other_units_dps": {u: round(moved[u] - float(np.median([moved[v] for v in UNITS if v != u])), 3)
                                                      for u in UNITS}}
    return out


def main(argv: list[str] | None = None) -> int:
    data, jobs = study_data("benchmarks.vertical_bias_sessions", __doc__, argv)
    setup_logging()
    runs = [(data, run, unit) for run in CALIBRATION_RUNS + TRAJECTORIES for unit in UNITS]
    with ProcessPoolExecutor(jobs) as pool:
        rows = list(pool.map(biases_dps, *zip(*runs)))
    result = {"segment_s": SEGMENT_S, "runs": rows, "summary": summary(rows)}
    for run, s in result["summary"].items():
        log.info("%s moved from calibration %s, against the other units %s", run,
                 s["moved_from_calibration_dps"], s["moved_against_other_units_dps"])
    log.info("wrote %s", write_result("vertical_bias_sessions", result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
