"""Zenoh security with the shipped examples: a daemon behind mutual TLS on loopback
publishes only to clients holding a certificate of its CA, and with the ACL example no
peer can put poses under neurit/ through it."""
from __future__ import annotations

import json
import socket
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from conftest import free_port, wait_for
from deploy.certificates import make_ca, make_certificate
from edge.offline.harness import Harness
from edge.transport.publish import POSE_SCHEMA, encode, zenoh_config

pytestmark = pytest.mark.e2e

DEPLOY = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"


@pytest.fixture(scope="module")
def pki(tmp_path_factory) -> Path:
    """The fleet's CA with a daemon and a client certificate, and a stranger's CA and certificate."""
    directory = tmp_path_factory.mktemp("pki")
    make_ca(directory, "ca")
    make_certificate(directory, "daemon", "localhost", "localhost")
    make_certificate(directory, "client", "localhost", "localhost")
    make_ca(directory, "other-ca", common_name="stranger-ca")
    make_certificate(directory, "stranger", "localhost", "localhost", ca="other-ca")
    for name in ("r1", "r2", "operator"):  # the fleet example's: CN = robot id (or the client's name), subjectAltName = the host
        make_certificate(directory, name, name, "localhost")
    return directory


def shipped_mtls(pki: Path, out: Path, cert: str, ca: str = "ca", example: str = "mtls.json5") -> Path:
    """deploy/zenoh/mtls.json5 (or another example) with this test's certificate paths."""
    text = (DEPLOY / example).read_text()
    text = text.replace("/etc/neurit/tls/ca.pem", str(pki / f"{ca}.pem"))
    text = text.replace("/etc/neurit/tls/daemon.pem", str(pki / f"{cert}.pem")).replace("/etc/neurit/tls/daemon.key", str(pki / f"{cert}.key"))
    out.write_text(text)
    return out


def shipped_fleet(pki: Path, out: Path, cert: str) -> Path:
    """deploy/zenoh/fleet.json5 with this test's certificates, its robot1 and robot2 as r1 and r2."""
    text = shipped_mtls(pki, out, cert, example="fleet.json5").read_text().replace("robot1", "r1").replace("robot2", "r2")
    out.write_text(text)
    return out


def start_daemon(tmp_path: Path, tiny_bundle: Path, recording_dir: Path, zenoh_keys: dict) -> Harness:
    """An emulated CH110 and the daemon on it, its [zenoh] table with ``zenoh_keys``."""
    harness = Harness(tmp_path, robot_id="r1")
    harness.write_config(tiny_bundle, zenoh=zenoh_keys)
    harness.start_emulator(recording_dir, "--speed", "2", timeout_s=60)
    harness.start_daemon()
    return harness


def poses_received(config: zenoh.Config, seconds: float, key: str = "neurit/r1/pose", enough: int | None = None) -> list[dict]:
    """What a session with ``config`` receives on ``key`` in ``seconds`` (sooner once ``enough`` came)."""
    received: list[dict] = []
    with zenoh.open(config) as session:
        sub = session.declare_subscriber(key, lambda s: received.append(json.loads(s.payload.to_bytes())))
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline and (enough is None or len(received) < enough):
            time.sleep(0.05)
        sub.undeclare()
    return received


def listening(port: int) -> bool:
    """Whether something accepts TCP connections on 127.0.0.1:``port``."""
    with socket.socket() as probe:
        return probe.connect_ex(("127.0.0.1", port)) == 0


