"""The daemon live on an emulated CH110: a real pty at the device's real rate, Zenoh on
loopback, and the daemon's own status messages as the measure."""
from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import zenoh

from edge.offline.harness import Harness
from edge.transport.publish import zenoh_config


IN_WORK = "<work>"  # in a config value: the run's own temporary directory (an MCAP file there)


def live_statuses(bundle_dir: Path, sequence: Path, seconds: float, config: dict[str, dict] | None = None) -> list[dict]:
    """Every status the daemon published over ``seconds`` of ``sequence`` streamed in real
    time; ``config`` adds tables and keys to the daemon's configuration (``IN_WORK`` in a
    string value stands for the run's temporary directory)."""
    statuses: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp, Harness(Path(tmp), robot_id="bench") as harness:
        tables = {section: {key: value.replace(IN_WORK, tmp) if isinstance(value, str) else value for key, value in keys.items()}
                  for section, keys in (config or {}).items()}
        harness.write_config(bundle_dir, **tables)
        harness.start_emulator(sequence)
        harness.start_daemon()
        with zenoh.open(zenoh_config("peer", [], [harness.endpoint], False)) as session:
            sub = session.declare_subscriber("neurit/bench/status", lambda s: statuses.append(json.loads(s.payload.to_bytes())))
            time.sleep(seconds)
            sub.undeclare()
    if not statuses:
        raise RuntimeError("no status from the daemon")
    return statuses
