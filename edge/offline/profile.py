"""``neurit-edge profile``: what a window costs on this board, the model and the pipeline around it.

    neurit-edge profile --bundle B [--mode cpu|gpu] [--threads N] [--windows N] [--paced-windows N] [--recording SEQ] [--json] [--out DIR]

Over consecutive windows of a recording (or, without ``--recording``, windows of a robot
at rest, which the report says):

- the model: time to velocity (the velocity stage; the whole graph for a bundle without
  stages) and the whole step (the state stage too, run straight after on the same thread,
  as in the daemon), p50/p95/p99/max,
  and the CPU time the process spends per window (every thread); the windows are stepped
  back to back, then ``--paced-windows`` more of them a window's time apart, as the daemon meets
  them (``paced``: the same figures, with the caches cold that a step right after another
  finds warm);
- the pipeline around the model as the daemon runs it: the recording encoded as CH110
  0x91 frames, decoded, checked for gaps, windowed, turned into features, integrated,
  published on a Zenoh session without peers and written to records in a temporary
  directory, by the daemon's own loop (``edge.service.tracking_loop``) with a model that
  costs nothing; fed twice, in the daemon's batches (the bytes that complete the next
  window) and a frame per read, as a serial port delivers them: CPU ms per window, and the
  features' share of it. Offline and without the 50 Hz odometry or the serial reader's
  wake-ups: the running daemon's own account is its status's ``cpu_ms_per_window`` (``benchmarks/daemon_cpu.py`` runs it live);
- resident memory (now and the peak), start to first pose (what the daemon's start
  costs before its first full window's velocity: interpreter, imports, bundle, session,
  a step; the waiting for data and the profile's own preparation left out),
  the execution providers that really ran, and power where a sensor exists (INA3221,
  tegrastats, RAPL): standby before the model loads and during the timed steps, with
  the energy per window; else ``unavailable``.

The model runs on the backend and precision asked for (``edge.inference.backends``). ``--json``
prints one object; ``--out DIR`` writes ``profile.json``, ``profile.md`` (the
paper's power and system-complexity table for this board) and ``latency.png`` (with
matplotlib, the ``plot`` extra).
"""
from __future__ import annotations

import dataclasses
import datetime as dt
import json
import logging
import os
import platform
import tempfile
import time
from concurrent.futures import Executor, ThreadPoolExecutor
from pathlib import Path

import numpy as np

from edge.inference.backends import Model, open_model
from edge.inference.bundle import Bundle, load_bundle
from edge.service.config import EdgeConfig
from edge.service.daemon import retention_policy
from edge.tracking.features import FeatureSpec, sample_features
from edge.tracking.pipeline import Tracker
from edge.service.power import Unavailable, open_power
from edge.service.process import cpu_name, memory_mb, process_age_s, return_freed_memory, share_one_malloc_arena
from edge.transport.publish import Publisher, zenoh_config
from edge.service.records import Records
from edge.service.tracking_loop import TrackingLoop
from edge.tracking.windowing import window_starts
from firmware_io.decoder import decode_capture
from firmware_io.protocol import IMUSOL_FRAME_LEN, encode_imusol_frames
from firmware_io.recording import read_recording, to_samples
from firmware_io.schema import empty_samples

log = logging.getLogger(__name__)

# The paper's system table (Jetson Orin Nano), for the report's comparison column.
PAPER_ORIN_NANO = {"gpu_ms": 34.48, "cpu_ms": 783.4, "gpu_total_w": 7.1, "cpu_total_w": 4.7, "standby_w": 3.9, "memory_mb": 372}
STANDBY_S = 1.0


class ProfileError(RuntimeError):
    pass


def percentiles_ms(times_s) -> dict[str, float]:
    ms = np.asarray(times_s, dtype=np.float64) * 1000.0
    p50, p95, p99 = np.percentile(ms, [50, 95, 99])
    return {"min": round(float(ms.min()), 3), "p50": round(float(p50), 3), "p95": round(float(p95), 3), "p99": round(float(p99), 3),
            "max": round(float(ms.max()), 3), "mean": round(float(ms.mean()), 3)}


