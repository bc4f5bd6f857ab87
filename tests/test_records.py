"""The daemon's records: appended across runs, torn ends repaired, rotated and pruned, and
writes that fail (a file-size limit, a vanished directory, a full disk) never raise."""
from __future__ import annotations

import json
import resource
import shutil
import subprocess
import sys
import textwrap
import time

import numpy as np

from edge.service.records import TRACK_DTYPE, LINES, RecordStream, Records, RetentionPolicy, read_json_lines, read_track, stream_files
from edge.tracking.pipeline import WindowResult

ROOMY = RetentionPolicy(max_bytes=1 << 30, keep=8, max_age_s=3600.0, min_free_bytes=0)


def window(records: Records, seq: int, samples: int = 200) -> None:
    """A window as the daemon records it: the pose and track, then its telemetry line."""
    t = seq + np.arange(samples) / samples
    pos = np.column_stack([t, -t])
    heading = np.full(samples, 0.5)
    records.window(WindowResult(seq, t, np.ones((samples, 2)), pos, heading, heading, np.zeros((samples, 3)),
                                np.zeros((samples, 3)), (), 0.0, 0.123, 16.789), 0)
    records.note({"seq": seq, "t": float(t[-1]), "preprocess_ms": 0.123, "model_ms": 16.789, "publish_ms": 0.05,
                  "e2e_ms": 18.321, "flags": [], "power": {"source": "ina3221", "total_mw": 7100, "rails": {"VDD_IN": 7100}}})


def every_line_parses(log_dir) -> None:
    for path in log_dir.glob("*.jsonl"):
        for line in path.read_bytes().splitlines():
            json.loads(line)
    for path in stream_files(log_dir, "track", ".bin"):
        assert path.stat().st_size % TRACK_DTYPE.itemsize == 0


def test_a_second_run_appends_to_the_same_files(tmp_path):
    for run in range(2):
        records = Records(tmp_path, ROOMY)
        for seq in range(run * 3, run * 3 + 3):
            window(records, seq)
        records.close()
    assert len(stream_files(tmp_path, "poses", ".jsonl")) == 1
    assert [p["seq"] for p in read_json_lines(tmp_path, "poses")] == list(range(6))
    track = read_track(tmp_path)
    assert len(track) == 1200 and np.all(np.diff(track["t_s"]) > 0)
    np.testing.assert_allclose(track["y_m"], -track["t_s"], rtol=1e-6)


def test_a_torn_end_moves_aside_so_every_record_parses(tmp_path):
    records = Records(tmp_path, ROOMY)
    window(records, 0)
    records.close()
    poses, track = stream_files(tmp_path, "poses", ".jsonl")[0], stream_files(tmp_path, "track", ".bin")[0]
    with open(poses, "ab") as f:
        f.write(b'{"seq":1,"t":1.')  # what a power cut leaves
    with open(track, "ab") as f:
        f.write(b"\x01\x02\x03")
    records = Records(tmp_path, ROOMY)
    window(records, 1)
    records.close()
    every_line_parses(tmp_path)
    assert [p["seq"] for p in read_json_lines(tmp_path, "poses")] == [0, 1]
    assert (tmp_path / (poses.name + ".torn")).read_bytes() == b'{"seq":1,"t":1.'
    assert (tmp_path / (track.name + ".torn")).read_bytes() == b"\x01\x02\x03"
    assert len(read_track(tmp_path)) == 400


def test_files_rotate_by_size_and_only_the_newest_are_kept(tmp_path):
    policy = RetentionPolicy(max_bytes=3 * 200 * TRACK_DTYPE.itemsize, keep=3, max_age_s=3600.0, min_free_bytes=0)
    records = Records(tmp_path, policy)
    for seq in range(20):
        window(records, seq)
        records.flush()
    records.close()
    files = stream_files(tmp_path, "track", ".bin")
    assert len(files) == 3 and all(f.stat().st_size <= policy.max_bytes for f in files)
    kept = read_track(tmp_path)
    np.testing.assert_allclose(kept["t_s"][-1], 19 + 199 / 200)
    assert len(kept) == 200 * (3 + 3 + 20 % 3)  # three windows a file; the oldest files were removed
    assert records.track.stats.files_removed == 1 + records.track.stats.rotations - len(files)
    every_line_parses(tmp_path)


