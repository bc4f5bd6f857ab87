"""Benchmark results: every result stamped with its command, machine and date."""
from __future__ import annotations

import datetime as dt
import json
import os
import platform
import shlex
import sys
from pathlib import Path

from edge.service.process import cpu_name

RESULTS_DIR = Path(__file__).resolve().parent / "results"


def machine() -> dict:
    return {
        "cpu": cpu_name(),
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def stamp(name: str, program: str) -> dict:
    """What every result starts with: the benchmark, the command that made it, the date, the machine."""
    return {
        "benchmark": name,
        "command": " ".join([program, *(shlex.quote(a) for a in sys.argv[1:])]),
        "date": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": machine(),
    }


def write_result(name: str, result: dict, variant: str = "") -> Path:
    """``results/<name>.json``, or ``results/<name>-<variant>.json`` for one of a benchmark's settings."""
    record = stamp(name, " ".join([Path(sys.executable).name, "-m", f"benchmarks.{name}"])) | result
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    path = RESULTS_DIR / (f"{name}-{variant}.json" if variant else f"{name}.json")
    path.write_text(json.dumps(record, indent=2) + "\n")
    return path