def resting_samples(count: int, rate_hz: float, seed: int = 0) -> np.ndarray:
    """A robot standing still, level and facing north: what ``profile`` runs on without a recording."""
    rng = np.random.default_rng(seed)
    samples = empty_samples(count)
    samples["t_s"] = np.arange(count) / rate_hz
    samples["acc_mps2"] = rng.normal([0.0, 0.0, 9.81], 0.02, (count, 3))
    samples["gyro_radps"] = rng.normal(0.0, 0.002, (count, 3))
    samples["mag_uT"] = rng.normal([20.0, 0.0, -40.0], 0.3, (count, 3))
    samples["quat_wxyz"] = [1.0, 0.0, 0.0, 0.0]
    samples["status"] = 0
    return samples


def source_samples(bundle: Bundle, recording: Path | None, windows: int) -> tuple[np.ndarray, str]:
    """Device samples for ``windows`` windows (and the stream check's) and where they come from."""
    needed = (windows + 2) * bundle.window
    if recording is None:
        return resting_samples(needed, bundle.rate_hz), "synthetic: a robot at rest"
    rec = read_recording(recording)
    if abs(rec.rate_hz / bundle.rate_hz - 1) > 0.05:
        raise ProfileError(f"{recording} is recorded at {rec.rate_hz:g} Hz, the bundle runs at {bundle.rate_hz:g} Hz")
    samples = to_samples(rec)
    if len(samples) < needed:
        raise ProfileError(f"{recording} holds {len(samples) // bundle.window} windows; the profile needs {windows + 2} "
                           "(--windows, --warmup and --paced-windows, and the stream check's)")
    return samples[:needed], str(recording)


def wire_bytes(samples: np.ndarray) -> bytes:
    return encode_imusol_frames(samples, np.rint((samples["t_s"] - samples["t_s"][0]) * 1000.0).astype(np.int64))


class FreeModel:
    """A model that costs nothing, so that what is timed is the pipeline around it."""

    cpu_s = 0.0

    def __init__(self, spec: FeatureSpec) -> None:
        self.features = spec
        self._velocity = np.zeros((spec.window, 2), dtype=np.float32)

    def step(self, window: np.ndarray) -> np.ndarray:
        return self._velocity

    def reset(self) -> None:
        pass


def time_model(model: Model, windows: np.ndarray, warmup: int, power, step_worker: Executor, period_s: float = 0.0) -> dict:
    """Each window stepped with the state fed back, on ``step_worker`` as the daemon steps it:
    time to velocity, then the rest of the step. With ``period_s`` a step starts that long
    after the one before, as a device's windows arrive; else straight after it."""
    for window in windows[:warmup]:
        step_worker.submit(model.step, window).result()
    model.wait_state()
    to_velocity, whole, readings = [], [], []
    power.read()  # a counter (RAPL) starts its interval here
    cpu_started, wall_started = time.process_time(), time.perf_counter()
    for i, window in enumerate(windows[warmup:]):
        if period_s:
            time.sleep(max(0.0, wall_started + i * period_s - time.perf_counter()))
        started = time.perf_counter()
        step_worker.submit(model.step, window).result()
        out = time.perf_counter()
        model.wait_state()
        done = time.perf_counter()
        to_velocity.append(out - started)
        whole.append(done - started)
        readings.append(power.read())
    cpu_ms = (time.process_time() - cpu_started) * 1000.0 / len(whole)
    return {"to_velocity_s": to_velocity, "whole_s": whole, "cpu_ms_per_window": round(cpu_ms, 3),
            "wall_s": time.perf_counter() - wall_started, "power": [r for r in readings if r and "total_mw" in r]}


