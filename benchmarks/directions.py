"""Bundles scored with every ``pipeline.direction``: the network's velocity as it is
("model"), its speed along the body's heading ("heading"), and the fused filter that weighs
the two by their covariances ("fused", ``edge.tracking.fusion``).

Each bundle runs the daemon's pipeline over every validation and test sequence once per
direction (``edge.offline.evaluation``, ground truth anchored at the start; validation is
where a direction may be chosen, the tests where it is scored); the mean and per-sequence
ATE go to ``benchmarks/results/directions.json``.

    python -m benchmarks.directions --data DIR --bundles B [B ...] [--jobs 2]
"""
from __future__ import annotations

import argparse
import logging
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

from benchmarks.accuracy import TEST_SPLITS
from benchmarks.report import write_result
from edge.inference.bundle import load_bundle
from edge.offline.evaluation import evaluate_dataset
from edge.inference.runtime import VelocityModel
from edge.tracking.trajectory import DIRECTIONS
from firmware_io.recording import read_split
from firmware_io.logs import setup_logging

log = logging.getLogger(__name__)

SPLITS = ("val", *TEST_SPLITS)


def bundle_name(path: Path) -> str:
    """A bundle's directory name, or its parent's for the accuracy benchmark's ``<system>-<key>/bundle``."""
    return path.parent.name.rsplit("-", 1)[0] if path.name == "bundle" else path.name


def score(bundle: Path, data: Path) -> dict:
    loaded = load_bundle(bundle)
    model = VelocityModel(loaded, threads=1)
    out = {}
    for split in SPLITS:
        recordings = read_split(data, split)
        for direction in DIRECTIONS:
            result = evaluate_dataset(model, recordings, direction=direction, covariance=loaded.covariance)
            out.setdefault(split, {})[direction] = {"mean_ate_m": result.mean["ate_m"],
                                                    "ate_m": {r.name: r.metrics["ate_m"] for r in result.sequences}}
    return {"bundle": str(bundle), "splits": out}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.directions", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="dataset root with test-seen/ and test-unseen/")
    parser.add_argument("--bundles", type=Path, nargs="+", required=True)
    parser.add_argument("--jobs", type=int, default=2)
    args = parser.parse_args(argv)
    setup_logging()
    with ProcessPoolExecutor(args.jobs) as pool:
        results = dict(zip((bundle_name(b) for b in args.bundles), pool.map(score, args.bundles, [args.data] * len(args.bundles))))
    for name, result in results.items():
        log.info("%-16s %s", name, "  ".join(f"{split} ATE " + " / ".join(f"{d} {s[d]['mean_ate_m']:.1f}" for d in DIRECTIONS) + " m"
                                            for split, s in result["splits"].items()))
    log.info("wrote %s", write_result("directions", {"data": str(args.data), "bundles": results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