def test_behind_mutual_tls_only_a_client_with_the_fleets_certificate_receives_poses(tmp_path, pki, tiny_bundle, tiny_dataset):
    from firmware_io.recording import list_sequences

    port = free_port()
    endpoint = f"tls/localhost:{port}"
    server = shipped_mtls(pki, tmp_path / "daemon.json5", "daemon")
    with start_daemon(tmp_path, tiny_bundle, list_sequences(tiny_dataset, "test-unseen")[0],
                      {"listen": [endpoint], "config_file": str(server)}) as harness:
        daemon = harness.processes["daemon"]
        # The fleet's client, once the daemon listens (a client's session fails without a router), until its poses come.
        member_config = zenoh_config("client", [], [endpoint], False, str(shipped_mtls(pki, tmp_path / "c.json5", "client")))
        wait_for(lambda: daemon.poll() is not None or listening(port), 60, "the daemon's TLS endpoint")
        assert daemon.poll() is None, (tmp_path / "daemon.log").read_text()
        member = poses_received(member_config, 60.0, enough=2)
        stranger_config = str(shipped_mtls(pki, tmp_path / "s.json5", "stranger", "other-ca"))
        with pytest.raises(zenoh.ZError, match="Unable to connect"):  # a client is refused at the handshake
            poses_received(zenoh_config("client", [], [endpoint], False, stranger_config), 1.0)
        # A peer keeps trying instead of failing; it still receives nothing.
        stranger = poses_received(zenoh_config("peer", [], [endpoint], False, stranger_config), 3.0)
        without_certificate = poses_received(zenoh_config("peer", [], [endpoint], False), 3.0)
        plain_tcp = poses_received(zenoh_config("peer", [], [f"tcp/127.0.0.1:{port}"], False), 3.0)
    assert len(member) >= 2 and all(m["schema"] == POSE_SCHEMA and m["robot"] == "r1" for m in member)
    assert stranger == [] and without_certificate == [] and plain_tcp == []


@pytest.mark.parametrize("mode", ["client", "peer"])
def test_with_the_acl_example_no_peer_puts_poses_through_the_daemon(tmp_path, tiny_bundle, tiny_dataset, mode):
    """In client mode everything goes through the daemon, which drops the forger's puts; in
    peer mode the example's gossip is off, so the daemon never introduces the forger and the
    watcher to each other and they do not link past its access control."""
    from firmware_io.recording import list_sequences

    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    received: list[dict] = []
    with start_daemon(tmp_path, tiny_bundle, list_sequences(tiny_dataset, "test-unseen")[0],
                      {"listen": [endpoint], "config_file": str(DEPLOY / "acl.json5")}) as harness:
        daemon = harness.processes["daemon"]
        wait_for(lambda: daemon.poll() is not None or listening(port), 60, "the daemon's endpoint")
        with zenoh.open(zenoh_config(mode, [], [endpoint], False)) as forger:
            fake = forger.declare_publisher("neurit/r1/pose")
            with zenoh.open(zenoh_config(mode, [], [endpoint], False)) as watcher:
                sub = watcher.declare_subscriber("neurit/r1/pose", lambda s: received.append(json.loads(s.payload.to_bytes())))
                # The daemon's poses reach the watcher: the route a forged pose would take is up.
                wait_for(lambda: received, 60, "the daemon's first pose at the watcher")
                for seq in range(20):
                    fake.put(encode({"schema": POSE_SCHEMA, "robot": "r1", "source": "forger", "seq": 10_000 + seq, "t": 0.0,
                                     "x": 99.0, "y": 99.0, "heading": 0.0, "speed": 0.0, "flags": []}))
                forged_at = len(received)
                wait_for(lambda: len(received) >= forged_at + 2, 60, "the daemon's poses after the forged ones")
                sub.undeclare()
    assert not [m for m in received if m.get("source") == "forger"]