def time_pipeline(spec: FeatureSpec, data: bytes, batched: bool) -> dict:
    """The daemon's loop (``TrackingLoop``) from bytes to published and recorded poses, with a
    free model: fed the bytes that complete the next window at a time, or a frame at a time."""
    with tempfile.TemporaryDirectory(prefix="neurit-profile-") as log_dir:
        publisher = Publisher("profile", zenoh_config("peer", ["tcp/127.0.0.1:0"], [], False), id_check_s=0.1, id_recheck_s=0)
        # The daemon's retention, without its free-space floor: a full /tmp must not silence the records timed here.
        records = Records(Path(log_dir), dataclasses.replace(retention_policy(EdgeConfig()), min_free_bytes=0),
                          robot_id="profile", source=publisher.source)
        loop = TrackingLoop(Tracker(FreeModel(spec)), [publisher, records], records=records)
        preprocess_ms = []
        pending = bytearray()
        try:
            cpu_started = time.process_time()
            for offset in range(0, len(data), IMUSOL_FRAME_LEN):
                pending += data[offset : offset + IMUSOL_FRAME_LEN]
                if batched and len(pending) < loop.samples_due() * IMUSOL_FRAME_LEN:
                    continue
                results = loop.decode(bytes(pending), time.monotonic()) + loop.poll()
                pending.clear()
                loop.emit(results)
                preprocess_ms += [r.preprocess_ms for r in results]
        finally:
            loop.close()
        cpu_s = time.process_time() - cpu_started
    if not loop.windows:
        raise ProfileError("the pipeline made no window of the data")
    return {"cpu_ms_per_window": round(cpu_s * 1000.0 / loop.windows, 3), "windows": loop.windows,
            "preprocess_ms": percentiles_ms(np.asarray(preprocess_ms) / 1000.0)}


def summarise_power(standby: list[dict], running: list[dict], whole_mean_s: float) -> dict:
    if not running:
        return {"source": "unavailable"}

    def mean_w(readings: list[dict], rails: bool = False) -> float | None:
        values = [sum(v for k, v in r.get("rails_mw", {}).items() if "CPU" in k.upper() or "GPU" in k.upper()) if rails
                  else r["total_mw"] for r in readings]
        values = [v for v in values if v]
        return round(float(np.mean(values)) / 1000.0, 3) if values else None

    total_w = mean_w(running)
    return {"source": running[0]["source"], "standby_total_w": mean_w(standby), "total_w": total_w,
            "standby_cpu_gpu_w": mean_w(standby, rails=True), "cpu_gpu_w": mean_w(running, rails=True),
            "energy_mj_per_window": round(total_w * whole_mean_s * 1000.0, 3) if total_w else None}


