"""The daemon live on an emulated CH110: a real pty at the device's real rate, Zenoh on
loopback, and the daemon's own status messages as the measure."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import zenoh

from edge.transport.publish import zenoh_config


def live_statuses(bundle_dir: Path, sequence: Path, seconds: float, config: str = "") -> list[dict]:
    """Every status the daemon published over ``seconds`` of ``sequence`` streamed in real
    time; ``config`` is TOML added to the daemon's configuration (its own tables)."""
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        link, port = tmp / "ch110", 17447 + os.getpid() % 1000
        endpoint = f"tcp/127.0.0.1:{port}"
        (tmp / "edge.toml").write_text(
            f'[serial]\nport = "{link}"\n\n[model]\nbundle = "{bundle_dir}"\n\n'
            f'[zenoh]\nrobot_id = "bench"\nlisten = ["{endpoint}"]\nmulticast_scouting = false\n\n'
            f'[records]\nlog_dir = "{tmp / "logs"}"\n\n{config}\n')
        emulator = subprocess.Popen([sys.executable, "-m", "firmware_io.cli", "emulate", "--recording", str(sequence), "--link", str(link)],
                                    stderr=subprocess.DEVNULL)
        while not os.path.lexists(link):
            time.sleep(0.05)
        daemon = subprocess.Popen([sys.executable, "-m", "edge.cli", "run", "--config", str(tmp / "edge.toml")], stderr=subprocess.DEVNULL)
        statuses: list[dict] = []
        try:
            with zenoh.open(zenoh_config("peer", [], [endpoint], False)) as session:
                sub = session.declare_subscriber("neurit/bench/status", lambda s: statuses.append(json.loads(s.payload.to_bytes())))
                time.sleep(seconds)
                sub.undeclare()
        finally:
            daemon.terminate()
            daemon.wait(20)
            emulator.terminate()
            emulator.wait(10)
    if not statuses:
        raise RuntimeError("no status from the daemon")
    return statuses