@pytest.mark.parametrize("route", ["through-the-daemon", "direct-link"])
def test_with_the_fleet_example_a_robots_certificate_puts_only_under_its_own_id(tmp_path, pki, tiny_bundle, tiny_dataset, route):
    """Robot r2's certificate, valid in the fleet, cannot forge r1's poses: through the daemon
    (both clients), and linked straight to a listening peer-mode watcher, where only the
    watcher's own copy of the example stands between them. What the forger may send arrives
    on the same route (straight: its poses under its own id; through the daemon, which relays
    no robot's poses but its own: ROS 2 traffic), so the forged poses had a working route."""
    from firmware_io.recording import list_sequences

    port, watcher_port = free_port(), free_port()
    endpoint, watcher_endpoint = f"tls/localhost:{port}", f"tls/localhost:{watcher_port}"
    through = route == "through-the-daemon"
    control_key = "0/chatter" if through else "neurit/r2/pose"
    received: list[dict] = []
    controls: list[bytes] = []
    with start_daemon(tmp_path, tiny_bundle, list_sequences(tiny_dataset, "test-unseen")[0],
                      {"listen": [endpoint], "config_file": str(shipped_fleet(pki, tmp_path / "d.json5", "r1"))}) as harness:
        daemon = harness.processes["daemon"]
        wait_for(lambda: daemon.poll() is not None or listening(port), 60, "the daemon's TLS endpoint")
        assert daemon.poll() is None, (tmp_path / "daemon.log").read_text()
        operator = str(shipped_fleet(pki, tmp_path / "w.json5", "operator"))
        forger_config = str(shipped_fleet(pki, tmp_path / "f.json5", "r2"))
        watcher_config = (zenoh_config("client", [], [endpoint], False, operator) if through
                          else zenoh_config("peer", [watcher_endpoint], [endpoint], False, operator))
        with zenoh.open(watcher_config) as watcher:
            subs = [watcher.declare_subscriber("neurit/r1/pose", lambda s: received.append(json.loads(s.payload.to_bytes()))),
                    watcher.declare_subscriber(control_key, lambda s: controls.append(s.payload.to_bytes()))]
            wait_for(lambda: received, 60, "the daemon's first pose at the watcher")
            forger_session = zenoh_config("client", [], [endpoint], False, forger_config) if through else \
                zenoh_config("peer", [], [watcher_endpoint], False, forger_config)
            with zenoh.open(forger_session) as forger:
                forged, control = forger.declare_publisher("neurit/r1/pose"), forger.declare_publisher(control_key)
                time.sleep(1.0)  # the watcher's subscriptions reach the forger
                for seq in range(20):
                    forged.put(encode({"schema": POSE_SCHEMA, "robot": "r1", "source": "forger", "seq": 10_000 + seq, "t": 0.0,
                                       "x": 99.0, "y": 99.0, "heading": 0.0, "speed": 0.0, "flags": []}))
                    control.put(b"sent by the forger")
                    time.sleep(0.02)
                wait_for(lambda: len(controls) >= 20, 30, f"what the forger may send, on {control_key}")
                daemon_poses = len(received)
                wait_for(lambda: len(received) >= daemon_poses + 2, 60, "the daemon's poses after the forged ones")
            for sub in subs:
                sub.undeclare()
    assert not [m for m in received if m.get("source") == "forger"]


def test_the_certificates_tool_makes_a_fleet_whose_names_are_the_robot_ids(tmp_path):
    """``python -m deploy.certificates`` makes the CA once and a certificate per robot (CN = its
    id) and client, keys private; a second run keeps the CA; bad names are one-line errors."""
    import sys

    run = [sys.executable, "-m", "deploy.certificates", "--out", str(tmp_path)]
    done = subprocess.run(run + ["--robot", "robot1=localhost", "--client", "operator"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    ca = (tmp_path / "ca.pem").read_bytes()
    subject = subprocess.run(["openssl", "x509", "-in", str(tmp_path / "robot1.pem"), "-noout", "-subject", "-ext", "subjectAltName"],
                             capture_output=True, text=True, check=True).stdout
    assert "CN=robot1" in subject.replace(" ", "") and "DNS:localhost" in subject
    verified = subprocess.run(["openssl", "verify", "-CAfile", str(tmp_path / "ca.pem"), str(tmp_path / "operator.pem")],
                              capture_output=True, text=True)
    assert verified.returncode == 0, verified.stderr
    assert all((tmp_path / f"{n}.key").stat().st_mode & 0o077 == 0 for n in ("ca", "robot1", "operator"))
    again = subprocess.run(run + ["--robot", "robot2"], capture_output=True, text=True, timeout=120)
    assert again.returncode == 0 and (tmp_path / "ca.pem").read_bytes() == ca
    bad = subprocess.run(run + ["--robot", "../x"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "expected NAME or NAME=HOST" in bad.stderr and "Traceback" not in bad.stderr