def profile(bundle_path: Path, mode: str = "cpu", threads: int = 1, windows: int = 200, warmup: int = 10,
            recording: Path | None = None, power_source: str = "auto", allow_cpu_fallback: bool = False,
            backend: str = "onnxruntime", precision: str = "fp32", paced_windows: int = 0) -> dict:
    """Every figure of the profile as one JSON-ready object; ``paced_windows`` more windows
    are stepped at the device's window rate after the timed ones (``paced``)."""
    if windows < 10:
        raise ProfileError("--windows must be at least 10 for the percentiles to mean something")
    if paced_windows < 0:
        raise ProfileError("--paced-windows must not be negative")
    share_one_malloc_arena()  # as the daemon does, so the memory figure is the daemon's
    # The interpreter's start and the imports, before the power sensor's standby reading,
    # which the daemon does not do.
    started_age_s = process_age_s()
    power = open_power(power_source)
    try:
        standby = []
        standby_until = time.monotonic() + STANDBY_S
        power.read()
        while time.monotonic() < standby_until:
            time.sleep(0.1)
            standby.append(power.read())
        standby = [r for r in standby if r and "total_mw" in r]

        started = time.perf_counter()
        bundle = load_bundle(bundle_path)
        loaded_s = time.perf_counter() - started
        samples, source = source_samples(bundle, recording, windows + warmup + paced_windows)
        data = wire_bytes(samples)
        decoded, _ = decode_capture(data)
        features, _ = sample_features(decoded, bundle.features)
        L = bundle.window
        feature_windows = np.stack([features[i : i + L] for i in window_starts(len(features), L)[: windows + warmup + paced_windows]])

        started = time.perf_counter()
        step_worker = ThreadPoolExecutor(1, thread_name_prefix="model-step")
        model = open_model(bundle, backend=backend, mode=mode, threads=threads, precision=precision,
                           allow_cpu_fallback=allow_cpu_fallback, state_worker=step_worker)
        return_freed_memory()
        step_worker.submit(model.step, feature_windows[0]).result()
        # The daemon's start: the interpreter and imports, the bundle, the session, one step.
        first_pose_s = None if started_age_s is None else started_age_s + loaded_s + time.perf_counter() - started
        model.reset()
        timed = time_model(model, feature_windows[: windows + warmup], warmup, power, step_worker)
        # Stepped back to back, a step finds the one before it in the caches; in the daemon a
        # window's step comes a window's time after the last, by when a core may have lost
        # them whether it slept or spun in between: the paced figures show what that costs.
        window_s = L / bundle.rate_hz
        paced = time_model(model, feature_windows[windows + warmup :], 0, Unavailable(), step_worker, window_s) if paced_windows else None
        step_worker.shutdown()
        pipeline = {"daemon_batches": time_pipeline(bundle.features, data, batched=True),
                    "frame_per_read": time_pipeline(bundle.features, data, batched=False)}
    finally:
        power.close()
    whole = percentiles_ms(timed["whole_s"])
    to_velocity = percentiles_ms(timed["to_velocity_s"])
    return {
        "schema": "neurit.profile/1",
        "utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "machine": {"cpu": cpu_name(), "cores": os.cpu_count(), "arch": platform.machine(), "python": platform.python_version()},
        "bundle": {"path": str(bundle.path), "sha256": bundle.manifest["model"]["sha256"],
                   "precision": bundle.manifest["model"].get("precision"), "parameters": bundle.manifest.get("parameters"),
                   "staged": bundle.staged is not None},
        "backend": backend, "precision": precision,
        "mode": model.mode, "providers": model.providers, "threads": threads,
        "windows": windows, "window_ms": 1000.0 * L / bundle.rate_hz, "data": source,
        "model_ms": whole, "to_velocity_ms": to_velocity,
        "to_velocity_share": round(to_velocity["p50"] / whole["p50"], 3),
        "p99_over_p50": round(whole["p99"] / whole["p50"], 3),
        "cpu_ms_per_window": timed["cpu_ms_per_window"],
        "paced": None if paced is None else {
            "windows": paced_windows, "period_ms": 1000.0 * window_s, "wall_s": round(paced["wall_s"], 3),
            "model_ms": percentiles_ms(paced["whole_s"]), "to_velocity_ms": percentiles_ms(paced["to_velocity_s"]),
            "cpu_ms_per_window": paced["cpu_ms_per_window"]},
        "pipeline": pipeline,
        "start_to_first_pose_s": round(first_pose_s, 3) if first_pose_s is not None else None,
        **memory_mb(),
        "power": summarise_power(standby, timed["power"], whole["mean"] / 1000.0),
        "times_ms": {"whole": [round(t * 1000.0, 3) for t in timed["whole_s"]],
                      "to_velocity": [round(t * 1000.0, 3) for t in timed["to_velocity_s"]]},
    }


def _w(value) -> str:
    return "unavailable" if value is None else f"{value:.2f}"


