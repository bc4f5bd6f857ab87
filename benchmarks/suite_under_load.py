"""The test suite beside CPU hogs: does it pass on a busy machine, and how long does it take?

Each run starts ``--hogs`` copies of ``yes > /dev/null`` (bounded by ``timeout`` so that none
outlives a crashed benchmark, and stopped by PID when the run ends), runs the suite's command
and records its outcome, its wall time and the load average seen meanwhile. ``--hogs 0``
times the suite on a quiet machine. Exits 1 when any run did not pass.

    python -m benchmarks.suite_under_load --runs 3 --hogs 2              # the full suite
    python -m benchmarks.suite_under_load --runs 1 --hogs 0 --fast       # the fast subset, quiet
"""
from __future__ import annotations

import argparse
import logging
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

from benchmarks.report import write_result
from firmware_io.logs import setup_logging

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parents[1]
# pytest's last line: "301 passed, 3 skipped, 58 warnings in 533.70s (0:08:53)"
SUMMARY = re.compile(r"^=*\s*(?P<counts>\d+ \w+.*) in (?P<seconds>[0-9.]+)s")


def start_hogs(count: int, limit_s: float) -> list[subprocess.Popen]:
    return [subprocess.Popen(["timeout", f"{limit_s:.0f}", "yes"], stdout=subprocess.DEVNULL) for _ in range(count)]


def stop_hogs(hogs: list[subprocess.Popen]) -> None:
    for hog in hogs:
        if hog.poll() is None:
            hog.terminate()
    for hog in hogs:
        hog.wait(10)


class LoadSampler:
    """The 1-minute load average every ``period_s`` on a thread, while a run lasts."""

    def __init__(self, period_s: float = 5.0) -> None:
        self.period_s = period_s
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.samples.append(os.getloadavg()[0])

    def __enter__(self) -> "LoadSampler":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def commit() -> str:
    """The commit the suite ran at, "+changes" when the tree differed from it."""
    head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True).stdout.strip()
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO, capture_output=True, text=True).stdout
    return head + ("+changes" if dirty.strip() else "")


def parse_counts(text: str) -> dict[str, int]:
    """pytest's closing counts, {"passed": 301, "skipped": 3, ...}; {} when it printed none."""
    for line in reversed(text.splitlines()):
        match = SUMMARY.match(line.strip())
        if match:
            return {word: int(n) for n, word in re.findall(r"(\d+) (\w+)", match.group("counts"))}
    return {}


def one_run(command: list[str], hogs: int, limit_s: float, log_path: Path) -> dict:
    hog_processes = start_hogs(hogs, limit_s)
    try:
        with LoadSampler() as load, open(log_path, "w") as out:
            started = time.monotonic()
            done = subprocess.run(command, cwd=REPO, stdout=out, stderr=subprocess.STDOUT, timeout=limit_s)
            wall_s = time.monotonic() - started
    finally:
        stop_hogs(hog_processes)
    text = log_path.read_text()
    counts = parse_counts(text)
    failed = [line.split(" ", 1)[1].split(" - ")[0] for line in text.splitlines() if line.startswith(("FAILED ", "ERROR "))]
    return {
        "exit_code": done.returncode,
        "passed": done.returncode == 0,
        "wall_s": round(wall_s, 1),
        "counts": counts,
        "failed": failed,
        "load_1min_mean": round(sum(load.samples) / len(load.samples), 2) if load.samples else None,
        "load_1min_max": round(max(load.samples), 2) if load.samples else None,
        "log": str(log_path),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.suite_under_load", description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=3, help="consecutive runs of the suite (default 3)")
    parser.add_argument("--hogs", type=int, default=2, help="`yes > /dev/null` processes beside each run (default 2; 0: quiet)")
    parser.add_argument("--fast", action="store_true", help="run `make test-fast` (the subset without slow and e2e tests)")
    parser.add_argument("--command", default=None, help="the suite's command instead (default `make test`)")
    parser.add_argument("--limit-s", type=float, default=3600.0, help="the most one run and its hogs may last (default 3600)")
    parser.add_argument("--logs", type=Path, default=Path("out/suite-under-load"), help="where each run's output goes")
    parser.add_argument("--no-write", action="store_true", help="print the result, do not write benchmarks/results/")
    args = parser.parse_args(argv)
    setup_logging()
    if args.runs < 1 or args.hogs < 0:
        parser.error("--runs must be at least 1 and --hogs at least 0")
    command = args.command.split() if args.command else ["make", "--no-print-directory", "test-fast" if args.fast else "test"]
    args.logs.mkdir(parents=True, exist_ok=True)
    runs = []
    for k in range(args.runs):
        log.info("run %d of %d: %s beside %d hogs", k + 1, args.runs, " ".join(command), args.hogs)
        result = one_run(command, args.hogs, args.limit_s, args.logs / f"run-{k + 1}.log")
        log.info("  %s in %.0f s, %s, load %s (max %s)%s", "passed" if result["passed"] else "FAILED", result["wall_s"],
                 result["counts"], result["load_1min_mean"], result["load_1min_max"],
                 "".join(f"\n    {name}" for name in result["failed"]))
        runs.append(result)
    summary = {"suite": " ".join(command), "commit": commit(), "hogs": args.hogs, "runs": runs,
               "all_passed": all(r["passed"] for r in runs), "wall_s_max": max(r["wall_s"] for r in runs)}
    if not args.no_write:
        variant = f"{'fast' if args.fast else 'full'}-{args.hogs}hogs"
        log.info("wrote %s", write_result("suite_under_load", summary, variant))
    return 0 if summary["all_passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
