"""The product's processes started on one machine, as a robot runs them: a CH110 emulated on a
pseudo-terminal, the daemon reading it, a watcher subscribing over Zenoh on loopback, and
the ``edge.toml`` that joins them. ``make demo``, the live benchmarks and the end-to-end
tests start them here.

    with Harness(work, robot_id="demo") as harness:
        harness.write_config(bundle, records={"capture": True})
        harness.start_emulator(recording, "--speed", "4", "--start-disabled")
        harness.start_watcher("--tracks")
        harness.start_daemon()
        ...
        harness.stop("daemon")

Each process writes its stderr to ``<work>/<name>.log``; the watcher's messages go to
``<work>/watch.jsonl`` (``messages`` reads them back). Leaving the block stops whatever is
still running, the last started first.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from edge.service.config import toml_text

STOP_TIMEOUT_S = 15.0


class HarnessError(RuntimeError):
    pass


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def read_messages(path: Path, schema: str = "") -> list[dict]:
    """The JSON lines of ``path`` whose schema starts with ``schema``; a line cut short by a
    process still writing is skipped."""
    messages = []
    for line in path.read_text().splitlines() if path.exists() else []:
        try:
            message = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(message, dict) and str(message.get("schema", "")).startswith(schema):
            messages.append(message)
    return messages


def stop_process(process: subprocess.Popen, timeout_s: float = STOP_TIMEOUT_S) -> int:
    """SIGTERM, as systemd stops the daemon; SIGKILL after ``timeout_s``. The exit code."""
    if process.poll() is None:
        process.send_signal(signal.SIGTERM)
    try:
        return process.wait(timeout_s)
    except subprocess.TimeoutExpired:
        process.kill()
        return process.wait()


class Harness:
    def __init__(self, work: Path, robot_id: str = "demo", link: Path | None = None) -> None:
        """``link``: where the emulator's pty link goes (default ``<work>/ch110``), e.g. inside
        a board's root file system."""
        self.work = Path(work)
        self.work.mkdir(parents=True, exist_ok=True)
        self.robot_id = robot_id
        self.link = Path(link) if link is not None else self.work / "ch110"
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.config = self.work / "edge.toml"
        self.log_dir = self.work / "logs"
        self.watch_path = self.work / "watch.jsonl"
        self.processes: dict[str, subprocess.Popen] = {}
        self._files: list = []

    def write_config(self, bundle: Path, **tables: dict) -> Path:
        """The daemon's ``edge.toml``: the emulator's pty, ``bundle``, this robot id listening on
        the harness's endpoint without multicast, records under ``<work>/logs``; ``tables``
        add keys or override these (``records={"capture": True}``)."""
        config = {"serial": {"port": str(self.link)}, "model": {"bundle": str(bundle)},
                  "zenoh": {"robot_id": self.robot_id, "listen": [self.endpoint], "multicast_scouting": False},
                  "records": {"log_dir": str(self.log_dir)}}
        for section, keys in tables.items():
            config.setdefault(section, {}).update(keys)
        self.config.write_text(toml_text(config))
        return self.config

    def start_emulator(self, recording: Path, *args: str, timeout_s: float = 20.0) -> subprocess.Popen:
        """``firmware_io.cli emulate`` streaming ``recording`` (``args``: its options); returns
        once its pty exists."""
        emulator = self.spawn("emulator", ["firmware_io.cli", "emulate", "--recording", str(recording), "--link", str(self.link), *args])
        self.wait(lambda: os.path.lexists(self.link), timeout_s, "the emulator's pty", emulator)
        return emulator

    def start_watcher(self, *args: str) -> subprocess.Popen:
        """``neurit-edge watch`` for this robot on the endpoint, a JSON line per message."""
        out = open(self.watch_path, "w")
        self._files.append(out)
        return self.spawn("watcher", ["edge.cli", "watch", "--robot", self.robot_id, "--connect", self.endpoint, "--no-multicast",
                                      "--json", *args], stdout=out)

    def start_daemon(self, env: dict[str, str] | None = None, preexec_fn: Callable[[], None] | None = None) -> subprocess.Popen:
        """``neurit-edge run`` on the config; ``env`` adds to the environment."""
        return self.spawn("daemon", ["edge.cli", "run", "--config", str(self.config)], env=env, preexec_fn=preexec_fn)

    def spawn(self, name: str, module_args: list[str], stdout=None, env: dict[str, str] | None = None,
              preexec_fn: Callable[[], None] | None = None) -> subprocess.Popen:
        """``python -m module_args...`` as ``name``, its stderr (and stdout unless given) in ``<name>.log``."""
        err = open(self.work / f"{name}.log", "w")
        self._files.append(err)
        process = subprocess.Popen([sys.executable, "-m", *module_args], stdout=stdout or err, stderr=err, text=True,
                                   env=dict(os.environ, **env) if env else None, preexec_fn=preexec_fn)
        self.processes[name] = process
        return process

    def messages(self, schema: str = "") -> list[dict]:
        """What the watcher received so far, of ``schema`` (a prefix such as ``neurit.pose/``)."""
        return read_messages(self.watch_path, schema)

    def log(self, name: str) -> str:
        path = self.work / f"{name}.log"
        return path.read_text() if path.exists() else ""

    def stop(self, name: str, timeout_s: float = STOP_TIMEOUT_S) -> int:
        return stop_process(self.processes[name], timeout_s)

    @staticmethod
    def wait(predicate: Callable[[], object], timeout_s: float, what: str, process: subprocess.Popen | None = None):
        """``predicate()`` once it is true; HarnessError after ``timeout_s`` or when ``process`` exits first."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if value := predicate():
                return value
            if process is not None and process.poll() is not None:
                raise HarnessError(f"{what}: the process exited ({process.returncode}) first")
            time.sleep(0.05)
        raise HarnessError(f"{what}: not within {timeout_s:g} s")

    def close(self) -> None:
        for process in reversed(list(self.processes.values())):
            stop_process(process)
        for f in self._files:
            f.close()
        self._files.clear()

    def __enter__(self) -> "Harness":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