def markdown_report(result: dict) -> str:
    """The profile in the form of the paper's power and system-complexity table."""
    power, m, mode = result["power"], result["model_ms"], result["mode"].upper()
    paper_ms = PAPER_ORIN_NANO["gpu_ms" if result["mode"] == "gpu" else "cpu_ms"]
    paper_w = PAPER_ORIN_NANO["gpu_total_w" if result["mode"] == "gpu" else "cpu_total_w"]
    batches, per_frame = result["pipeline"]["daemon_batches"], result["pipeline"]["frame_per_read"]
    lines = [
        f"# neurit-edge profile: {mode} mode",
        "",
        f"{result['machine']['cpu']} ({result['machine']['cores']} cores, {result['machine']['arch']}), {result['utc']}; "
        f"bundle `{result['bundle']['path']}` (sha256 {result['bundle']['sha256'][:12]}, {result['bundle']['precision']}, "
        f"{'staged' if result['bundle']['staged'] else 'one graph'}); providers {', '.join(result['providers'])}; "
        f"{result['threads']} thread(s); {result['windows']} windows of {result['data']}.",
        "",
        f"| Indicator | Standby | {mode} mode | paper, Jetson Orin Nano, {mode} mode |",
        "|---|---|---|---|",
        f"| Total power (W) | {_w(power.get('standby_total_w'))} | {_w(power.get('total_w'))} | {paper_w} |",
        f"| CPU & GPU power (W) | {_w(power.get('standby_cpu_gpu_w'))} | {_w(power.get('cpu_gpu_w'))} | |",
        f"| Avg. time per window (ms) | \\ | {m['mean']:.2f} | {paper_ms} |",
        f"| Resident memory (MB) | | {result['rss_mb']:.0f} (peak {result['peak_rss_mb']:.0f}) | {PAPER_ORIN_NANO['memory_mb']} |",
        "",
        "| Per window | p50 | p95 | p99 | max |",
        "|---|---|---|---|---|",
        *(f"| {name} (ms) | {t['p50']:.2f} | {t['p95']:.2f} | {t['p99']:.2f} | {t['max']:.2f} |"
          for name, t in (("time to velocity", result["to_velocity_ms"]), ("whole step", m),
                          ("features, daemon batches", batches["preprocess_ms"]), ("features, a frame per read", per_frame["preprocess_ms"]))),
        "",
        f"- CPU per window, model: {result['cpu_ms_per_window']:.2f} ms (every thread of the process)",
        *([] if not result.get("paced") else [
            f"- the model at the device's rate (a window every {result['paced']['period_ms']:.0f} ms, {result['paced']['windows']} windows, "
            f"as the daemon steps it): whole step p50 {result['paced']['model_ms']['p50']:.2f} ms, p99 {result['paced']['model_ms']['p99']:.2f}, "
            f"CPU {result['paced']['cpu_ms_per_window']:.2f} ms per window (the figures above: back to back)"]),
        f"- CPU per window, the pipeline around the model (decode, gaps, windows, features, integration, publish, records): "
        f"{batches['cpu_ms_per_window']:.2f} ms in the daemon's batches, {per_frame['cpu_ms_per_window']:.2f} ms a frame per read "
        "(offline, without the 50 Hz odometry: the running daemon's own figure is its status's cpu_ms_per_window)",
        f"- time to velocity / whole step (p50): {result['to_velocity_share']:.2f}; p99 / p50 of the whole step: {result['p99_over_p50']:.2f}",
        f"- start to first pose: {_w(result['start_to_first_pose_s'])} s (process start to the first window's velocity, data waiting excluded)",
        f"- energy per window: {_w(power.get('energy_mj_per_window'))}{' mJ' if power.get('energy_mj_per_window') else ''} "
        f"(power source: {power['source']})",
    ]
    return "\n".join(lines) + "\n"


def write_histogram(result: dict, path: Path) -> bool:
    """Latency histogram PNG; False (and a log line) where matplotlib is not installed."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        log.warning("no matplotlib here (pip install 'neurit-edge[plot]'): %s not drawn", path.name)
        return False
    fig, ax = plt.subplots(figsize=(7, 3.5))
    times = result["times_ms"]
    bins = np.linspace(0.0, max(max(times["whole"]), 1e-3) * 1.05, 60)
    ax.hist(times["to_velocity"], bins=bins, alpha=0.7, label="time to velocity")
    ax.hist(times["whole"], bins=bins, alpha=0.7, label="whole step")
    ax.set_xlabel("ms per window")
    ax.set_ylabel("windows")
    ax.set_title(f"{result['mode'].upper()} mode, {', '.join(result['providers'])}, {result['machine']['cpu']}", fontsize=8)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return True


def write_report(result: dict, out: Path) -> list[Path]:
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "profile.json", out / "profile.md"]
    written[0].write_text(json.dumps(result, indent=2) + "\n")
    written[1].write_text(markdown_report(result))
    if write_histogram(result, out / "latency.png"):
        written.append(out / "latency.png")
    return written
