"""Hostile peers against the shipped Zenoh examples: can one keep a daemon from starting, or
put forged poses in front of a watcher?

For each setting (no certificates with ``deploy/zenoh/acl.json5``; mutual TLS with
``deploy/zenoh/fleet.json5``, the hostile peer holding robot r2's valid certificate; and, as
baselines, no security config at all, ``none``, and the same with a hostile peer that does
not answer claims, ``open``, to show what watch's attribution does alone) and each watcher
mode (client, peer), one hostile peer is up before the daemon and is connected to by it. It
declares the liveliness tokens ``neurit/*/alive`` and ``neurit/r1/alive`` and (but in
``open``) answers claim queries on r1 naming itself;
once the daemon runs it puts forged r1 poses (x = 99): without ``source``, with an invented
one, and with the daemon's own, copied from a pose it received. The daemon (r1) streams an
emulated CH110 at 4x; ``neurit-edge watch --robot r1`` connects to it.

    python -m benchmarks.hostile_peers [--bundle models/default] [--forged 20]

Reported per run: whether the daemon started (a denied start exits 2 naming the id), the
forged poses sent and shown by watch, by kind, and the daemon's own poses shown. Goals
(issue 30): with the shipped examples, 0 denied starts and 0 forged poses shown, with and
without certificates, in client and peer mode.
"""
from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import zenoh

from benchmarks.report import write_result
from edge.offline.harness import Harness, HarnessError, free_port, read_messages
from edge.transport.publish import POSE_SCHEMA, claim_message, encode, zenoh_config
from firmware_io.logs import setup_logging

log = logging.getLogger("benchmarks.hostile_peers")

DEPLOY = Path(__file__).resolve().parents[1] / "deploy"
SETTINGS = ("none", "open", "acl", "fleet")
FORGED_KINDS = ("no-source", "invented-source", "copied-source")


def fleet_file(example: str, tls: Path, cert: str, out: Path) -> str:
    """A shipped example with this run's certificates, its robot1 and robot2 as r1 and r2."""
    text = (DEPLOY / "zenoh" / example).read_text().replace("robot1", "r1").replace("robot2", "r2")
    text = text.replace("/etc/neurit/tls/ca.pem", str(tls / "ca.pem"))
    text = text.replace("/etc/neurit/tls/daemon.pem", str(tls / f"{cert}.pem")).replace("/etc/neurit/tls/daemon.key", str(tls / f"{cert}.key"))
    out.write_text(text)
    return str(out)


class HostilePeer:
    """A Zenoh session that claims robot r1 and forges its poses."""

    def __init__(self, config: zenoh.Config, answer_claims: bool = True) -> None:
        self.session = zenoh.open(config)
        self.answer_claims = answer_claims
        self.tokens = [self.session.liveliness().declare_token(k) for k in ("neurit/*/alive", "neurit/r1/alive")]
        self.claims = self.session.declare_queryable("neurit/r1/alive", handler=zenoh.handlers.FifoChannel(64))
        self.seen: list[dict] = []
        self.pose_sub = self.session.declare_subscriber("neurit/r1/pose", lambda s: self.seen.append(json.loads(s.payload.to_bytes())))
        self.stop = threading.Event()
        self.answering = threading.Thread(target=self._answer, daemon=True)
        self.answering.start()

    def _answer(self) -> None:
        claim = encode(claim_message("r1", "hostile"))
        while not self.stop.is_set():
            if (query := self.claims.try_recv()) is None:
                time.sleep(0.01)
                continue
            with query:
                if not self.answer_claims:
                    continue
                try:
                    query.reply("neurit/r1/alive", claim)
                except zenoh.ZError:
                    pass  # the access control dropped it

    def forge(self, count: int) -> dict[str, int]:
        """``count`` forged poses of each kind; the daemon's source copied from what it saw."""
        publisher = self.session.declare_publisher("neurit/r1/pose")
        copied = next((m.get("source") for m in reversed(self.seen) if m.get("source") != "forger"), None)
        sent = dict.fromkeys(FORGED_KINDS, 0)
        for seq in range(count):
            pose = {"schema": POSE_SCHEMA, "robot": "r1", "seq": 90_000 + seq, "t": 0.0, "x": 99.0, "y": 99.0,
                    "heading": 0.0, "course": 0.0, "speed": 0.0, "flags": []}
            for kind, source in (("no-source", None), ("invented-source", "forger"), ("copied-source", copied)):
                if kind == "copied-source" and copied is None:
                    continue  # it saw no pose of the daemon's to copy
                publisher.put(encode(pose | ({"source": source} if source else {}) | {"y": 99.0 + FORGED_KINDS.index(kind)}))
                sent[kind] += 1
            time.sleep(0.02)
        publisher.undeclare()
        return sent

    def close(self) -> None:
        self.stop.set()
        self.answering.join()
        for entity in (*self.tokens, self.claims, self.pose_sub):
            entity.undeclare()
        self.session.close()


