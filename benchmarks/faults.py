"""The daemon under faults: each kind alone and all together, disconnects, a silent device,
a full disk, a long soak, and the decoder fuzzed.

Every case runs the real processes (``edge.offline.demo``'s emulator, daemon and watcher over a
pty and Zenoh on loopback) on one simulated test-unseen sequence and reports: the daemon's
exit code, windows published against the windows the device time allows, state resets,
the device seconds from a fault's end to the first pose after it, ATE against the clean
run, overruns, records dropped, and whether every line of every record file parses.

    python -m benchmarks.faults [--duration 120] [--soak-hours 8] [--soak-speed 20] [--fuzz 1000000] [--only CASE]

Every case compares the bytes the emulator could not write (its pty full, as a UART whose
reader fell behind loses them) with the daemon's ``decoder.lost_bytes`` at its stop; the
``lost-8x-2hogs`` case streams at 8x beside two CPU hogs so that the reader does fall behind.

The soak streams at ``--soak-speed`` times real time: as fast as this machine's daemon
keeps up with (a faster device overruns the bounded serial queue by design, as a UART
whose reader falls behind loses bytes). ``--only`` reruns some cases and keeps the other
results of the file; every case carries its own date and CPU (the file's ``machine`` is
the last run's).

Goals (issue 11): 0 crashes and 0 unparsable lines in every case; poses keep flowing with
the disk full; a silent device streaming again within 3 s; first pose at most 1.5 s after
a device returns; no overrun at 10x; RSS growth under 2 MB over the soak (issue 30: also over 2 hours beside a busy core). Issue 30: every
lost byte counted (the emulator's = the daemon's, within one frame) beside two hogs at 8x;
at 20x beside a busy core the reader keeps up (no overrun) and a loop behind sheds its extras
(``load``) rather than queueing seconds.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.report import RESULTS_DIR, write_result
from edge.service.process import cpu_name
from edge.offline.demo import summarise
from edge.offline.harness import Harness
from benchmarks.suite_under_load import start_hogs, stop_hogs
from edge.service.records import TRACK_DTYPE, read_json_lines, stream_files
from firmware_io.decoder import StreamDecoder, decode_capture
from firmware_io.protocol import IMUSOL_FRAME_LEN, encode_frame, encode_imusol_frames
from firmware_io.recording import read_recording
from firmware_io.schema import empty_samples
from firmware_io.logs import setup_logging

log = logging.getLogger("benchmarks.faults")

RSS_SAMPLE_S = 5.0


@dataclass(frozen=True)
class Case:
    name: str
    faults: str = ""
    speed: str = "4"  # emulator time scale; "max" for as fast as the daemon reads
    full_disk: bool = False
    repeat: int = 1
    fault_end_s: float | None = None  # device time a disconnect or mute ends, for recovery
    hogs: int = 0  # busy loops beside the daemon, one per core
    pause_s: float = 0.0  # the daemon stopped (SIGSTOP) this long a third of the way in, as a starved host does


def cases(duration_s: float) -> list[Case]:
    mid = round(duration_s / 3)
    return [
        Case("clean"),
        Case("garbage", "garbage=0.01,seed=1"),
        Case("crc", "crc=0.01,seed=2"),
        Case("drop", "drop=0.01,seed=3"),
        Case("stall", f"stall={mid}:1.5"),
        Case("all-4x", f"garbage=0.01,crc=0.005,drop=0.01,stall={mid}:1.5,disconnect={2 * mid}:2,seed=4"),
        Case("all-10x", f"garbage=0.01,crc=0.005,drop=0.01,stall={mid}:1.5,disconnect={2 * mid}:2,seed=5", speed="10"),
        Case("disconnect-2s", f"disconnect={mid}:2", speed="1", fault_end_s=mid + 2),
        Case("disconnect-20s", f"disconnect={mid}:20", speed="2", fault_end_s=mid + 20),
        Case("disconnect-60s", f"disconnect={mid}:60", speed="2", fault_end_s=mid + 60),
        Case("silent-device", f"mute={mid}", speed="1"),
        Case("full-disk", full_disk=True),
        Case("lost-8x-2hogs", speed="8", hogs=2, repeat=30),  # an hour of device time in 7.5 minutes
        Case("lost-8x-2hogs-paused", speed="8", hogs=2, pause_s=2.0),
        Case("20x-1hog", speed="20", hogs=1, repeat=10),  # the reader keeps up beside a busy core; behind, the loop sheds
        Case("soak-2h-1hog", speed="20", hogs=1, repeat=round(2 * 3600 / duration_s)),  # memory beside a busy core
    ]


class FullDisk:
    """A 1 MB tmpfs as the log directory, filled but for 64 KB (as root), else a 64 KB
    file-size limit on the daemon."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        directory.mkdir(parents=True, exist_ok=True)
        self.mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(directory)],
                                      capture_output=True).returncode == 0
        if self.mounted:
            (directory / "filler").write_bytes(b"\0" * (1024 * 1024 - 64 * 1024))
        self.how = "1 MB tmpfs with 64 KB free" if self.mounted else "RLIMIT_FSIZE 64 KB"

    def preexec(self):
        if self.mounted:
            return None
        import resource

        return lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, 64 * 1024))

    def close(self) -> None:
        if self.mounted:
            subprocess.run(["umount", str(self.directory)], capture_output=True)


