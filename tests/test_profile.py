"""``neurit-edge profile`` as a user runs it: a real bundle, real sessions, a subprocess."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from firmware_io.recording import list_sequences, write_recording
from conftest import synthetic_recording


def profile(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "edge.cli", "profile", *args], capture_output=True, text=True, timeout=300)


@pytest.fixture(scope="module")
def profiled(tiny_bundle, tiny_dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("profile")
    recording = list_sequences(tiny_dataset, "val")[0]
    done = profile("--bundle", str(tiny_bundle), "--windows", "12", "--warmup", "2", "--paced-windows", "3", "--recording", str(recording),
                   "--json", "--out", str(out))
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout), out, recording


@pytest.mark.slow
def test_json_holds_every_figure(profiled, tiny_bundle):
    result, _, recording = profiled
    for name in ("model_ms", "to_velocity_ms"):
        assert set(result[name]) >= {"p50", "p95", "p99", "max"}
        assert 0 < result[name]["p50"] <= result[name]["p95"] <= result[name]["p99"] <= result[name]["max"]
    # the staged bundle's velocity is out before the state stage runs
    assert result["bundle"]["staged"] and result["to_velocity_ms"]["p50"] < result["model_ms"]["p50"]
    assert result["providers"] == ["CPUExecutionProvider"] and result["mode"] == "cpu"
    assert result["cpu_ms_per_window"] > 0 and result["rss_mb"] > 0 and result["start_to_first_pose_s"] > 0
    assert result["power"]["source"] in ("unavailable", "rapl", "ina3221", "tegrastats")
    assert result["data"] == str(recording) and result["windows"] == 12
    assert "times_ms" not in result  # the raw times go to --out, not to the one-line object
    batches, per_frame = result["pipeline"]["daemon_batches"], result["pipeline"]["frame_per_read"]
    # both ways of feeding the pipeline make the same windows of the same data
    assert batches["windows"] == per_frame["windows"] >= 12
    assert batches["cpu_ms_per_window"] > 0 and per_frame["cpu_ms_per_window"] > 0
    # then stepped as a device delivers windows: each a window's time after the one before
    paced = result["paced"]
    assert paced["windows"] == 3 and paced["period_ms"] == result["window_ms"] == 1000.0
    assert 2.0 <= paced["wall_s"] < 3.0 and 0 < paced["model_ms"]["p50"] <= paced["model_ms"]["max"] and paced["cpu_ms_per_window"] > 0


@pytest.mark.slow
def test_out_writes_the_papers_table_and_a_histogram(profiled):
    result, out, _ = profiled
    report = (out / "profile.md").read_text()
    assert "| Indicator | Standby | CPU mode |" in report and "| Avg. time per window (ms) |" in report
    assert f"{result['model_ms']['mean']:.2f}" in report and "783.4" in report  # ours beside the paper's
    assert f"whole step p50 {result['paced']['model_ms']['p50']:.2f} ms" in report
    assert (out / "latency.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    saved = json.loads((out / "profile.json").read_text())
    assert len(saved["times_ms"]["whole"]) == 12


@pytest.mark.e2e
def test_bad_requests_are_one_clear_error(tiny_bundle, tmp_path):
    slow = write_recording(tmp_path / "slow", synthetic_recording(seconds=20, rate_hz=100))
    for args, message in (
        (("--recording", str(slow)), "recorded at 100 Hz, the bundle runs at 200 Hz"),
        (("--windows", "5"), "--windows must be at least 10"),
        (("--paced-windows", "-1"), "--paced-windows must not be negative"),
        (("--recording", str(tmp_path / "missing")), "missing"),
        (("--mode", "gpu"), "GPU mode"),
        (("--backend", "tensorrt"), "GPU mode only"),
        (("--mode", "gpu", "--backend", "tensorrt"), "the tensorrt Python package is not installed here"),
    ):
        done = profile("--bundle", str(tiny_bundle), *args)
        errors = [line for line in done.stderr.splitlines() if " ERROR " in line]
        assert done.returncode == 2 and len(errors) == 1 and message in errors[0], (args, done.stderr)
