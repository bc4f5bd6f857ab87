"""Per-window cost of the daemon's model step, and its memory, on this machine's CPU.

Times ``VelocityModel.step`` (the daemon's session: 1 or 2 intra-op threads, sequential,
full graph optimisation, no spinning) against a baseline measured in the same run: an
onnxruntime session with its defaults (a thread per core, spinning allowed). Each case
streams the same windows with the state fed back, after a warm-up, and reports the CPU
time it spends per step besides the wall time, because spinning threads buy latency
with cycles the rest of the daemon (and the battery) would use. Also times the
streaming preprocessing of a window, and reports the process's peak resident memory.
A window is 1 s of data, so a step must finish well inside 1000 ms; the goal on a 2-core
board is p99 under 50 ms.
"""
from __future__ import annotations

import argparse
import logging
import resource
import time

import numpy as np
import onnxruntime as ort

from benchmarks.report import write_result
from edge.bundle import load_bundle
from edge.features import FeatureStream
from edge.runtime import VelocityModel
from firmware_io.schema import empty_samples

log = logging.getLogger(__name__)


def percentiles_ms(times_s: list[float]) -> dict[str, float]:
    ms = np.asarray(times_s) * 1000.0
    p50, p90, p99 = np.percentile(ms, [50, 90, 99])
    return {"p50": round(float(p50), 3), "p90": round(float(p90), 3), "p99": round(float(p99), 3),
            "mean": round(float(ms.mean()), 3), "max": round(float(ms.max()), 3)}


def time_steps(step, windows: np.ndarray, warmup: int) -> tuple[list[float], float]:
    """Wall time of each step, and the process's CPU time per step (all threads, spinning included)."""
    for window in windows[:warmup]:
        step(window)
    times = []
    cpu_start = time.process_time()
    for window in windows[warmup:]:
        start = time.perf_counter()
        step(window)
        times.append(time.perf_counter() - start)
    return times, (time.process_time() - cpu_start) / len(times)


def summarise(step, windows: np.ndarray, warmup: int) -> dict[str, float]:
    times, cpu_s = time_steps(step, windows, warmup)
    return percentiles_ms(times) | {"cpu_ms_per_step": round(cpu_s * 1000.0, 3)}


def synthetic_samples(n: int, rate_hz: float, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    samples = empty_samples(n)
    samples["t_s"] = np.arange(n) / rate_hz
    samples["acc_mps2"] = rng.normal([0, 0, 9.81], 0.3, (n, 3))
    samples["gyro_radps"] = rng.normal(0, 0.2, (n, 3))
    samples["mag_uT"] = rng.normal([20, 0, -40], 2, (n, 3))
    samples["quat_wxyz"] = [1, 0, 0, 0]
    return samples


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--bundle", default="models/default")
    parser.add_argument("--windows", type=int, default=300, help="timed windows per case")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-write", action="store_true", help="print only; leave benchmarks/results alone")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    bundle = load_bundle(args.bundle)
    L, C = bundle.window, bundle.features.num_channels
    windows = np.random.default_rng(args.seed).normal(0, 1, (args.warmup + args.windows, L, C)).astype(np.float32)

    cases = {}
    for threads in (1, 2):
        model = VelocityModel(bundle, threads=threads)
        cases[f"daemon_session_{threads}_thread{'s' if threads > 1 else ''}"] = summarise(model.step, windows, args.warmup)
    baseline = VelocityModel(bundle, options=ort.SessionOptions())  # onnxruntime's own defaults
    cases["baseline_onnxruntime_defaults"] = summarise(baseline.step, windows, args.warmup)

    samples = synthetic_samples(L * (args.warmup + args.windows), bundle.rate_hz, args.seed)
    stream = FeatureStream(bundle.features)
    chunks = samples.reshape(-1, L)
    preprocess = summarise(stream.push, chunks, args.warmup)

    window_ms = 1000.0 * L / bundle.rate_hz
    result = {
        "bundle": str(bundle.path),
        "model_sha256": bundle.manifest["model"]["sha256"],
        "model_config": bundle.manifest["model_config"],
        "parameters": bundle.manifest["parameters"],
        "window_samples": L,
        "window_ms": window_ms,
        "onnxruntime": ort.__version__,
        "timed_windows": args.windows,
        "step_ms": cases,
        "preprocess_ms_per_window": preprocess,
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1),
        "goal": "daemon session p99 < 50 ms per 1000 ms window on 2 cores",
    }
    for name, stats in cases.items():
        log.info("%-34s p50 %7.2f ms  p99 %7.2f ms  CPU %6.2f ms/step  (p50 %.1f%% of the window period)", name, stats["p50"],
                 stats["p99"], stats["cpu_ms_per_step"], 100 * stats["p50"] / window_ms)
    log.info("%-34s p50 %7.2f ms  p99 %7.2f ms", "preprocessing per window", preprocess["p50"], preprocess["p99"])
    log.info("peak RSS %.0f MB", result["peak_rss_mb"])
    if not args.no_write:
        log.info("wrote %s", write_result("step_latency", result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
