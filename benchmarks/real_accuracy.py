"""Accuracy on a real wheeled robot: every system of the accuracy benchmark on MoRPINet.

One command converts, imports, trains, exports and scores:

1. Each unit's vertical gyro bias is calibrated on the runs b-g (``benchmarks.morpinet``).
2. Every trajectory and unit of the splits is imported as ``neurit-import --format morpinet
   --gyro-bias`` does, into ``WORK/dataset/<split>/<trajectory>_<unit>`` (reused while the
   calibrations and the importer's code are unchanged): train h-n units 1-3, val o units 1-3,
   test-seen h-o unit 4 (known routes, an IMU never trained on), test-unseen r units 1-4
   (a route never seen, never tuned on). Unit 5 is never read.
3. ``neurit-bench accuracy`` on that dataset: every learned system trained for the same CPU
   budget and exported to a bundle, every system scored through the daemon's pipeline, with
   standing still, the true speed along the imported heading and NeurIT's speed along the
   true course and along the imported heading as references. MoRPINet has no magnetometer, so NeurIT runs without one.

    python -m benchmarks.real_accuracy --morpinet PATH [--budget-min 8] [--out benchmarks/results/real_accuracy]
                                       [--bundles models/default-6axis]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import shutil
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from benchmarks import accuracy
from benchmarks.morpinet import SPLITS, UNITS, calibrate, imu_file, syncdata
from benchmarks.report import RESULTS_DIR
from firmware_io.recording import write_recording
from dataset_import.importers import import_recording
from firmware_io.logs import setup_logging

log = logging.getLogger("real-accuracy")

ROOT = Path(__file__).resolve().parents[1]
IMPORTER_PACKAGES = ("firmware_io", "sim")


def importer_fingerprint() -> str:
    digest = hashlib.sha256()
    accuracy.files_digest(ROOT, [p for pkg in IMPORTER_PACKAGES for p in (ROOT / pkg).rglob("*.py")], digest)
    return digest.hexdigest()


def sequences() -> list[tuple[str, str, str]]:
    """(split, trajectory, unit) for every sequence of every split."""
    return [(split, trajectory, unit) for split, (trajectories, units) in SPLITS.items() for trajectory in trajectories for unit in units]


def import_one(data: Path, out: Path, trajectory: str, unit: str, bias_radps: list[float]) -> str:
    recording = import_recording("morpinet", imu_file(data, trajectory, unit), gyro_bias_radps=np.asarray(bias_radps))
    write_recording(out, recording)
    return out.name


def convert(data: Path, dataset: Path, jobs: int) -> dict:
    """The dataset of the splits, imported unless one from the same calibrations and code is there."""
    calibrations = {unit: calibrate(data, unit) for unit in UNITS}
    for unit, cal in calibrations.items():
        log.info("unit %s: vertical gyro bias %+.3f deg/s (runs %s)", unit, cal["vertical_dps"], cal["runs_dps"])
    meta = {"source": f"MoRPINet {data}", "splits": {s: {"trajectories": t, "units": u} for s, (t, u) in SPLITS.items()},
            "calibrations": calibrations, "importer": importer_fingerprint()}
    meta_path = dataset / "dataset.json"
    if meta_path.exists() and json.loads(meta_path.read_text()) == meta:
        log.info("reusing %s (same calibrations and importer)", dataset)
        return meta
    if dataset.exists():
        shutil.rmtree(dataset)
    todo = sequences()
    log.info("importing %d sequences into %s", len(todo), dataset)
    with ProcessPoolExecutor(jobs) as pool:
        futures = [pool.submit(import_one, data, dataset / split / f"{trajectory}_{unit}", trajectory, unit,
                               calibrations[unit]["bias_radps"]) for split, trajectory, unit in todo]
        for future in futures:
            log.info("imported %s", future.result())
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")  # last: a half-imported dataset is never reused
    return meta


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.real_accuracy", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--morpinet", type=Path, required=True, help="a MoRPINet checkout (or its dataset/syncdata)")
    parser.add_argument("--work", type=Path, default=ROOT / ".cache" / "morpinet",
                        help="the imported dataset and the trained systems (default .cache/morpinet)")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "real_accuracy", help="results directory")
    parser.add_argument("--systems", nargs="+", metavar="NAME", help="default: every system that needs no magnetometer")
    parser.add_argument("--budget-min", type=float, default=8.0, help="CPU-minutes of training per learned system")
    parser.add_argument("--jobs", type=int, default=2, help="imports and trainings at a time, one core each")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bundles", type=Path, nargs="*", default=[],
                        help="existing bundles to score beside the systems (models/default-6axis, say)")
    args = parser.parse_args(argv)
    setup_logging()
    logging.getLogger("dataset_import.importers").setLevel(logging.WARNING)
    if args.budget_min <= 0 or args.jobs < 1:
        parser.error("--budget-min must be positive and --jobs at least 1")
    data = syncdata(args.morpinet)
    dataset = args.work / "dataset"
    convert(data, dataset, args.jobs)
    bench = argparse.Namespace(data=dataset, out=args.out, systems=args.systems, budget_min=args.budget_min, jobs=args.jobs,
                               seed=args.seed, bundles=args.bundles, cache=args.work / "systems")
    try:
        accuracy.run(bench, program="python -m benchmarks.real_accuracy")
    except (accuracy.BenchmarkError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