def unparsable_lines(log_dir: Path) -> int:
    bad = 0
    for path in log_dir.glob("*.jsonl"):
        for line in path.read_bytes().splitlines():
            try:
                json.loads(line)
            except ValueError:
                bad += 1
    bad += sum(1 for p in stream_files(log_dir, "track", ".bin") if p.stat().st_size % TRACK_DTYPE.itemsize)
    return bad


def rss_kb(pid: int) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def run_case(case: Case, recording: Path, bundle: Path, work: Path) -> dict:
    rss: list[tuple[float, int]] = []
    streamed = read_recording(recording)
    duration_s = len(streamed) / streamed.rate_hz * case.repeat  # device seconds streamed: one window each
    hogs = start_hogs(case.hogs, limit_s=3600 * 12)
    with Harness(work, robot_id="bench") as harness:
        log_dir = harness.log_dir
        disk = FullDisk(log_dir) if case.full_disk else None
        harness.write_config(bundle, serial={"configure": True}, zenoh={"status_interval_s": 1.0}, records={"min_free_mb": 0})
        pace = ["--max-speed"] if case.speed == "max" else ["--speed", case.speed]
        started = time.monotonic()
        # The device starts with its output off and the daemon enables it: every second streamed is one it sees.
        emulator = harness.start_emulator(recording, *pace, "--start-disabled", "--repeat", str(case.repeat),
                                          *(["--faults", case.faults] if case.faults else []))
        harness.start_watcher(*(["--tracks"] if case.repeat == 1 else []))  # a soak's tracks would be hundreds of MB
        daemon = harness.start_daemon(preexec_fn=disk.preexec() if disk else None)
        next_rss = time.monotonic()
        # A third of the way in, after the daemon's start (a few seconds before the device streams).
        pause_at = started + 5.0 + duration_s / float(case.speed) / 3 if case.pause_s else None
        while emulator.poll() is None and daemon.poll() is None:
            if pause_at is not None and time.monotonic() >= pause_at:
                os.kill(daemon.pid, signal.SIGSTOP)
                time.sleep(case.pause_s)
                os.kill(daemon.pid, signal.SIGCONT)
                pause_at = None
            if time.monotonic() >= next_rss:
                if (kb := rss_kb(daemon.pid)) is not None:
                    rss.append((time.monotonic() - started, kb))
                next_rss += RSS_SAMPLE_S
            time.sleep(0.2)
        time.sleep(1.5)
        crashed = daemon.poll() is not None
        daemon_rc = harness.stop("daemon")
        time.sleep(0.5)
        harness.stop("watcher")
        messages = harness.messages()
    stop_hogs(hogs)
    wall_s = time.monotonic() - started
    summary = summarise(recording, work, messages) if case.repeat == 1 else {}
    statuses = [m for m in messages if m.get("schema", "").startswith("neurit.status/")]
    poses = sorted((m for m in messages if m.get("schema", "").startswith("neurit.pose/")), key=lambda m: m["seq"])
    last = statuses[-1] if statuses else {}
    result = {
        "case": case.name, "faults": case.faults or "none", "speed": case.speed, "wall_s": round(wall_s, 1),
        "crashed": crashed, "daemon_exit": daemon_rc,
        "windows_published": last.get("windows"), "windows_possible": int(round(duration_s)),
        "poses_received": len(poses), "state_resets": last.get("pipeline", {}).get("state_resets"),
        "overrun_bytes": last.get("serial", {}).get("overrun_bytes"), "stalls": last.get("serial", {}).get("stalls"),
        "load": last.get("load"), "max_queued_bytes": max((s.get("serial", {}).get("queued_bytes") or 0 for s in statuses), default=None),
        "records_dropped": last.get("records", {}).get("records_dropped"), "record_write_errors": last.get("records", {}).get("write_errors"),
        "unparsable_record_lines": unparsable_lines(log_dir),
        "records_mb": round(sum(p.stat().st_size for p in log_dir.iterdir() if p.is_file() and p.name != "filler") / 2**20, 2),
        "ate_m": summary.get("ate_m"), "e2e_latency_ms": summary.get("e2e_latency_ms"),
    }
    result |= recovery(case, poses, work / "daemon.log", float(streamed.t_s[0]))
    # What the device could not hand over because the reader was behind (a UART loses these).
    done = re.search(r"(\d+) overrun bytes \(their frames due up to ([0-9.]+) ms before\)", (work / "emulator.log").read_text())
    result["device_overrun_bytes"] = int(done.group(1)) if done else None
    # Over a few ms, the emulator was starved and caught up in a burst: the host's overrun, not the reader's.
    result["device_overrun_frames_late_ms"] = float(done.group(2)) if done else None
    result |= lost_bytes(case, log_dir, result["device_overrun_bytes"])
    if disk:
        result["full_disk"] = disk.how
        disk.close()
    # After the first minute (model load, allocator pools, onnxruntime arenas).
    settled = [kb for t, kb in rss if t > 60]
    if len(settled) > 1:
        # Its course, to tell a leak (a steady rise) from the heap settling (a rise that levels off).
        tenths = [settled[round(k * (len(settled) - 1) / 10)] for k in range(11)]
        result["rss_mb"] = {"first": round(settled[0] / 1024, 1), "last": round(settled[-1] / 1024, 1),
                            "max": round(max(settled) / 1024, 1), "samples": len(settled),
                            "by_tenth_of_run": [round(kb / 1024, 2) for kb in tenths]}
        result["rss_growth_after_warmup_mb"] = round((settled[-1] - settled[0]) / 1024, 2)
        # The daemon hands freed heap back once a minute, so RSS saw-tooths by a megabyte or two: growth is also
        # the rise of its envelope, the largest reading of the last tenth against the first tenth's.
        tenth = max(1, len(settled) // 10)
        result["rss_envelope_growth_mb"] = round((max(settled[-tenth:]) - max(settled[:tenth])) / 1024, 2)
    # malloc's account over the same course: memory in use rising is a leak; the heap growing with it in use flat,
    # fragmentation. A status may come while a step's intermediates are held (+-1.5 MB), so each tenth gives its least
    # in use (and Python's blocks) and its largest heap.
    heap = [s["memory"] for s in statuses if s.get("uptime_s", 0) > 60
            and None not in (s.get("memory", {}).get("heap_in_use_mb"), s.get("memory", {}).get("rss_file_mb"))]
    if len(heap) >= 10:
        tenths = np.array_split(np.array([[m["heap_in_use_mb"], m["heap_in_use_mb"] + m["heap_free_mb"], m["python_blocks"],
                                           m["rss_file_mb"]] for m in heap]), 10)
        result["heap_by_tenth_of_run"] = {"least_in_use_mb": [round(float(t[:, 0].min()), 2) for t in tenths],
                                          "largest_heap_mb": [round(float(t[:, 1].max()), 2) for t in tenths],
                                          "least_python_blocks": [int(t[:, 2].min()) for t in tenths],
                                          "largest_rss_file_mb": [round(float(t[:, 3].max()), 1) for t in tenths]}
    if statuses:
        result["malloc_trims"] = {"count": last.get("memory", {}).get("trims"), "longest_ms": last.get("memory", {}).get("trim_ms_max")}
        result["model_latency_ms"] = last.get("latency_ms", {}).get("model")
        settled = [s for s in statuses if s.get("windows", 0) >= 600]  # the rolling percentiles span 600 windows
        if len(settled) > 1:
            result["model_p99_ms_first_last"] = [settled[0]["latency_ms"]["model"]["p99"], settled[-1]["latency_ms"]["model"]["p99"]]
            result["e2e_p99_ms_first_last"] = [settled[0]["latency_ms"]["end_to_end"]["p99"], settled[-1]["latency_ms"]["end_to_end"]["p99"]]
    return result


def lost_bytes(case: Case, log_dir: Path, device_overrun_bytes: int | None) -> dict:
    """The daemon's count of lost bytes at its stop against the emulator's, where the emulator
    loses nothing else (its ``drop`` fault and disconnects lose frames it does not count as bytes)."""
    stops = [r for r in read_json_lines(log_dir, "telemetry") if r.get("event") == "stop"]
    counted = stops[-1]["decoder"].get("lost_bytes") if stops else None
    result = {"lost_bytes": counted, "hogs": case.hogs}
    if device_overrun_bytes is not None and counted is not None and not re.search(r"drop=|disconnect=", case.faults):
        result["lost_bytes_missed"] = device_overrun_bytes - counted
        result["lost_bytes_within_a_frame"] = abs(device_overrun_bytes - counted) <= IMUSOL_FRAME_LEN
    return result


def recovery(case: Case, poses: list[dict], daemon_log: Path, t0_s: float) -> dict:
    """Device seconds from the fault's end (a disconnect's end, or the device going silent)
    to the first pose after it; ``t0_s`` is the device time of the stream's start."""
    text = daemon_log.read_text()
    if case.name == "silent-device":
        gap = re.search(r"stream reset \(gap of ([0-9.]+) s\)", text)
        return {"silent_gap_s": float(gap.group(1)) if gap else None}
    if case.fault_end_s is None:
        return {}
    after = [p["t"] - t0_s - case.fault_end_s for p in poses if "state_reset" in p["flags"] and p["t"] - t0_s > case.fault_end_s]
    return {"first_pose_after_return_s": round(after[0], 3) if after else None}


def fuzz_decoder(inputs: int, seed: int = 0) -> dict:
    """Random inputs through both decoders: nothing may raise, the bulk and stream decoders must
    give the same samples and every counter alike, and no counter may go negative. Each input is
    random bytes, damaged frames, or a mix of whole, torn and nested frames (a CRC-valid frame
    holding frames, as issue 31 found) cut at random points for the stream."""
    rng = np.random.default_rng(seed)
    samples = empty_samples(8)
    for name in ("acc_mps2", "gyro_radps", "mag_uT"):
        samples[name] = rng.normal(size=(8, 3))
    samples["quat_wxyz"] = [1.0, 0.0, 0.0, 0.0]
    frames = encode_imusol_frames(samples, np.arange(8) * 5)
    compared = [name for name in samples.dtype.names if name != "host_t_s"]
    kinds = {"random": 0, "damaged": 0, "mixed": 0}
    started = time.perf_counter()
    disagreements, negative, first = 0, 0, None
    for i in range(inputs):
        kind = ("random", "damaged", "mixed")[i % 3]
        kinds[kind] += 1
        raw = fuzz_input(kind, frames, rng)
        bulk, bulk_stats = decode_capture(raw)
        decoder = StreamDecoder()
        cuts = np.sort(rng.integers(0, len(raw) + 1, int(rng.integers(0, 4))))
        parts = [decoder.feed(raw[a:b]) for a, b in zip([0, *cuts], [*cuts, len(raw)])]
        streamed = np.concatenate([*parts, decoder.flush()])
        same = (bulk_stats.as_dict() == decoder.stats.as_dict() and len(bulk) == len(streamed)
                and all(np.array_equal(bulk[name], streamed[name], equal_nan=True) for name in compared))
        if not same:
            disagreements += 1
            first = first or raw.hex()
        counters = [*bulk_stats.as_dict().values(), *decoder.stats.as_dict().values()]
        negative += any(isinstance(v, int) and v < 0 for v in counters)
    return {"inputs": inputs, "by_kind": kinds, "exceptions": 0, "disagreements": disagreements,
            "negative_counters": negative, "first_disagreement_hex": first, "compared": "samples and every counter",
            "seconds": round(time.perf_counter() - started, 1), "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "cpu": cpu_name()}


def fuzz_input(kind: str, frames: bytes, rng: np.random.Generator) -> bytes:
    if kind == "random":
        return rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8).tobytes()
    if kind == "damaged":
        data = np.frombuffer(frames, dtype=np.uint8).copy()
        flips = rng.integers(0, data.size, int(rng.integers(0, 4)))
        data[flips] = rng.integers(0, 256, flips.size, dtype=np.uint8)
        return data[int(rng.integers(0, 40)):].tobytes()
    pieces = []
    for _ in range(int(rng.integers(1, 6))):
        whole = frames[:IMUSOL_FRAME_LEN * int(rng.integers(1, 4))]
        choice = int(rng.integers(0, 4))
        if choice == 0:
            pieces.append(whole)
        elif choice == 1:  # a CRC-valid frame holding junk and whole frames
            pieces.append(encode_frame(rng.integers(0, 256, int(rng.integers(0, 3)), dtype=np.uint8).tobytes() + whole))
        elif choice == 2:
            pieces.append(whole[:int(rng.integers(1, len(whole)))])
        else:
            pieces.append(rng.integers(0, 256, int(rng.integers(0, 20)), dtype=np.uint8).tobytes())
    return b"".join(pieces)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="benchmarks.faults", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("models/default"))
    parser.add_argument("--duration", type=float, default=120.0, help="seconds of simulated robot per case")
    parser.add_argument("--soak-hours", type=float, default=8.0, help="hours of data streamed for the soak (0: no soak)")
    parser.add_argument("--soak-speed", default="20", help="the soak's time scale (20: an 8-hour soak takes 24 minutes)")
    parser.add_argument("--fuzz", type=int, default=1_000_000, help="random decoder inputs (0: no fuzzing)")
    parser.add_argument("--only", action="append", help="run only these cases (repeatable)")
    args = parser.parse_args(argv)
    setup_logging()
    with tempfile.TemporaryDirectory(prefix="neurit-faults-") as tmp:
        root = Path(tmp)
        recording = root / "sequence"
        subprocess.run([sys.executable, "-m", "sim.cli", "sequence", "--building", "B", "--duration", str(args.duration),
                        "--seed", "11", "--out", str(recording)], check=True, capture_output=True)
        results = []
        chosen = [c for c in cases(args.duration) if not args.only or c.name in args.only]
        if args.soak_hours > 0 and (not args.only or "soak" in args.only):
            chosen.append(Case("soak", speed=args.soak_speed, repeat=max(1, round(args.soak_hours * 3600 / args.duration))))
        for case in chosen:
            log.info("case %s (%s, speed %s)", case.name, case.faults or "no faults", case.speed)
            result = {"date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "cpu": cpu_name()} | run_case(case, recording, args.bundle.resolve(), root / case.name)
            log.info("%s", json.dumps(result))
            results.append(result)
    fuzz = fuzz_decoder(args.fuzz) if args.fuzz else None
    previous = RESULTS_DIR / "faults.json"
    if args.only and previous.exists():
        earlier = json.loads(previous.read_text())
        rerun = {r["case"] for r in results}
        results = [r for r in earlier["cases"] if r["case"] not in rerun] + results
        fuzz = fuzz or earlier.get("decoder_fuzz")
    clean = next((r for r in results if r["case"] == "clean"), None)
    for r in results:
        if clean and clean.get("ate_m") and r.get("ate_m") is not None:
            r["ate_vs_clean_m"] = round(r["ate_m"] - clean["ate_m"], 3)
    path = write_result("faults", {"bundle": str(args.bundle), "duration_s": args.duration, "cases": results, "decoder_fuzz": fuzz})
    log.info("wrote %s", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
