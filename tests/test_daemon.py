"""The daemon end to end: a real pty, a real Zenoh subscriber in another process, signals,
systemd notification, and configuration errors."""
from __future__ import annotations

import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from conftest import free_port, wait_for, wait_for_route
from edge.inference.bundle import load_bundle
from edge.offline.harness import Harness, stop_process
from edge.transport.publish import Publisher, zenoh_config
from edge.service.records import read_json_lines
from edge.offline.evaluation import track_windows
from edge.inference.runtime import VelocityModel
from firmware_io.recording import list_sequences, read_recording, wire_samples
from dataset_import.importers import import_recording


def python(*args: str) -> list[str]:
    return [sys.executable, "-m", *args]


@pytest.fixture
def notify_socket(tmp_path):
    """A stand-in for systemd's notification socket: (path, the notes received so far)."""
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.settimeout(0.1)
    notes: list[str] = []
    done = threading.Event()

    def receive():
        while not done.is_set():
            try:
                notes.append(sock.recv(4096).decode())
            except socket.timeout:
                continue

    reader = threading.Thread(target=receive, daemon=True)
    reader.start()
    yield path, notes
    done.set()
    reader.join()
    sock.close()


@pytest.mark.e2e
def test_daemon_end_to_end(tiny_bundle, tiny_dataset, tmp_path, notify_socket):
    recording_dir = list_sequences(tiny_dataset, "test-unseen")[0]
    harness = Harness(tmp_path, robot_id="r7")
    endpoint, logs = harness.endpoint, harness.log_dir
    harness.write_config(tiny_bundle, serial={"configure": True}, zenoh={"status_interval_s": 0.5}, records={"capture": True})
    sock_path, notes = notify_socket
    with harness:
        # The device starts silent and the daemon enables it, so the daemon sees the recording from
        # its first sample. A 2 s stall at 20 s is a long gap.
        harness.start_emulator(recording_dir, "--speed", "4", "--start-disabled", "--faults", "stall=20:2")
        harness.start_watcher("--tracks")
        daemon = harness.start_daemon(env={"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "2000000"})
        wait_for(lambda: len(harness.messages("neurit.pose/")) >= 3, 60, "poses over Zenoh")
        maps = Path(f"/proc/{daemon.pid}/maps").read_text()
        assert "onnxruntime" in maps and "torch" not in maps  # the daemon never loads torch

        with zenoh.open(zenoh_config("peer", [], [endpoint], False)) as session:
            alive = wait_for(lambda: [str(r.ok.key_expr) for r in session.liveliness().get("neurit/*/alive", timeout=3.0) if r.ok],
                             60, "the daemon's liveliness token")
            assert alive == ["neurit/r7/alive"]
            replies = [json.loads(r.ok.payload.to_bytes()) for r in session.get("neurit/r7/pose", timeout=3.0) if r.ok]
            assert replies and replies[0]["schema"] == "neurit.pose/2" and replies[0]["robot"] == "r7"

        wait_for(lambda: any("state_reset" in m["flags"] for m in harness.messages("neurit.pose/")), 30,
                 "the window after the stall")
        time.sleep(0.3)  # somewhere in the next window
        daemon.send_signal(signal.SIGTERM)
        assert daemon.wait(20) == 0
    stderr = (tmp_path / "daemon.log").read_text()

    assert "partial window of" in stderr and "dropped" in stderr
    poses = harness.messages("neurit.pose/")
    tracks = sorted(harness.messages("neurit.track/"), key=lambda m: m["seq"])
    statuses = harness.messages("neurit.status/")
    seqs = [p["seq"] for p in poses]
    assert seqs == sorted(seqs)  # the first may go out before the watcher's route is up
    # The watcher connects once the daemon listens: a busy machine may cost it the first windows.
    assert len(tracks) >= 10 and all(len(t["x"]) == 200 for t in tracks)
    reset_seq = next(p["seq"] for p in poses if "state_reset" in p["flags"])
    assert statuses[-1]["pipeline"]["state_resets"] == 1
    assert {"crc_errors", "resyncs", "dropped_samples"} <= statuses[-1]["decoder"].keys()
    assert statuses[-1]["power"] == {"source": "unavailable"}
    assert statuses[-1]["latency_ms"]["model"]["p50"] > 0
    # the 50 Hz odometry's latency from its sample's arrival, and from its stamp (a real-time
    # figure: at 4x the device clock outruns the wall clock the stamps follow)
    latency = statuses[-1]["latency_ms"]
    assert latency["odometry"]["p50"] > 0 and isinstance(latency["odometry_from_stamp"]["p50"], float)
    memory = statuses[-1]["memory"]
    assert 0 < memory["rss_mb"] <= memory["peak_rss_mb"]
    if memory["heap_in_use_mb"] is not None:  # glibc 2.33 or later: malloc's own account
        assert 0 < memory["heap_in_use_mb"] < memory["rss_mb"] and memory["heap_free_mb"] >= 0
    assert memory["python_blocks"] > 10_000
    assert 0 < memory["rss_file_mb"] < memory["rss_mb"]  # the interpreter's and the libraries' pages
    cpu = statuses[-1]["cpu_ms_per_window"]  # the model's steps and the rest of the process
    assert cpu["model"] > 0 and cpu["pipeline"] > 0

    # Live and replay agree on every window before the gap.
    model = VelocityModel(load_bundle(tiny_bundle))
    replay = track_windows(model, wire_samples(read_recording(recording_dir)))
    live = [t for t in tracks if t["seq"] < reset_seq]
    assert len(live) >= 8
    for track in live:
        window = replay[track["seq"]]
        np.testing.assert_allclose(track["t"], window.t_s, atol=1e-6)
        np.testing.assert_allclose(np.column_stack([track["x"], track["y"]]), window.pos_m, atol=1e-4)

    # Records on disk: a pose line per window, every sample's pose (a TUM file for evo), telemetry with a stop note.
    pose_lines = read_json_lines(logs, "poses")
    windows = len(pose_lines)
    assert [p["seq"] for p in pose_lines] == list(range(windows)) and windows >= max(21, tracks[-1]["seq"] + 1)  # 20 s, the stall, one after
    assert pose_lines[-1]["schema"] == "neurit.pose/2"
    tum_cmd = subprocess.run(python("edge.cli", "tum", "--log-dir", str(logs), str(tmp_path / "run.tum")), capture_output=True, text=True)
    assert tum_cmd.returncode == 0, tum_cmd.stderr
    tum = np.loadtxt(tmp_path / "run.tum")
    assert tum.shape == (200 * len(pose_lines), 8)
    for track in tracks[-3:]:  # what was published is what was recorded
        rows = tum[200 * track["seq"] : 200 * (track["seq"] + 1)]
        np.testing.assert_allclose(rows[:, 1:3], np.column_stack([track["x"], track["y"]]), atol=1e-3)
    telemetry = read_json_lines(logs, "telemetry")
    assert telemetry[0]["event"] == "start" and telemetry[-1]["event"] == "stop"
    per_window = [t for t in telemetry if "e2e_ms" in t]
    assert all(t["e2e_ms"] >= t["model_ms"] for t in per_window)
    assert {"preprocess_ms", "model_ms", "publish_ms", "e2e_ms", "power"} <= per_window[0].keys()

    # The raw bytes it read import as the recording the device streamed, from its first sample.
    captures = sorted(logs.glob("capture-*.bin"))
    assert len(captures) == 1 and telemetry[0]["capture"] == str(captures[0])
    captured = import_recording("ch110", captures[0])
    original = read_recording(recording_dir)
    assert len(captured) >= 200 * windows
    np.testing.assert_allclose(captured.t_s, original.t_s[: len(captured)], atol=1e-6)
    before_stall = 20 * 200  # the import bridges the 2 s the device did not send, and says so
    np.testing.assert_allclose(captured.gyro_radps[:before_stall], original.gyro_radps[:before_stall], atol=1e-5)

    assert notes[0].startswith("READY=1")
    assert "WATCHDOG=1" in notes and "STOPPING=1" in notes

    # After a clean stop the liveliness token is gone.
    with zenoh.open(zenoh_config("peer", [], [endpoint], False)) as session:
        time.sleep(0.3)
        assert not [r for r in session.liveliness().get("neurit/*/alive", timeout=1.0) if r.ok]


def run_daemon(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(python("edge.cli", "run", *args), capture_output=True, text=True, timeout=60, cwd=cwd)


@pytest.mark.parametrize(
    "toml,message",
    [
        ('[serial]\nbawd = 9600\n', "unknown key serial.bawd"),
        ('[serial]\nbaud = "fast"\n', "serial.baud must be an integer"),
        ('[model]\nmode = "tpu"\n', "model.mode must be one of cpu, gpu"),
        ('[radio]\nx = 1\n', "unknown section [radio]"),
        ('[serial\n', "not valid TOML"),
    ],
)
@pytest.mark.e2e
def test_config_errors_name_the_key(tmp_path, toml, message):
    (tmp_path / "edge.toml").write_text(toml)
    result = run_daemon(["--config", "edge.toml"], tmp_path)
    assert result.returncode == 2
    errors = [line for line in result.stderr.splitlines() if "ERROR" in line]
    assert len(errors) == 1 and message in errors[0]
    assert not (tmp_path / "neurit-logs").exists()  # nothing started


@pytest.mark.e2e
def test_a_missing_bundle_is_refused_before_starting(tmp_path, serial_pty):
    result = run_daemon(["--bundle", str(tmp_path / "nope"), "--port", serial_pty], tmp_path)
    assert result.returncode == 2 and "model.bundle" in result.stderr and "does not exist" in result.stderr
    assert not (tmp_path / "neurit-logs").exists()


@pytest.mark.e2e
def test_run_waits_for_a_port_that_appears_after_it_starts(tmp_path, tiny_bundle, tiny_dataset):
    """A USB adapter enumerates after boot: run waits for it (check, the health check, refuses)."""
    link = tmp_path / "ttyUSB9"
    check = subprocess.run(python("edge.cli", "check", "--bundle", str(tiny_bundle), "--port", str(link)),
                           capture_output=True, text=True, timeout=60)
    assert check.returncode == 2 and "serial.port" in check.stderr and "does not exist" in check.stderr
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    daemon = subprocess.Popen(python("edge.cli", "run", "--bundle", str(tiny_bundle), "--port", str(link), "--robot-id", "r8",
                                     "--listen", endpoint, "--log-dir", str(tmp_path / "logs")),
                              stderr=open(tmp_path / "daemon.log", "w"))
    emulator = None
    try:
        wait_for(lambda: "does not exist yet: waiting for the device" in (tmp_path / "daemon.log").read_text(), 60,
                 "the daemon to wait for its port")
        assert daemon.poll() is None
        emulator = subprocess.Popen(python("firmware_io.cli", "emulate", "--recording", str(list_sequences(tiny_dataset, "val")[0]),
                                           "--link", str(link), "--speed", "2"), stderr=subprocess.DEVNULL)
        statuses = statuses_until(endpoint, lambda got: got[-1]["windows"] >= 2, 60)
    finally:
        for process in (daemon, *([emulator] if emulator else [])):
            stop_process(process)
    assert statuses[-1]["windows"] >= 2


@pytest.mark.e2e
def test_gpu_mode_without_gpu_is_a_clear_error(tmp_path, tiny_bundle, serial_pty):
    result = run_daemon(["--bundle", str(tiny_bundle), "--port", serial_pty, "--mode", "gpu"], tmp_path)
    assert result.returncode == 2 and "neither TensorRT nor CUDA" in result.stderr


@pytest.mark.e2e
def test_replay_cli(tiny_bundle, tiny_dataset, tmp_path):
    seq = list_sequences(tiny_dataset, "test-seen")[0]
    cmd = python("edge.cli", "replay", "--bundle", str(tiny_bundle), "--recording", str(seq), "--out", str(tmp_path / "out"))
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    metrics = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert {"ate_m", "rte_m", "pde", "aye", "course_rmse_deg"} <= metrics.keys() and metrics["alignment"] == "anchor"
    assert (tmp_path / "out" / "trajectory.png").read_bytes()[:4] == b"\x89PNG"
    assert np.loadtxt(tmp_path / "out" / "trajectory.tum").shape[1] == 8
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and "already holds a replay" in again.stderr
    fused = subprocess.run(cmd[:-1] + [str(tmp_path / "fused"), "--direction", "fused"], capture_output=True, text=True, timeout=120)
    assert fused.returncode == 0, fused.stderr
    plain, filtered = (np.loadtxt(tmp_path / d / "trajectory.tum") for d in ("out", "fused"))
    assert plain.shape == filtered.shape and not np.allclose(plain[:, 1:3], filtered[:, 1:3])  # the filter's track, not the plain one


def test_publishing_does_not_wait_for_a_slow_subscriber(tiny_bundle, tiny_dataset):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    model = VelocityModel(load_bundle(tiny_bundle))
    windows = track_windows(model, wire_samples(read_recording(list_sequences(tiny_dataset, "val")[0])))
    received = []

    def slow(sample):
        received.append(1)
        time.sleep(0.2)  # a subscriber far slower than the publisher

    with Publisher("slow", zenoh_config("peer", [endpoint], [], False)) as publisher:
        with zenoh.open(zenoh_config("peer", [], [endpoint], False)) as session:
            sub = session.declare_subscriber("neurit/slow/track", slow)
            wait_for_route(publisher.session, session, "neurit/slow/probe")
            for _ in range(5):
                for window in windows:
                    publisher.window(window)
            published_all = len(received)
            sub.undeclare()
    # 5 x 40 windows went out while the slow subscriber had taken only a few of them.
    assert len(windows) * 5 >= 150 and 1 <= published_all < 20


def zenoh_shared_memory_maps() -> int:
    return sum(line.endswith(".zenoh") for line in Path("/proc/self/maps").read_text().splitlines())


@pytest.mark.parametrize("shared_memory", [False, True])
def test_zenoh_maps_shared_memory_only_when_asked_for(shared_memory):
    """Zenoh's shared-memory transport puts messages over 3 kB (a track is 9 kB) through
    pools each session maps (27 MB resident in the daemon); ``zenoh.shared_memory`` is off
    by default and tracks still arrive whole. A put may be dropped under congestion (once in
    a busy suite run, 2026-12-20), so the sender keeps putting until 20 have arrived."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    before = zenoh_shared_memory_maps()
    received: list[int] = []
    with zenoh.open(zenoh_config("peer", [endpoint], [], False, "", shared_memory)) as daemon_side, \
            zenoh.open(zenoh_config("peer", [], [endpoint], False, "", shared_memory)) as listener:
        sub = listener.declare_subscriber("neurit/shm/track", lambda sample: received.append(len(sample.payload.to_bytes())))
        publisher = daemon_side.declare_publisher("neurit/shm/track")
        wait_for_route(daemon_side, listener, "neurit/shm/probe")
        deadline = time.monotonic() + 10
        while len(received) < 20:
            assert time.monotonic() < deadline, f"{len(received)} of 20 tracks arrived within 10 s"
            publisher.put(b"x" * 9000)
            time.sleep(0.01)
        mapped = zenoh_shared_memory_maps() - before
        sub.undeclare()
    assert set(received) == {9000}
    assert (mapped > 0) == shared_memory


@pytest.mark.e2e
def test_check_says_whether_run_would_start(tmp_path, tiny_bundle, serial_pty):
    ok = subprocess.run(python("edge.cli", "check", "--bundle", str(tiny_bundle), "--port", serial_pty),
                        capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    report = json.loads(ok.stdout)
    assert report["ok"] and report["providers"] == ["CPUExecutionProvider"]
    assert report["sha256"] == json.loads((tiny_bundle / "manifest.json").read_text())["model"]["sha256"]
    missing = subprocess.run(python("edge.cli", "check", "--bundle", str(tiny_bundle), "--port", str(tmp_path / "ttyUSB7")),
                             capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert missing.returncode == 2 and "serial.port" in missing.stderr and not missing.stdout


@pytest.mark.e2e
def test_check_hears_the_device_names_its_packet_and_the_fix_that_then_works(tmp_path, tiny_bundle, tiny_dataset):
    """An AT-firmware CH110 set to HI83: ``check --device`` exits 3 naming the packet and the
    command; that command, run as the line says, sets 0x91, and check then reports the device's
    samples and rate. A device at 100 Hz fails as run fails, with run's line; without --device
    the port is not opened at all."""
    recording_dir = list_sequences(tiny_dataset, "test-unseen")[0]
    harness = Harness(tmp_path, robot_id="r8")
    config = harness.write_config(tiny_bundle)
    check = python("edge.cli", "check", "--config", str(config), "--device")
    with harness:
        emulator = harness.start_emulator(recording_dir, "--firmware", "at", "--packet", "83", "--speed", "1")
        refused = subprocess.run(check, capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert refused.returncode == 3 and not refused.stdout, refused.stderr
        line = refused.stderr.strip().splitlines()[-1]
        assert line.endswith(f"serial {harness.link}: the device sends HI83 (tag 0x83) frames, which carry no sample this "
                             f"decoder reads: set it to 0x91 with `neurit-ch110 configure --port {harness.link} --packets 91` "
                             "(AT+SETPTL=91)"), line
        fix = re.search(r"`neurit-ch110 (configure [^`]+)`", line).group(1).split()
        assert subprocess.run(python("firmware_io.cli", *fix), capture_output=True, timeout=60).returncode == 0
        heard = subprocess.run(check, capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert heard.returncode == 0, heard.stderr
        device = json.loads(heard.stdout)["device"]
        assert device["samples"] >= 300 and device["rejected_packets"] == {} and device["rate_hz"] == pytest.approx(200, rel=0.01)
        stop_process(emulator)
        harness.wait(lambda: not harness.link.exists(), 10, "the first device gone")
        harness.start_emulator(recording_dir, "--rate", "100")
        slow = subprocess.run(check, capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert slow.returncode == 3 and "stream does not match the bundle: the IMU streams at 100 Hz but the bundle " \
            "expects 200 Hz" in slow.stderr
        without = subprocess.run(check[:-1], capture_output=True, text=True, timeout=60, cwd=tmp_path)
        assert without.returncode == 0 and "device" not in json.loads(without.stdout)


def daemon_with_emulator(tmp_path, tiny_bundle, recording_dir, faults: str, config: dict | None = None, speed: str = "2",
                         env_extra: dict | None = None) -> Harness:
    """An emulated CH110 with ``faults`` and a daemon reading it (``config``: tables added to
    its edge.toml), in a harness that stops both when the block ends."""
    harness = Harness(tmp_path, robot_id="r8")
    harness.write_config(tiny_bundle, zenoh={"status_interval_s": 0.25}, **(config or {}))
    harness.start_emulator(recording_dir, "--speed", speed, "--faults", faults)
    harness.start_daemon(env=env_extra)
    return harness


def statuses_over(endpoint: str, seconds: float) -> list[dict]:
    received: list[dict] = []
    with zenoh.open(zenoh_config("peer", [], [endpoint], False)) as session:
        sub = session.declare_subscriber("neurit/r8/status", lambda s: received.append(json.loads(s.payload.to_bytes())))
        time.sleep(seconds)
        sub.undeclare()
    return received


def statuses_until(endpoint: str, done, timeout_s: float) -> list[dict]:
    """The daemon's statuses from now until ``done(statuses)``; the test fails after ``timeout_s``."""
    received: list[dict] = []
    with zenoh.open(zenoh_config("peer", [], [endpoint], False)) as session:
        sub = session.declare_subscriber("neurit/r8/status", lambda s: received.append(json.loads(s.payload.to_bytes())))
        wait_for(lambda: received and done(list(received)), timeout_s, "the daemon's statuses to show it")
        sub.undeclare()
    return received


@pytest.mark.e2e
def test_a_device_that_goes_silent_is_switched_on_again(tmp_path, tiny_bundle, tiny_dataset):
    """The device's output goes off 12 s in (as after a power cycle with a saved disabled
    configuration; the daemon has started by then): the daemon notices within
    serial.stall_s, enables it, and tracks on."""
    recording_dir = list_sequences(tiny_dataset, "test-unseen")[0]
    with daemon_with_emulator(tmp_path, tiny_bundle, recording_dir, "mute=12", speed="1") as harness:
        statuses = statuses_until(harness.endpoint, lambda got: got[-1]["pipeline"]["state_resets"] >= 1
                                  and not got[-1]["serial"]["stalled"] and got[-1]["windows"] >= 10, 120)
    log_text = (tmp_path / "daemon.log").read_text()
    assert "connected but no frames" in log_text and "frames again" in log_text
    last = statuses[-1]
    assert last["serial"]["stalls"] == 1 and last["serial"]["restarts"] >= 1 and not last["serial"]["stalled"]
    gap_s = float(re.search(r"stream reset \(gap of ([0-9.]+) s\)", log_text).group(1))
    assert gap_s < 3.0  # device time lost from going silent to streaming again
    assert last["windows"] >= 10 and last["pipeline"]["state_resets"] == 1


@pytest.mark.e2e
def test_without_windows_the_watchdog_pings_stop(tmp_path, tiny_bundle, tiny_dataset, notify_socket):
    recording_dir = list_sequences(tiny_dataset, "test-unseen")[0]
    sock_path, notes = notify_socket
    with daemon_with_emulator(tmp_path, tiny_bundle, recording_dir, "mute=3",
                              config={"serial": {"restart_stalled": False}, "pipeline": {"window_timeout_s": 2.0}},
                              speed="1", env_extra={"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "1000000"}) as harness:
        wait_for(lambda: "no window for" in harness.log("daemon"), 30, "the watchdog to stop")
        pings = notes.count("WATCHDOG=1")
        time.sleep(2.0)
        assert notes.count("WATCHDOG=1") == pings and pings > 0  # systemd would restart it now
        assert harness.processes["daemon"].poll() is None  # it is systemd's call, not the daemon's


@pytest.mark.parametrize("added", [1, 2, 7, 10, 23])
def test_latency_percentiles_are_numpy_s_over_the_last_values(added):
    from edge.service.tracking_loop import LatencyWindow

    values = np.random.default_rng(added).exponential(10.0, added)
    window = LatencyWindow(size=10)
    for value in values:
        window.add(float(value))
    last = values[-10:]
    p50, p99 = np.percentile(last, [50, 99])
    assert window.percentiles() == {"p50": round(float(p50), 3), "p99": round(float(p99), 3), "max": round(float(last.max()), 3)}
    assert window.count == added


def test_latency_percentiles_of_nothing_are_none():
    from edge.service.tracking_loop import LatencyWindow

    assert LatencyWindow().percentiles() == {"p50": None, "p99": None, "max": None}


@pytest.mark.e2e
def test_the_daemon_sends_statuses_at_its_configured_interval(tmp_path, tiny_bundle, tiny_dataset):
    """``zenoh.status_interval_s`` (0.25 s here) reaches the loop's cadence: statuses come
    about that often, never more often (test_cadence holds the cadence itself to its bounds,
    in simulated time; a busy machine can only make the live ones later)."""
    recording_dir = list_sequences(tiny_dataset, "test-unseen")[0]
    with daemon_with_emulator(tmp_path, tiny_bundle, recording_dir, "", speed="1") as harness:
        wait_for(lambda: statuses_over(harness.endpoint, 0.6), 30, "a first status")
        statuses = statuses_over(harness.endpoint, 6.0)
    uptime_s = np.array([s["uptime_s"] for s in statuses])
    gaps_s = np.diff(uptime_s)
    assert statuses[-1]["windows"] > statuses[0]["windows"]
    assert 0.2 <= gaps_s.mean() <= 0.5 and (gaps_s > 0).all()


@pytest.mark.e2e
@pytest.mark.parametrize("configure", [False, True])
def test_another_device_after_a_reconnect_is_checked_as_at_start(tmp_path, tiny_bundle, tiny_dataset, configure):
    """The device at the port is replaced by one streaming at 100 Hz: without serial.configure
    the daemon refuses it with the line it gives at start (exit 3); with it, the daemon sets the
    new device's rate, as at start, and tracks on."""
    recording_dir = list_sequences(tiny_dataset, "test-unseen")[0]
    harness = Harness(tmp_path, robot_id="r8")
    harness.write_config(tiny_bundle, zenoh={"status_interval_s": 0.25}, serial={"configure": configure})
    with harness:
        first = harness.start_emulator(recording_dir, "--speed", "2")
        daemon = harness.start_daemon()
        statuses_until(harness.endpoint, lambda got: got[-1]["windows"] >= 2, 60)
        stop_process(first)
        harness.wait(lambda: not harness.link.exists(), 10, "the first device gone")
        harness.start_emulator(recording_dir, "--speed", "2", "--rate", "100")
        if configure:
            statuses = statuses_until(harness.endpoint, lambda got: got[-1]["serial"]["reconnects"] >= 1
                                      and got[-1]["windows"] >= 4, 60)
            before = statuses[-1]["windows"]
            statuses = statuses_until(harness.endpoint, lambda got: got[-1]["windows"] >= before + 2, 60)
            assert daemon.poll() is None and statuses[-1]["pipeline"]["state_resets"] >= 1
        else:
            harness.wait(lambda: daemon.poll() is not None, 60, "the daemon to refuse the new device")
    log_text = (tmp_path / "daemon.log").read_text()
    if configure:
        assert "the IMU streams at" not in log_text
    else:
        assert daemon.returncode == 3, log_text
        assert "stream does not match the bundle: the IMU streams at 100 Hz but the bundle expects 200 Hz" in log_text


def test_a_loop_behind_its_stream_sheds_the_extras_but_not_the_windows(tiny_bundle, caplog):
    """Bytes that arrived 2 s before the loop decodes them: the 50 Hz odometry's poses and the
    IMU samples are skipped (counted, logged), the windows go out; bytes on time again (within
    0.1 s) end the episode."""
    from conftest import synthetic_recording
    from edge.offline.profile import FreeModel
    from edge.service.tracking_loop import TrackingLoop
    from edge.tracking.highrate import HighRateOdometry
    from edge.tracking.pipeline import Tracker
    from edge.transport.sink import Sink
    from firmware_io.protocol import encode_imusol_frames
    from firmware_io.recording import to_samples

    class Counting(Sink):
        def __init__(self) -> None:
            self.counts = {"window": 0, "odometry": 0, "imu": 0}

        def window(self, result, stamp_ns):
            self.counts["window"] += 1

        def odometry(self, pose, stamp_ns):
            self.counts["odometry"] += 1

        def imu(self, samples, stamps_ns):
            self.counts["imu"] += 1

    bundle = load_bundle(tiny_bundle)
    recording = synthetic_recording(seconds=6.0, magnetometer=bundle.features.magnetometer)
    data = encode_imusol_frames(to_samples(recording), np.rint(recording.t_s * 1000).astype(np.int64))
    sink = Counting()
    loop = TrackingLoop(Tracker(FreeModel(bundle.features)), [sink], odometry=HighRateOdometry(50, bundle.rate_hz))
    seen = []
    with caplog.at_level("WARNING", logger="neurit-edge"):
        for second, late_s in enumerate([0.0, 0.0, 2.0, 2.0, 0.0, 0.0]):
            for tenth in range(10):
                frames = data[(second * 200 + tenth * 20) * 82 : (second * 200 + tenth * 20 + 20) * 82]
                loop.emit(loop.decode(frames, time.monotonic() - late_s) + loop.poll())
            seen.append(dict(sink.counts))
    loop.finish()
    odometry_per_second = np.diff([0] + [c["odometry"] for c in seen])
    imu_per_second = np.diff([0] + [c["imu"] for c in seen])
    assert list(odometry_per_second[[1, 4, 5]]) == [50, 50, 50] and list(odometry_per_second[[2, 3]]) == [0, 0]
    assert list(imu_per_second) == [10, 10, 0, 0, 10, 10]
    assert sink.counts["window"] == 6
    load = loop.counters()["load"]
    assert load == {"shedding": False, "episodes": 1, "odometry_shed": 100, "imu_batches_shed": 20, "lag_s_max": load["lag_s_max"]}
    assert 2.0 <= load["lag_s_max"] < 3.0
    warned = " ".join(r.getMessage() for r in caplog.records)
    assert "behind the stream by 2.0 s" in warned and "caught up with the stream: 100 odometry poses and 20 IMU batches" in warned


def test_frames_of_a_packet_the_decoder_does_not_read_are_named_once_with_the_fix(tiny_bundle, caplog):
    """A device set to HI83 (or any packet without what tracking reads): status counts its
    frames by packet name, and the log says once which packet it is and the command that
    sets 0x91."""
    from edge.offline.profile import FreeModel
    from edge.service.tracking_loop import TrackingLoop
    from edge.tracking.pipeline import Tracker
    from firmware_io.protocol import encode_frame

    loop = TrackingLoop(Tracker(FreeModel(load_bundle(tiny_bundle).features)), [])
    hi83 = encode_frame(bytes([0x83]) + bytes(range(60)))
    with caplog.at_level("WARNING", logger="neurit-edge"):
        for _ in range(3):
            loop.decode(hi83 * 5, time.monotonic())
    assert loop.counters()["decoder"]["rejected_packets"] == {"HI83": 15}
    named = [r.getMessage() for r in caplog.records if "carry no sample" in r.getMessage()]
    assert named == ["the device sends HI83 (tag 0x83) frames, which carry no sample this decoder reads: set it to 0x91 "
                     "with `neurit-ch110 configure --port PORT --packets 91` (AT+SETPTL=91)"]
