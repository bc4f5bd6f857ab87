"""``neurit-bench``: the benchmarks a robot builder runs on their own data and machine.

    neurit-bench accuracy --data DIR --out RESULTS_DIR [--systems ...] [--budget-min N]
    neurit-bench latency [--checkpoint RUN/best.pt] [--data DIR] [--windows N]

(``latency`` is ``python -m benchmarks.step_latency``; ``python -m benchmarks.decode_throughput``
measures the serial decoder, ``neurit-edge profile`` a bundle on a board.)
"""
from __future__ import annotations

import argparse
import logging
import sys

from benchmarks import accuracy, step_latency
from firmware_io.logs import setup_logging


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="neurit-bench", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    accuracy.add_arguments(sub.add_parser("accuracy", help="NeurIT against the paper's baselines, trained and scored here",
                                          description=accuracy.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter))
    step_latency.add_arguments(sub.add_parser("latency", help="the model step: PyTorch eager, onnxruntime fp32 and int8, the floor",
                                              description=step_latency.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter))
    args = parser.parse_args(argv)
    setup_logging()
    if args.command == "latency":
        return step_latency.run(args)
    if args.budget_min <= 0 or args.jobs < 1:
        parser.error("--budget-min must be positive and --jobs at least 1")
    try:
        accuracy.run(args)
    except (accuracy.BenchmarkError, ValueError) as exc:
        logging.getLogger("neurit-bench").error("%s", exc)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
