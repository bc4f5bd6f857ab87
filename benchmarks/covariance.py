"""How well a bundle's shipped covariance covers the ground truth on held-out recordings.

Every sequence of each split is tracked through the daemon's pipeline and scored with the
bundle's covariance as shipped (no refit): the share of ground-truth positions inside the
1-sigma and 2-sigma regions (goal 68 % and 95 %, within 5 points each; issue 13), pooled
over the split's samples, as the manifest reports it. A sequence's errors are one random
walk, so its samples are far from independent and one sequence's share may be anywhere
from 30 to 100 %: the result also gives the spread of the per-sequence shares and the
standard error of their mean, which says how far a split's figure can be trusted.

    python -m benchmarks.covariance --bundle models/default --data data/caltest2
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

import numpy as np

from benchmarks.report import write_result
from edge.inference.bundle import load_bundle
from edge.offline.evaluation import evaluate_recording
from edge.inference.runtime import VelocityModel
from edge.tracking.uncertainty import calibration
from export.covariance import sequence_errors
from firmware_io.recording import list_sequences, read_recording
from firmware_io.logs import setup_logging

log = logging.getLogger(__name__)

GOAL_POINTS = 5.0


def split_calibration(model: VelocityModel, sequences: list[Path]) -> dict:
    """Pooled calibration of one split, and the per-sequence position shares' spread."""
    errors = []
    for path in sequences:
        errors.append(sequence_errors(evaluate_recording(model, read_recording(path), path.name)))
    pooled = calibration(model.bundle.covariance, errors)
    per_sequence = {k: np.array([calibration(model.bundle.covariance, [e])["position"][k] for e in errors])
                    for k in ("within_1_sigma", "within_2_sigma")}
    spread = {k: {"min": round(float(v.min()), 3), "max": round(float(v.max()), 3),
                  "standard_error_of_mean": round(float(v.std(ddof=1) / np.sqrt(len(v))), 3) if len(v) > 1 else None}
              for k, v in per_sequence.items()}
    goal = pooled["goal"]
    met = all(abs(pooled["position"][k] - goal[k]) * 100 <= GOAL_POINTS for k in goal)
    return pooled | {"sequences": len(sequences), "per_sequence_position": spread, "goal_met": met}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("models/default"))
    parser.add_argument("--data", type=Path, required=True, help="a dataset directory with the splits to score")
    parser.add_argument("--splits", nargs="+", default=["test-seen", "test-unseen"])
    parser.add_argument("--no-write", action="store_true", help="print only; leave benchmarks/results alone")
    args = parser.parse_args(argv)
    setup_logging()
    bundle = load_bundle(args.bundle)
    if bundle.covariance is None:
        log.error("%s ships no covariance model: rescore it on a dataset first (neurit-export --rescore)", args.bundle)
        return 2
    model = VelocityModel(bundle)
    splits = {}
    for split in args.splits:
        sequences = list_sequences(args.data, split)
        if not sequences:
            log.error("%s has no %s recordings", args.data, split)
            return 2
        result = splits[split] = split_calibration(model, sequences)
        position, spread = result["position"], result["per_sequence_position"]
        log.info("%-12s %2d sequences: position within 1 sigma %.1f %% (per sequence %.0f-%.0f, SE %.1f), "
                 "within 2 sigma %.1f %% (SE %.1f); goal 68 / 95 within 5 points: %s; heading %.0f / %.0f %%",
                 split, len(sequences), 100 * position["within_1_sigma"], 100 * spread["within_1_sigma"]["min"],
                 100 * spread["within_1_sigma"]["max"], 100 * spread["within_1_sigma"]["standard_error_of_mean"],
                 100 * position["within_2_sigma"], 100 * spread["within_2_sigma"]["standard_error_of_mean"],
                 "met" if result["goal_met"] else "NOT met", 100 * result["heading"]["within_1_sigma"],
                 100 * result["heading"]["within_2_sigma"])
    result = {"bundle": str(args.bundle), "data": str(args.data), "covariance_fitted_on": bundle.manifest["covariance"].get("fitted_on"),
              "splits": splits}
    if not args.no_write:
        log.info("wrote %s", write_result("covariance", result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
