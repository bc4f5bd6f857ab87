"""Bulk decoding speed of captured CH110 files, against the per-frame Python loop.

Builds a capture of 0x91 frames with 1 % of frames preceded by garbage and 0.1 % with a
corrupted CRC, then times ``decode_capture`` (vectorised) and ``StreamDecoder`` (the
plain loop) on it in the same run, pinned to one core, and the whole ``neurit-ch110 decode
FILE`` process on the same capture written to a file (start, imports, reading, decoding,
the summary, exit: what a user waits for). Goals: >= 1,000,000 frames/s (issue 2), >= 1.5 M
frames/s in process (issue 32).
"""
from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks.report import write_result
from firmware_io.decoder import StreamDecoder, decode_capture
from firmware_io.protocol import IMUSOL_FRAME_LEN, encode_imusol_frames
from firmware_io.schema import empty_samples
from firmware_io.logs import setup_logging

log = logging.getLogger(__name__)


def build_capture(frames: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    samples = empty_samples(frames)
    samples["acc_mps2"] = rng.normal(0, 3, (frames, 3))
    samples["gyro_radps"] = rng.normal(0, 1, (frames, 3))
    samples["mag_uT"] = rng.normal(0, 30, (frames, 3))
    samples["quat_wxyz"] = [1, 0, 0, 0]
    clean = np.frombuffer(encode_imusol_frames(samples, 5 * np.arange(frames)), dtype=np.uint8)
    rows = clean.reshape(frames, IMUSOL_FRAME_LEN).copy()
    corrupt = rng.random(frames) < 0.001
    rows[corrupt, 20] ^= 0xFF
    garbage_before = set(np.flatnonzero(rng.random(frames) < 0.01).tolist())
    parts = []
    for start in range(0, frames, 10000):
        block = rows[start : start + 10000]
        marks = sorted(i - start for i in garbage_before if start <= i < start + 10000)
        last = 0
        for i in marks:
            parts.append(block[last:i].tobytes())
            parts.append(rng.integers(0, 256, 17, dtype=np.uint8).tobytes())
            last = i
        parts.append(block[last:].tobytes())
    return b"".join(parts)


def best_of(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--loop-frames", type=int, default=200_000, help="frames for the slower Python-loop baseline")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-save", action="store_true")
    args = parser.parse_args(argv)
    setup_logging()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})

    data = build_capture(args.frames)
    _, stats = decode_capture(data)
    bulk_s = best_of(lambda: decode_capture(data), args.repeats)

    loop_data = build_capture(args.loop_frames, seed=1)

    def stream():
        decoder = StreamDecoder()
        for i in range(0, len(loop_data), 4096):
            decoder.feed(loop_data[i : i + 4096])
        decoder.flush()

    loop_s = best_of(stream, max(1, args.repeats - 1))
    with tempfile.TemporaryDirectory() as tmp:
        capture = Path(tmp) / "capture.bin"
        capture.write_bytes(data)
        command = [sys.executable, "-m", "firmware_io.cli", "decode", str(capture), "--format", "summary"]
        process_s = best_of(lambda: subprocess.run(command, check=True, capture_output=True), args.repeats)
    result = {
        "frames": stats.frames,
        "capture_bytes": len(data),
        "crc_errors": stats.crc_errors,
        "bytes_skipped": stats.bytes_skipped,
        "bulk_s": round(bulk_s, 4),
        "bulk_frames_per_s": round(stats.frames / bulk_s),
        "loop_frames": args.loop_frames,
        "loop_s": round(loop_s, 4),
        "loop_frames_per_s": round(args.loop_frames / loop_s),
        "speedup": round((stats.frames / bulk_s) / (args.loop_frames / loop_s), 2),
        "process_s": round(process_s, 4),
        "process_frames_per_s": round(stats.frames / process_s),
        "goal_frames_per_s": 1_000_000,
        "goal_in_process_frames_per_s": 1_500_000,
        "threads": "one core (sched_setaffinity)",
    }
    log.info(
        "bulk: %d frames in %.3f s = %.2f M frames/s; whole process %.3f s = %.2f M frames/s; stream loop: %.0f k frames/s; "
        "speed-up %.1fx", stats.frames, bulk_s, result["bulk_frames_per_s"] / 1e6, process_s, result["process_frames_per_s"] / 1e6,
        result["loop_frames_per_s"] / 1e3, result["speedup"],
    )
    if not args.no_save:
        log.info("wrote %s", write_result("decode_throughput", result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