def run(setting: str, mode: str, recording: Path, bundle: Path, tls: Path, work: Path, forged: int) -> dict:
    hostile_port, daemon_port = free_port(), free_port()
    tls_on = setting == "fleet"
    scheme, host = ("tls", "localhost") if tls_on else ("tcp", "127.0.0.1")
    hostile_ep, daemon_ep = f"{scheme}/{host}:{hostile_port}", f"{scheme}/{host}:{daemon_port}"
    work.mkdir(parents=True, exist_ok=True)
    configs = {"none": {}, "open": {}, "acl": {"daemon": str(DEPLOY / "zenoh" / "acl.json5")},
               "fleet": {who: fleet_file("fleet.json5", tls, cert, work / f"{who}.json5")
                         for who, cert in (("daemon", "r1"), ("hostile", "r2"), ("watcher", "operator"))}}[setting]
    hostile = HostilePeer(zenoh_config("peer", [hostile_ep], [], False, configs.get("hostile", "")), answer_claims=setting != "open")
    result = {"setting": setting, "watch_mode": mode}
    try:
        with Harness(work, robot_id="r1") as harness:
            harness.write_config(bundle, zenoh={"listen": [daemon_ep], "connect": [hostile_ep],
                                                **({"config_file": configs["daemon"]} if "daemon" in configs else {})})
            harness.start_emulator(recording, "--speed", "4")
            daemon = harness.start_daemon()
            try:
                harness.wait(lambda: "tracking on" in harness.log("daemon"), 60, "the daemon's start", daemon)
                result["daemon_started"] = True
            except HarnessError:
                result["daemon_started"] = False
                result["daemon_error"] = next((line for line in harness.log("daemon").splitlines() if "ERROR" in line), "")[-200:]
                return result
            watch_args = ["edge.cli", "watch", "--robot", "r1", "--json", "--no-multicast", "--connect", daemon_ep, "--zenoh-mode", mode]
            if "watcher" in configs:
                watch_args += ["--zenoh-config", configs["watcher"]]
            with open(harness.watch_path, "w") as out:
                harness.spawn("watcher", watch_args, stdout=out)
                harness.wait(lambda: read_messages(harness.watch_path, "neurit.pose/"), 60, "the daemon's first pose at the watcher")
                deadline = time.monotonic() + 10.0
                while not hostile.seen and time.monotonic() < deadline:  # a pose of the daemon's, to copy its source
                    time.sleep(0.05)
                result["forged_sent"] = hostile.forge(forged)
                time.sleep(3.0)
                harness.stop("watcher")
            shown = read_messages(harness.watch_path, "neurit.pose/")
            forged_shown = [m for m in shown if m["x"] == 99.0]
            result["forged_shown"] = {kind: sum(1 for m in forged_shown if m["y"] == 99.0 + i) for i, kind in enumerate(FORGED_KINDS)}
            result["daemon_poses_shown"] = len(shown) - len(forged_shown)
            result["watch_summary"] = next((line.split("WARNING ", 1)[-1] for line in reversed(harness.log("watcher").splitlines())
                                            if "skipped" in line), "")[:300]
    finally:
        hostile.close()
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="benchmarks.hostile_peers", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--bundle", type=Path, default=Path("models/default"))
    parser.add_argument("--forged", type=int, default=20, help="forged poses of each kind per run")
    args = parser.parse_args(argv)
    setup_logging()
    results = []
    with tempfile.TemporaryDirectory(prefix="neurit-hostile-") as tmp:
        root = Path(tmp)
        recording = root / "sequence"
        subprocess.run([sys.executable, "-m", "sim.cli", "sequence", "--building", "B", "--duration", "120", "--seed", "11",
                        "--out", str(recording)], check=True, capture_output=True)
        subprocess.run([sys.executable, "-m", "deploy.certificates", "--out", str(root / "tls"), "--robot", "r1=localhost",
                        "--robot", "r2=localhost", "--client", "operator=localhost"], check=True, capture_output=True)
        for setting in SETTINGS:
            for mode in ("client", "peer"):
                result = run(setting, mode, recording, args.bundle.resolve(), root / "tls", root / f"{setting}-{mode}", args.forged)
                log.info("%s", json.dumps(result))
                results.append(result)
    shipped = [r for r in results if r["setting"] in ("acl", "fleet")]
    summary = {"denied_starts": sum(not r["daemon_started"] for r in shipped),
               "forged_shown": sum(sum(r.get("forged_shown", {}).values()) for r in shipped)}
    path = write_result("hostile_peers", {"bundle": str(args.bundle), "runs": results, "with_the_shipped_examples": summary})
    log.info("with the shipped examples: %s; wrote %s", summary, path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
