"""Accuracy of a bundle on a dataset's test splits, against IMU-only baselines, in one run.

Every method is scored by the same metrics (``edge.metrics``: ATE, RTE over 60 s, PDE,
AYE) on the same sequences and times, ground truth relative to the first sample:

- ``tfbrt``: the bundle through the daemon's pipeline (``edge.replay``), from the
  samples as the wire carries them.
- ``strapdown``: the classical IMU-only answer: specific force rotated into the navigation
  frame by the device quaternion, gravity removed, integrated twice from rest.
- ``stationary``: the robot never moves; the floor any method must beat.

The paper's learned baselines (RoNIN-ResNet, UniTS, ...) are not retrained here; their
published numbers on the paper's own robot data are recorded beside ours for scale only,
since this is simulated data.
"""
from __future__ import annotations

import argparse
import logging

import numpy as np

from benchmarks.report import write_result
from edge.bundle import load_bundle
from edge.metrics import trajectory_metrics
from edge.replay import evaluate, groundtruth_at
from edge.runtime import VelocityModel
from firmware_io.recording import Recording, list_sequences, read_recording
from firmware_io.rotations import quat_rotate

log = logging.getLogger(__name__)

STANDARD_GRAVITY_MPS2 = 9.80665
METRICS = ("ate_m", "rte_m", "pde", "aye_deg")
PAPER_ANCHORS = {"source": "NeurIT paper, robot dataset, ATE m (seen / unseen)",
                 "best_baseline_UniTS": [2.712, 2.904], "NeurIT": [1.010, 1.140]}


def strapdown_positions(recording: Recording) -> np.ndarray:
    """(N, 2) positions from double integration of navigation-frame acceleration, from rest."""
    acc_nav = quat_rotate(recording.quat_wxyz, recording.acc_mps2) - np.array([0.0, 0.0, STANDARD_GRAVITY_MPS2])
    dt = np.diff(recording.t_s, prepend=recording.t_s[0])[:, None]
    vel = np.cumsum(acc_nav[:, :2] * dt, axis=0)
    return np.cumsum(vel * dt, axis=0)


def score_sequence(model: VelocityModel, recording: Recording) -> dict[str, dict[str, float]]:
    traj, tfbrt = evaluate(model, recording)
    # Baselines are scored at the tracker's sample times, so every method sees the same span.
    gt = groundtruth_at(recording, traj.t_s)
    rate = model.bundle.rate_hz
    full = strapdown_positions(recording)
    strapdown = np.column_stack([np.interp(traj.t_s, recording.t_s, full[:, i]) for i in range(2)])
    return {
        "tfbrt": tfbrt,
        "strapdown": trajectory_metrics(traj.t_s, strapdown - strapdown[0], gt - gt[0], rate),
        "stationary": trajectory_metrics(traj.t_s, np.zeros_like(gt), gt - gt[0], rate),
    }


def mean_metrics(per_sequence: list[dict[str, float]]) -> dict[str, float]:
    return {k: round(float(np.mean([m[k] for m in per_sequence])), 4) for k in METRICS}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", default="models/default")
    parser.add_argument("--data", default="data/bench", help="dataset root with test-seen/ and test-unseen/")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    model = VelocityModel(load_bundle(args.bundle))
    splits = {}
    for split in ("test-seen", "test-unseen"):
        sequences = list_sequences(args.data, split)
        if not sequences:
            raise SystemExit(f"{args.data}/{split} holds no sequences: generate them with neurit-sim generate --preset bench")
        scores = {seq.name: score_sequence(model, read_recording(seq)) for seq in sequences}
        methods = next(iter(scores.values())).keys()
        splits[split] = {
            "sequences": len(scores),
            "mean": {m: mean_metrics([s[m] for s in scores.values()]) for m in methods},
            "per_sequence": {name: {m: {k: round(v[k], 4) for k in METRICS} for m, v in s.items()} for name, s in scores.items()},
        }
        for method, mean in splits[split]["mean"].items():
            log.info("%-12s %-11s ATE %7.2f m  RTE %7.2f m  PDE %.4f  AYE %6.1f deg", split, method, mean["ate_m"], mean["rte_m"],
                     mean["pde"], mean["aye_deg"])
    result = {
        "bundle": str(model.bundle.path),
        "model_sha256": model.bundle.manifest["model"]["sha256"],
        "data": args.data,
        "training_data": model.bundle.manifest["training"]["data"],
        "splits": splits,
        "paper_anchors": PAPER_ANCHORS,
    }
    if not args.no_write:
        log.info("wrote %s", write_result("accuracy", result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