def test_files_rotate_by_age(tmp_path):
    policy = RetentionPolicy(max_bytes=1 << 30, keep=10, max_age_s=0.05, min_free_bytes=0)
    stream = RecordStream(tmp_path, "poses", ".jsonl", policy)
    for i in range(3):
        stream.append(b'{"i":%d}\n' % i)
        stream.flush()
        time.sleep(0.08)
    stream.close()
    assert len(stream_files(tmp_path, "poses", ".jsonl")) == 3
    assert [r["i"] for r in read_json_lines(tmp_path, "poses")] == [0, 1, 2]


def test_a_vanished_directory_is_made_again_and_writing_resumes(tmp_path):
    log_dir = tmp_path / "logs"
    records = Records(log_dir, ROOMY)
    window(records, 0)
    records.flush()
    shutil.rmtree(log_dir)
    window(records, 1)
    records.flush()
    records.close()
    assert [p["seq"] for p in read_json_lines(log_dir, "poses")] == [1]


def test_too_little_free_space_drops_and_counts_without_raising(tmp_path):
    records = Records(tmp_path, RetentionPolicy(max_bytes=1 << 20, keep=2, max_age_s=3600.0, min_free_bytes=1 << 62))
    for seq in range(3):
        window(records, seq)
        records.flush()
    status = records.stats()
    records.close()
    assert status["records_dropped"] == 3 * (1 + 200 + 1) and "records.min_free_mb" in status["last_error"]
    assert read_json_lines(tmp_path, "poses") == []


def test_a_file_size_limit_costs_records_not_the_process(tmp_path):
    """Under RLIMIT_FSIZE a write fails with EFBIG, as with a full disk ENOSPC: the file is cut
    back to whole records, the loss counted, and the next file (rotation) takes records again."""
    limit = 10_000  # two and a half windows of track
    script = textwrap.dedent(f"""
        import json, sys
        sys.path.insert(0, {str(tmp_path.parent)!r})
        from edge.service.records import Records, RetentionPolicy
        from test_records import window
        records = Records({str(tmp_path)!r}, RetentionPolicy(max_bytes=1 << 20, keep=100, max_age_s=3600.0, min_free_bytes=0))
        for seq in range(40):
            window(records, seq)
            records.flush()
        records.close()
        print(json.dumps(records.stats()))
    """)
    shutil.copy(__file__, tmp_path.parent / "test_records.py")
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60,
                            preexec_fn=lambda: resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit)))
    assert result.returncode == 0, result.stderr
    status = json.loads(result.stdout)
    assert status["write_errors"] > 0 and "File too large" in result.stderr
    assert status["streams"]["track"]["rotations"] > 0
    every_line_parses(tmp_path)
    seqs = [p["seq"] for p in read_json_lines(tmp_path, "poses")]
    assert seqs[-1] == 39 and seqs == sorted(seqs)
    track = read_track(tmp_path)
    assert track["t_s"][-1] == 39 + 199 / 200 and len(track) < 40 * 200  # the last window made it, some did not


def test_an_hour_at_200_hz_costs_at_most_20_mb(tmp_path):
    records = Records(tmp_path, ROOMY)
    for seq in range(60):
        window(records, seq)
    records.close()
    per_window = sum(p.stat().st_size for p in tmp_path.iterdir())
    assert per_window * 3600 / 60 <= 20e6


def test_a_line_stream_counts_lines_as_records(tmp_path):
    stream = RecordStream(tmp_path, "x", ".jsonl", RetentionPolicy(1 << 20, 1, 3600.0, 1 << 62), unit=LINES)
    stream.append(b"{}\n{}\n")
    stream.flush()
    assert stream.stats.records_dropped == 2 and stream.stats.bytes_dropped == 6


def test_each_status_flushes_what_was_recorded_since_the_last(tmp_path):
    """As a sink, the records reach the disk at every status, not only at close: a power cut
    loses at most what came after the last status."""
    records = Records(tmp_path, ROOMY)
    window(records, 0)
    assert read_json_lines(tmp_path, "poses") == []  # held in memory until a flush
    records.status(None, 0)
    assert [p["seq"] for p in read_json_lines(tmp_path, "poses")] == [0] and len(read_track(tmp_path)) == 200
    records.close()
