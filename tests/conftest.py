"""Shared fixtures: small synthetic recordings in the reference layout, free ports, a
capture recorded from the emulator, and waits for events with deadlines (a busy machine
makes things later, never a test wrong)."""
from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, TypeVar

# make test runs two workers on the machine's cores: torch's and OpenBLAS's thread pools,
# each sized to every core and spinning while they wait, would oversubscribe them. Set
# before numpy and torch start their pools; the processes the tests start inherit it.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import zenoh  # noqa: E402
import pytest  # noqa: E402

from edge.offline.harness import free_port  # noqa: E402,F401 (the tests' free ports)
from firmware_io.recording import GroundTruth, Recording, write_recording  # noqa: E402


def synthetic_recording(seconds: float = 4.0, rate_hz: float = 200.0, seed: int = 0, magnetometer: bool = True) -> Recording:
    """A robot turning slowly on a circle: enough structure to check values end to end."""
    rng = np.random.default_rng(seed)
    n = int(seconds * rate_hz)
    t = np.arange(n) / rate_hz
    yaw = 0.3 * t
    quat = np.column_stack([np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)])
    gyro = np.column_stack([0.01 * rng.standard_normal(n), 0.01 * rng.standard_normal(n), np.full(n, 0.3)])
    acc = np.column_stack([0.1 * np.sin(t), 0.3 * 0.5 * np.ones(n), np.full(n, 9.80665)])
    mag = np.column_stack([20 * np.cos(yaw), -20 * np.sin(yaw), np.full(n, -40.0)]) if magnetometer else np.full((n, 3), np.nan)
    pos = np.column_stack([0.5 * np.sin(yaw) / 0.3, 0.5 * (1 - np.cos(yaw)) / 0.3, np.zeros(n)])
    return Recording(
        t_s=t, gyro_radps=gyro, acc_mps2=acc, mag_uT=mag, quat_wxyz=quat,
        groundtruth=GroundTruth(t_s=t, pos_m=pos, quat_wxyz=quat),
        info={"rate_hz": rate_hz, "source": "tests.synthetic", "seed": seed},
    )


@pytest.fixture
def recording_dir(tmp_path):
    return write_recording(tmp_path / "seq", synthetic_recording())


@pytest.fixture
def serial_pty():
    """A real terminal device standing in for the IMU's port: a pty whose other end is
    held open and silent."""
    controller, device = os.openpty()
    yield os.ttyname(device)
    os.close(device)
    os.close(controller)


T = TypeVar("T")


def wait_for(predicate: Callable[[], T], timeout_s: float, what: str) -> T:
    """``predicate()``'s first truthy value, polled until ``timeout_s``; else the test fails naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def wait_for_route(sender, receiver, key: str, timeout_s: float = 60.0) -> None:
    """Until a put on ``key`` from the Zenoh session ``sender`` reaches ``receiver``: puts
    before the peers have exchanged their declarations are lost. A subscriber that
    ``receiver`` declared before this call is routed once this returns."""
    arrived = threading.Event()
    probe = receiver.declare_subscriber(key, lambda sample: arrived.set())
    try:
        deadline = time.monotonic() + timeout_s
        while not arrived.is_set():
            assert time.monotonic() < deadline, f"no route for {key} within {timeout_s:g} s"
            sender.put(key, b"probe")
            arrived.wait(0.05)
    finally:
        probe.undeclare()


def wait_matched(publisher, timeout_s: float = 60.0) -> None:
    """Until a subscriber somewhere matches a Zenoh ``publisher`` (a watcher in another process has subscribed)."""
    wait_for(lambda: publisher.matching_status.matching, timeout_s, f"a subscriber to {publisher.key_expr}")


class OutputLines:
    """The lines a child process writes to a pipe, collected on a thread as they come."""

    def __init__(self, pipe: IO[str]) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._collect, args=(pipe,), daemon=True)
        self._thread.start()

    def _collect(self, pipe: IO[str]) -> None:
        for line in pipe:
            self.lines.append(line)

    def wait_for(self, predicate: Callable[[list[str]], bool], timeout_s: float, what: str) -> list[str]:
        wait_for(lambda: predicate(list(self.lines)), timeout_s, what)
        return list(self.lines)

    def join(self, timeout_s: float = 30.0) -> list[str]:
        """Every line, once the pipe closed (the process exited)."""
        self._thread.join(timeout_s)
        return list(self.lines)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """The simulator's tiny preset, generated once per test session."""
    from sim.generate import generate_dataset

    root = tmp_path_factory.mktemp("tiny-dataset")
    generate_dataset("tiny", root, seed=5, jobs=2)
    return root


