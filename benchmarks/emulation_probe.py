"""One fixed workload and the model's velocities, run alike on this machine and on a board
(the board in a box, ``benchmarks.board_in_a_box``): the ratio of their CPU times is the
emulation factor that goes beside every figure from the box, and the velocities are the
parity check (the same windows stepped by the bundle in the runtime, state carried).

It needs only numpy and the edge runtime, so it runs from a release's venv as a script:

    python emulation_probe.py --bundle BUNDLE --windows windows.npy --out DIR

and writes ``DIR/probe.json`` (CPU seconds of each workload, versions) and
``DIR/velocities.npy`` (W, L, 2).
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from edge.inference.bundle import load_bundle
from edge.inference.runtime import VelocityModel

REPEATS = 3


def cpu_seconds(work) -> float:
    """The least CPU time of ``REPEATS`` runs of ``work()`` (CPU, not wall: the host is shared)."""
    best = float("inf")
    for _ in range(REPEATS):
        started = time.process_time()
        work()
        best = min(best, time.process_time() - started)
    return best


def python_work() -> int:
    """Interpreter work of a daemon's kind: small dicts, integer arithmetic, a list."""
    total = 0
    for i in range(200_000):
        record = {"seq": i, "value": i * 7 % 13}
        total += record["value"] + len(str(i))
    return total


def numpy_work() -> float:
    """Small float32 matrix products and element-wise maths, a model window's sizes."""
    a = np.linspace(-1.0, 1.0, 200 * 128, dtype=np.float32).reshape(200, 128)
    b = np.linspace(1.0, -1.0, 128 * 512, dtype=np.float32).reshape(128, 512)
    total = 0.0
    for _ in range(20):
        total += float(np.tanh(a @ b).sum())
    return total


def model_velocities(bundle_dir: Path, windows: np.ndarray) -> tuple[np.ndarray, list[float]]:
    """The bundle's velocities over ``windows`` from the zero state, and each step's CPU seconds."""
    model = VelocityModel(load_bundle(bundle_dir))
    velocities, cpu = [], []
    for window in windows:
        started = time.process_time()
        velocities.append(model.step(window))
        cpu.append(time.process_time() - started)
    return np.stack(velocities), cpu


def probe(bundle_dir: Path, windows: np.ndarray) -> tuple[dict, np.ndarray]:
    import onnxruntime

    velocities, step_cpu = model_velocities(bundle_dir, windows)
    result = {"machine": platform.machine(), "python": platform.python_version(), "numpy": np.__version__,
              "onnxruntime": onnxruntime.__version__, "python_cpu_s": cpu_seconds(python_work),
              "numpy_cpu_s": cpu_seconds(numpy_work), "windows": len(windows),
              # the first step builds the session's caches: the rest are the steady state
              "model_cpu_ms_per_window": float(np.median(step_cpu[1:] if len(step_cpu) > 1 else step_cpu) * 1000.0)}
    return result, velocities


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, required=True, help="the model bundle to step")
    parser.add_argument("--windows", type=Path, required=True, help="normalised windows (W, L, C), .npy")
    parser.add_argument("--out", type=Path, required=True, help="where probe.json and velocities.npy go")
    args = parser.parse_args(argv)
    result, velocities = probe(args.bundle, np.load(args.windows))
    args.out.mkdir(parents=True, exist_ok=True)
    np.save(args.out / "velocities.npy", velocities)
    (args.out / "probe.json").write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