@pytest.fixture(scope="session")
def tiny_run(tiny_dataset, tmp_path_factory):
    """A tiny TF-BRT trained for a few seconds on it, in fp32 (``auto`` would pick by the CPU)."""
    from export.train import main as train_main

    out = tmp_path_factory.mktemp("tiny-run") / "run"
    assert train_main(["--data", str(tiny_dataset), "--config", "tiny", "--out", str(out), "--epochs", "3", "--seed", "1",
                       "--precision", "fp32"]) == 0
    return out


@pytest.fixture(scope="session")
def tiny_bundle(tiny_run, tiny_dataset, tmp_path_factory):
    from export.onnx_export import export_bundle

    out = tmp_path_factory.mktemp("tiny-bundle") / "bundle"
    export_bundle(tiny_run / "best.pt", out, data=tiny_dataset)
    return out


MCAP_START, MCAP_START_NS = "2026-12-21T09:00:00Z", 1_797_843_600 * 10**9  # the replay's first sample, on the wall clock


@pytest.fixture(scope="session")
def replay_mcap(tiny_bundle, tiny_dataset, tmp_path_factory) -> tuple[Path, Path]:
    """``neurit-edge replay --mcap`` of the first test-unseen recording, as a user runs it:
    (the recording's directory, the MCAP file)."""
    from firmware_io.recording import list_sequences

    sequence = list_sequences(tiny_dataset, "test-unseen")[0]
    work = tmp_path_factory.mktemp("replay-mcap")
    done = subprocess.run([sys.executable, "-m", "edge.cli", "replay", "--bundle", str(tiny_bundle), "--recording", str(sequence),
                           "--out", str(work / "out"), "--mcap", str(work / "replay.mcap"), "--mcap-start", MCAP_START],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    return sequence, work / "replay.mcap"


def record_from_emulator(sequence: Path, link: Path, capture: Path, record_s: float, *emulate_args: str,
                         stop_emulator: bool = True) -> str:
    """``neurit-ch110 emulate`` a recording on a pseudo-terminal and ``neurit-ch110 record`` it
    for ``record_s``, as a user would; then stop the emulator (or wait for it to finish its
    recording). Returns the emulator's stderr; asserts both exit cleanly."""
    cli = [sys.executable, "-m", "firmware_io.cli"]
    emulate = subprocess.Popen([*cli, "emulate", "--recording", str(sequence), "--link", str(link), *emulate_args],
                               stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 10
        while not os.path.lexists(link) and time.monotonic() < deadline:
            time.sleep(0.02)
        record = subprocess.run([*cli, "record", "--port", str(link), "--out", str(capture), "--duration", str(record_s)],
                                capture_output=True, text=True, timeout=60)
        assert record.returncode == 0, record.stderr
    finally:
        if stop_emulator:
            emulate.terminate()
        _, err = emulate.communicate(timeout=30)
    assert emulate.returncode == 0, err
    return err


class Claimant:
    """A session that claims a robot id as a daemon does: the liveliness token and a
    ``neurit.claim/1`` answer naming ``source``, from a thread of its own."""

    def __init__(self, session: zenoh.Session, robot: str, source: str) -> None:
        from edge.transport.publish import claim_message, encode

        self.token = session.liveliness().declare_token(f"neurit/{robot}/alive")
        self.queryable = session.declare_queryable(f"neurit/{robot}/alive", handler=zenoh.handlers.FifoChannel(16))
        self.answer, self.key = encode(claim_message(robot, source)), f"neurit/{robot}/alive"
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._answer, daemon=True)
        self.thread.start()

    def _answer(self) -> None:
        while not self.stop.is_set():
            if (query := self.queryable.try_recv()) is None:
                time.sleep(0.01)
                continue
            with query:
                query.reply(self.key, self.answer)

    def close(self) -> None:
        self.stop.set()
        self.thread.join()
        self.queryable.undeclare()
        self.token.undeclare()
