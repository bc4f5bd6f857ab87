"""The product on an emulated aarch64 board (``deploy/board-in-a-box``) end to end, as a user
ships it to a Jetson: ``make deploy`` from a fresh clone, the daemon on an emulated CH110
publishing over Zenoh to a watcher here, its velocities against this machine's, ``make
profile``, a second release and ``make rollback``.

    python -m benchmarks.board_in_a_box [--seconds 120] [--speed 0.1] [--rebuild] [--source DIR]

Steps, each timed: the box built (``--rebuild``: from nothing) and started twice (the second
must find it running); ``make setup`` and ``make deploy`` in ``--source`` (default a fresh
clone of this repository's HEAD) with a config on the emulator's pty, which under the box's
systemd installs the unit and starts the service (in a box without systemd the daemon is
started by hand, the watchdog passed as systemd passes it and its notifications read
here); a ``--seconds`` recording streamed at ``--speed``, every window counted three ways
(the daemon's own count, the poses the watcher received, the recording's length), the
service's watchdog and restarts read from systemd; the unit checked by ``systemd-analyze
verify`` on the board; the emulation probe (``emulation_probe.py``: a fixed workload and
the bundle's velocities over the same windows) on both sides; ``make profile`` and its
report's keys against this machine's ``neurit-edge profile`` in the same run; a second
``make deploy`` and ``make rollback`` (a second emulator streaming for the restarts);
``stop`` and no mount left behind. JetPack's Python is 3.10 and the box's 3.11: the edge
extra is resolved as cp310 aarch64 wheels (``pip download``, glibc 2.31 as JetPack 5's
Ubuntu 20.04) and the wheel installed and profiled under ``--python310`` here.

Every figure from the box is emulation's (QEMU user mode), never a board's: the result puts
the emulation factor (the probe's CPU on both sides) beside them.
"""
from __future__ import annotations

import argparse
import grp
import json
import logging
import os
import re
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from benchmarks.report import write_result
from edge.inference.bundle import load_bundle
from edge.offline.harness import Harness
from edge.service.config import toml_text
from export.onnx_export import recording_windows
from firmware_io.bounded import loads_toml
from firmware_io.logs import setup_logging

log = logging.getLogger(__name__)

REPO = Path(__file__).resolve().parent.parent
BOX_SCRIPT = REPO / "deploy" / "board-in-a-box"
# the script's default
BOX_DIR = Path(os.environ.get("BOX_DIR") or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "neurit" / "board-in-a-box")
PROBE = Path(__file__).resolve().parent / "emulation_probe.py"
PREFIX = "/opt/neurit"
CURRENT = f"{PREFIX}/current"
# In the box: the serial port (deploy/board-in-a-box's BOX_SERIAL), the notification socket
# of a daemon started by hand, the daemon's home (the unit's StateDirectory), the probe's folder
BOX_SERIAL = "/var/lib/board-in-a-box/ttyCH110"
BOX_NOTIFY = "/var/lib/board-in-a-box/notify.sock"
BOX_HOME = "/var/lib/neurit"
BOX_PROBE = "/var/lib/board-in-a-box/probe"
# systemd's watchdog as the unit sets it, for a daemon started by hand
WATCHDOG_SEC = float(re.search(r"^WatchdogSec=(\d+)$", (REPO / "deploy" / "neurit-edge.service").read_text(), re.M).group(1))
JETPACK_PLATFORMS = ("manylinux2014_aarch64", "manylinux_2_17_aarch64", "manylinux_2_24_aarch64", "manylinux_2_26_aarch64",
                     "manylinux_2_27_aarch64", "manylinux_2_28_aarch64", "manylinux_2_31_aarch64")


class BoxError(RuntimeError):
    pass


def run(cmd: list[str], what: str, timeout_s: float = 1800.0, env: dict | None = None, log_path: Path | None = None) -> float:
    """``cmd`` to its end (stdin closed); the seconds it took. BoxError naming ``what`` with
    the tail of its output when it fails."""
    started = time.monotonic()
    done = subprocess.run(cmd, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout_s,
                          env=dict(os.environ, **env) if env else None)
    if log_path is not None:
        log_path.write_text(done.stdout + done.stderr)
    if done.returncode != 0:
        raise BoxError(f"{what} failed ({done.returncode}): {(done.stdout + done.stderr).strip()[-2000:]}")
    return time.monotonic() - started


class Box:
    """The board in a box as this benchmark drives it: the script's verbs, ssh, its files."""

    def __init__(self, box_dir: Path, port: int) -> None:
        self.dir = box_dir
        self.port = port
        self.rootfs = box_dir / "rootfs"
        self.ssh_opts = (f"-i {box_dir / 'id_ed25519'} -o StrictHostKeyChecking=no -o UserKnownHostsFile=/dev/null "
                         "-o LogLevel=ERROR")

    def script(self, verb: str, log_path: Path | None = None) -> float:
        return run([str(BOX_SCRIPT), verb], f"board-in-a-box {verb}", env={"BOX_DIR": str(self.dir), "BOX_PORT": str(self.port)},
                   log_path=log_path)

    @property
    def init(self) -> str:
        """``systemd`` (booted by systemd-nspawn) or ``chroot`` (no systemd), as started."""
        return (self.dir / "init").read_text().strip()

    @property
    def running(self) -> bool:
        pid = self.dir / "box.pid"
        return pid.exists() and Path(f"/proc/{pid.read_text().strip()}").exists()

    @property
    def built(self) -> bool:
        return (self.dir / "built").exists()

    def ssh(self, command: str, what: str, timeout_s: float = 900.0) -> str:
        done = subprocess.run(["ssh", "-p", str(self.port), *shlex.split(self.ssh_opts), "root@127.0.0.1", command],
                              stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout_s)
        if done.returncode != 0:
            raise BoxError(f"{what} in the box failed ({done.returncode}): {(done.stdout + done.stderr).strip()[-2000:]}")
        return done.stdout

    def inside(self, path: str) -> Path:
        """Where the box's absolute ``path`` lies on this machine."""
        return self.rootfs / path.lstrip("/")

    def make_vars(self) -> list[str]:
        return ["BOARD=root@127.0.0.1", f"SSH_PORT={self.port}", f"SSH_OPTS={self.ssh_opts}", f"PREFIX={PREFIX}"]

    def mounts_left(self) -> int:
        root = f"{self.rootfs}/"
        return sum(line.split()[1].startswith(root) for line in Path("/proc/mounts").read_text().splitlines())

    def releases(self) -> tuple[list[str], str]:
        """The board's complete releases, oldest first, and the current one."""
        lines = self.ssh(f"NEURIT_PREFIX={PREFIX} bash {PREFIX}/bin/neurit-release status", "neurit-release status").splitlines()
        names = [line[2:] for line in lines if line[:2] in ("* ", "  ")]
        current = [line[2:] for line in lines if line.startswith("* ")]
        return names, current[0] if current else ""


class NotifyListener:
    """systemd's side of ``Type=notify``: a datagram socket the daemon in the box sends READY=1,
    WATCHDOG=1 and STOPPING=1 to; every message kept with its arrival time."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.messages: list[tuple[float, str]] = []
        path.unlink(missing_ok=True)
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._socket.bind(str(path))
        self._socket.settimeout(0.2)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._receive, name="notify", daemon=True)
        self.started = time.monotonic()
        self._thread.start()

    def _receive(self) -> None:
        while not self._stop.is_set():
            try:
                data = self._socket.recv(4096)
            except TimeoutError:
                continue
            for line in data.decode(errors="replace").splitlines():
                self.messages.append((time.monotonic(), line))

    def first(self, message: str) -> float | None:
        return next((t for t, m in self.messages if m == message), None)

    def summary(self) -> dict:
        ready = self.first("READY=1")
        pings = [t for t, m in self.messages if m == "WATCHDOG=1"]
        beats = [ready, *pings] if ready is not None else pings
        gaps = np.diff(beats) if len(beats) > 1 else np.array([])
        return {"watchdog_sec": WATCHDOG_SEC, "ready_after_start_s": None if ready is None else round(ready - self.started, 2),
                "pings": len(pings), "max_gap_s": round(float(gaps.max()), 2) if gaps.size else None,
                "stopping_sent": self.first("STOPPING=1") is not None,
                "held": ready is not None and gaps.size > 0 and float(gaps.max()) < WATCHDOG_SEC}

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self._socket.close()
        self.path.unlink(missing_ok=True)

    def __enter__(self) -> "NotifyListener":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def key_paths(value, prefix: str = "") -> set[str]:
    """Every key of a nested JSON value as a dotted path (a list's items under ``[]``)."""
    if isinstance(value, dict):
        return set().union(*({prefix + k} | key_paths(v, prefix + k + ".") for k, v in value.items())) if value else set()
    if isinstance(value, list):
        return set().union(*(key_paths(v, prefix + "[].") for v in value)) if value else set()
    return set()


# make profile's windows on the box (each takes seconds there), and the same here for its keys
PROFILE_WINDOWS, PROFILE_PACED = 10, 2


def profile_here(neurit_edge: list[str], bundle: Path, out: Path) -> dict:
    """``neurit-edge profile`` on this machine as make profile runs it on the board."""
    run([*neurit_edge, "profile", "--bundle", str(bundle), "--windows", str(PROFILE_WINDOWS), "--paced-windows", str(PROFILE_PACED),
         "--out", str(out)], f"neurit-edge profile ({out.name})")
    return json.loads((out / "profile.json").read_text())


def same_keys(report: dict, reference: dict) -> dict:
    """Whether ``report`` has every key of ``reference`` (x86's, this run's) and no other."""
    ours, theirs = key_paths(report), key_paths(reference)
    return {"same_keys": ours == theirs, "missing": sorted(theirs - ours), "extra": sorted(ours - theirs)}


def box_config(endpoint: str) -> str:
    """deploy/edge.toml with the serial port on the emulator's pty and Zenoh on ``endpoint``."""
    shipped = REPO / "deploy" / "edge.toml"
    config = loads_toml(shipped.read_text(), str(shipped), 1 << 16)
    config["serial"]["port"] = BOX_SERIAL
    config["zenoh"]["listen"] = [endpoint]
    return toml_text(config)


def run_probe(python: list[str], bundle: str, windows: str, out: str, box: Box | None = None) -> None:
    command = [*python, str(PROBE) if box is None else f"{BOX_PROBE}/emulation_probe.py", "--bundle", bundle, "--windows", windows,
               "--out", out]
    if box is None:
        run(command, "the emulation probe here")
    else:
        box.ssh(shlex.join(command), "the emulation probe")


def emulation_and_parity(box: Box, source: Path, recording: Path, windows_count: int, work: Path) -> dict:
    """The probe on both sides over the recording's first windows: the emulation factor and
    the velocities' largest difference against the bundle's parity tolerance."""
    bundle = load_bundle(source / "models" / "default")
    windows = recording_windows(recording, bundle.features)[:windows_count]
    probe_dir = box.inside(BOX_PROBE)
    shutil.rmtree(probe_dir, ignore_errors=True)
    probe_dir.mkdir(parents=True)
    shutil.copy(PROBE, probe_dir / "emulation_probe.py")
    np.save(probe_dir / "windows.npy", windows.astype(np.float32))
    here = work / "probe-here"
    run_probe([sys.executable], str(bundle.path), str(probe_dir / "windows.npy"), str(here))
    run_probe([f"{CURRENT}/venv/bin/python"], f"{CURRENT}/bundle", f"{BOX_PROBE}/windows.npy", f"{BOX_PROBE}/out", box)
    host, board = (json.loads((d / "probe.json").read_text()) for d in (here, probe_dir / "out"))
    velocities_here = np.load(here / "velocities.npy")
    velocities_box = np.load(probe_dir / "out" / "velocities.npy")
    tolerance = bundle.manifest["verification"]["tolerance"]
    difference = float(np.abs(velocities_box - velocities_here).max())
    factor = {name: round(board[f"{name}_cpu_{unit}"] / host[f"{name}_cpu_{unit}"], 1)
              for name, unit in (("python", "s"), ("numpy", "s"), ("model", "ms_per_window"))}
    return {"emulation": {"here": host, "box": board, "factor": factor},
            "parity": {"windows": windows_count, "max_abs_diff_mps": difference, "tolerance_mps": tolerance,
                       "largest_speed_mps": float(np.linalg.norm(velocities_here, axis=-1).max()), "within": difference <= tolerance}}


def verify_unit(box: Box) -> dict:
    """The unit as the board would install it, through ``systemd-analyze verify`` there."""
    if not box.ssh("command -v systemd-analyze || true", "looking for systemd-analyze").strip():
        return {"checked": False, "why": "no systemd-analyze in the box (built before systemd joined it: --rebuild)"}
    script = (f"set -e; NEURIT_PREFIX={PREFIX} bash {PREFIX}/bin/neurit-release unit > /tmp/neurit-edge.service; "
              "rc=0; systemd-analyze verify /tmp/neurit-edge.service 2>&1 || rc=$?; echo rc=$rc")
    out = box.ssh(script, "systemd-analyze verify")
    rc = int(re.search(r"rc=(\d+)\s*$", out).group(1))
    return {"checked": True, "passed": rc == 0, "output": out.rsplit("rc=", 1)[0].strip()[-1500:]}


def serial_device(harness: Harness) -> None:
    """The emulator's pty as a board's udev leaves a USB serial port: root:dialout, 0660
    (the unit's user is in dialout, not root)."""
    device = os.path.realpath(harness.link)
    os.chown(device, -1, grp.getgrnam("dialout").gr_gid)
    os.chmod(device, 0o660)


def start_emulator(harness: Harness, recording: Path, *args: str) -> None:
    harness.start_emulator(recording, *args)
    serial_device(harness)


def wait_for_last_pose(harness: Harness, window_s: float) -> None:
    """Until no pose has come for three windows' time (the last window's step is seconds)."""
    def poses() -> int:
        return len({m["seq"] for m in harness.messages("neurit.pose/")})
    seen, quiet_since = poses(), time.monotonic()
    while time.monotonic() - quiet_since < 3.0 * window_s:
        time.sleep(1.0)
        if (now := poses()) != seen:
            seen, quiet_since = now, time.monotonic()


def service_state(box: Box) -> dict:
    """What systemd says of the service: its watchdog, restarts and state."""
    out = box.ssh("systemctl show neurit-edge.service -p ActiveState -p SubState -p NRestarts -p WatchdogUSec -p Result "
                  "-p ExecMainStartTimestampMonotonic -p User", "systemctl show")
    return dict(line.split("=", 1) for line in out.splitlines() if "=" in line)


def start_by_hand(box: Box) -> int:
    """The daemon in a box without systemd, as the unit would start it (the watchdog passed as
    systemd passes it); its pid, which is this machine's (the box shares the kernel)."""
    home = box.inside(BOX_HOME)
    home.mkdir(parents=True, exist_ok=True)
    # only the daemon in the background, its output away from ssh's: ssh returns at once
    return int(box.ssh(f"cd {BOX_HOME} || exit 1; NOTIFY_SOCKET={BOX_NOTIFY} WATCHDOG_USEC={int(WATCHDOG_SEC * 1e6)} nohup "
                       f"{CURRENT}/venv/bin/neurit-edge run --config {CURRENT}/edge.toml --bundle {CURRENT}/bundle "
                       f"> {BOX_HOME}/daemon.log 2>&1 < /dev/null & echo $!", "starting the daemon").split()[-1])


def stop_by_hand(pid: int) -> None:
    os.kill(pid, signal.SIGTERM)
    deadline = time.monotonic() + 120.0
    while Path(f"/proc/{pid}").exists() and time.monotonic() < deadline:
        time.sleep(0.5)


def first_release_on_recording(box: Box, harness: Harness, source: Path, config: Path, seconds: float, speed: float,
                               work: Path) -> tuple[dict, dict]:
    """``make deploy`` and the daemon on the emulator (waiting, its stream disabled) until the
    recording has been streamed, every window counted. Under the box's systemd the deploy
    starts the service; without it the daemon is started by hand here."""
    bundle = load_bundle(source / "models" / "default")
    harness.start_watcher()
    started, since = time.monotonic(), int(time.time())  # the box shares this clock
    deploy = {"first_s": round(make(source, "deploy", box, f"CONFIG={config}", log_path=work / "deploy1.log"), 1)}
    deploy["first"] = box.releases()[1]
    watchdog: dict = {"under": box.init}
    if box.init == "systemd":
        watchdog["at_deploy"] = service_state(box)
        notify, pid = None, None
    else:
        notify = NotifyListener(box.inside(BOX_NOTIFY))
        pid = start_by_hand(box)
    try:
        if notify is not None:
            harness.wait(lambda: notify.first("READY=1"), 300.0, "the daemon's READY=1")
        harness.processes["emulator"].wait(seconds / speed * 1.5 + 300.0)
        streamed_s = time.monotonic() - started
        wait_for_last_pose(harness, bundle.window / bundle.rate_hz / speed)
        if box.init == "systemd":
            watchdog["after_stream"] = service_state(box)
    finally:
        if pid is not None:
            stop_by_hand(pid)
            watchdog |= notify.summary()
            notify.close()
    if box.init == "systemd":
        box.ssh("systemctl stop neurit-edge.service", "stopping the service")
        # this run's journal only: an earlier release's service logged its own counts
        text = box.ssh(f"journalctl -u neurit-edge.service -o cat --no-pager --since @{since}", "journalctl")
        after = watchdog["after_stream"]
        watchdog["held"] = (after.get("ActiveState") == "active" and after.get("NRestarts") == "0"
                            and after.get("WatchdogUSec") not in (None, "0", "infinity"))
    else:
        text = box.inside(BOX_HOME).joinpath("daemon.log").read_text()
    time.sleep(1.0)
    harness.stop("watcher")
    (work / "daemon.log").write_text(text)
    stops = re.findall(r"stopped: (\d+) windows published; partial window of (\d+) samples dropped", text)
    emulated = re.search(r"emulator done: (\d+) frames sent, (\d+) dropped", harness.log("emulator"))
    statuses = harness.messages("neurit.status/")
    last = statuses[-1] if statuses else {}
    seqs = sorted({m["seq"] for m in harness.messages("neurit.pose/")})
    frames = int(emulated.group(1)) if emulated else None
    expected = frames // bundle.window if frames is not None else None
    published = int(stops[-1][0]) if stops else None
    missing = sorted(set(range(expected or 0)) - set(seqs))
    daemon = {"recording_s": seconds, "speed": speed, "streamed_after_s": round(streamed_s, 1),
              "frames_sent": frames, "frames_dropped_by_emulator": int(emulated.group(2)) if emulated else None,
              "expected_windows": expected, "windows_published": published,
              "partial_window_samples": int(stops[-1][1]) if stops else None,
              "poses_received": len(seqs), "missing_seqs": missing[:20],
              "every_window": expected is not None and published == expected and not missing and len(seqs) == expected,
              "decoder": last.get("decoder"), "pipeline": last.get("pipeline"), "load": last.get("load"),
              "cpu_ms_per_window": last.get("cpu_ms_per_window"), "latency_ms": last.get("latency_ms"),
              "rss_mb": (last.get("memory") or {}).get("rss_mb"), "statuses": len(statuses), "watchdog": watchdog,
              "log_tail": text.strip().splitlines()[-3:]}
    return deploy, daemon


def jetpack_python(source: Path, python310: str | None, reference: dict, work: Path) -> dict:
    """What JetPack's Python 3.10 would install: the edge extra as cp310 aarch64 wheels, and the
    wheel installed and profiled under a 3.10 interpreter here (its keys against ``reference``)."""
    wheels = work / "wheel"
    run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "-w", str(wheels), str(source)],
        "building the wheel")
    wheel = next(wheels.glob("neurit_edge-*.whl"))
    download = work / "cp310-aarch64"
    platforms = [arg for p in JETPACK_PLATFORMS for arg in ("--platform", p)]
    run([sys.executable, "-m", "pip", "download", "--quiet", "--only-binary=:all:", "--python-version", "3.10", "--implementation", "cp",
         "--abi", "cp310", *platforms, "-d", str(download), f"{wheel}[edge]"], "pip download of the edge extra for cp310 aarch64")
    result = {"cp310_aarch64_wheels": sorted(p.name for p in download.glob("*.whl") if p.name != wheel.name)}
    if not python310:
        return result | {"python310": "no Python 3.10 interpreter given (--python310)"}
    venv = work / "py310"
    run([python310, "-m", "venv", str(venv)], "a Python 3.10 venv")
    seconds = run([str(venv / "bin" / "python"), "-m", "pip", "install", "--quiet", f"{wheel}[edge]"], "installing the wheel under 3.10")
    report = profile_here([str(venv / "bin" / "neurit-edge")], source / "models" / "default", work / "profile-py310")
    version = subprocess.run([python310, "--version"], capture_output=True, text=True).stdout.strip()
    return result | {"python310": version, "install_s": round(seconds, 1), "profile": same_keys(report, reference)}


def make(source: Path, target: str, box: Box, *variables: str, log_path: Path | None = None) -> float:
    return run(["make", "-C", str(source), target, *box.make_vars(), *variables], f"make {target}", log_path=log_path)


def board_in_a_box(work: Path, box: Box, source: Path | None = None, seconds: float = 120.0, speed: float = 0.1,
                   rebuild: bool = False, profile: bool = True, parity_windows: int = 10, jetpack: bool = True,
                   python310: str | None = None) -> dict:
    """Every step above, in order (``profile`` and ``jetpack`` may be left out); the box is
    stopped at the end if this started it."""
    result: dict = {"box": {"dir": str(box.dir), "rebuilt": rebuild}}
    if rebuild:
        shutil.rmtree(box.dir, ignore_errors=True)
    if not box.built:
        result["box"]["build_s"] = round(box.script("build", work / "build.log"), 1)
    result["box"]["rootfs_mb"] = int(subprocess.run(["du", "-sm", str(box.rootfs)], capture_output=True, text=True).stdout.split()[0])
    was_running = box.running
    profiles: dict = {}

    def x86_profile() -> dict:
        if "x86" not in profiles:
            profiles["x86"] = profile_here([sys.executable, "-m", "edge.cli"], source / "models" / "default", work / "profile-x86")
        return profiles["x86"]
    result["box"]["start_s"] = round(box.script("start"), 2)
    result["box"]["second_start_s"] = round(box.script("start"), 2)
    result["box"]["init"] = box.init
    if box.init == "systemd":
        # an earlier release's service, enabled, would take this run's device from the new one
        box.ssh("systemctl stop neurit-edge.service 2>/dev/null || true", "stopping an earlier service")
    try:
        if source is None:
            source = work / "clone"
            run(["git", "clone", "--quiet", str(REPO), str(source)], "git clone")
            result["source"] = "a fresh clone"
        result["revision"] = subprocess.run(["git", "-C", str(source), "rev-parse", "--short", "HEAD"], capture_output=True,
                                            text=True).stdout.strip()
        result["setup_s"] = round(run(["make", "-C", str(source), "setup"], "make setup"), 1)
        recording = work / "recording"
        run([sys.executable, "-m", "sim.cli", "sequence", "--building", "B", "--duration", str(seconds), "--seed", "7",
             "--out", str(recording), "--overwrite"], "neurit-sim sequence")
        config = work / "box.toml"
        with Harness(work / "live", robot_id="robot", link=box.inside(BOX_SERIAL)) as harness:
            config.write_text(box_config(harness.endpoint))
            start_emulator(harness, recording, "--speed", str(speed), "--start-disabled")
            deploy, result["daemon"] = first_release_on_recording(box, harness, source, config, seconds, speed, work)
            result["unit"] = verify_unit(box)
            result.update(emulation_and_parity(box, source, recording, parity_windows, work))
            if profile:
                out = work / "profile"
                profile_s = make(source, "profile", box, f"WINDOWS={PROFILE_WINDOWS}", f"PACED_WINDOWS={PROFILE_PACED}",
                                 f"PROFILE_OUT={out}")
                report = json.loads((out / "profile.json").read_text())
                result["profile"] = {"s": round(profile_s, 1), **same_keys(report, x86_profile()), "report": report}
            # the service restarts on each release: a device must be there for it, streaming
            start_emulator(harness, recording, "--speed", str(speed), "--repeat", "1000")
            deploy["second_s"] = round(make(source, "deploy", box, f"CONFIG={config}", log_path=work / "deploy2.log"), 1)
            second = box.releases()[1]
            deploy["rollback_s"] = round(make(source, "rollback", box, log_path=work / "rollback.log"), 1)
            releases, current = box.releases()
            if box.init == "systemd":
                deploy["service_after_rollback"] = service_state(box)
                box.ssh("systemctl stop neurit-edge.service", "stopping the service")  # its device goes with this run
        deploy |= {"second": second, "current_after_rollback": current,
                   "rolled_back": current == deploy["first"] and second != deploy["first"] and second in releases}
        result["deploy"] = deploy
        if jetpack:
            result["jetpack"] = jetpack_python(source, python310, x86_profile(), work)
    finally:
        if not was_running:
            result["box"]["stop_s"] = round(box.script("stop"), 2)
            result["box"]["mounts_left"] = box.mounts_left()
    return result


def goals(result: dict) -> dict:
    box, daemon, deploy = result["box"], result.get("daemon", {}), result.get("deploy", {})
    return {"deploy_and_rollback": bool(deploy.get("rolled_back")),
            "every_window": bool(daemon.get("every_window")),
            "velocities_within_1e-4": result.get("parity", {}).get("max_abs_diff_mps", 1.0) <= 1e-4,
            "profile_same_keys": result.get("profile", {}).get("same_keys"),
            "build_under_15_min": box["build_s"] < 900 if box.get("rebuilt") and "build_s" in box else None,
            "start_under_30_s": box["start_s"] < 30 and box["second_start_s"] < 30}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=120.0, help="length of the recording the daemon in the box tracks")
    parser.add_argument("--speed", type=float, default=0.1, help="the emulator's time scale (the box steps a window in seconds)")
    parser.add_argument("--rebuild", action="store_true", help="build the box from nothing (timed) in --box-dir")
    parser.add_argument("--box-dir", type=Path, default=BOX_DIR,
                        help="the box's folder (deploy/board-in-a-box's BOX_DIR)")
    parser.add_argument("--box-port", type=int, default=2222, help="the box's sshd port on loopback")
    parser.add_argument("--source", type=Path, help="the checkout make deploy runs in (default: a fresh clone of HEAD)")
    parser.add_argument("--parity-windows", type=int, default=10, help="windows the probe steps on both sides")
    parser.add_argument("--python310", help="a Python 3.10 interpreter (JetPack's) to install and profile the wheel under")
    parser.add_argument("--work", type=Path, help="keep the run's files here (default: a temporary folder)")
    parser.add_argument("--no-write", action="store_true", help="print the result instead of writing results/board_in_a_box.json")
    args = parser.parse_args(argv)
    setup_logging()
    with tempfile.TemporaryDirectory(prefix="neurit-box-") as tmp:
        work = args.work or Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        result = board_in_a_box(work, Box(args.box_dir, args.box_port), args.source, args.seconds, args.speed, args.rebuild,
                                parity_windows=args.parity_windows, python310=args.python310)
    result["goals"] = goals(result)
    if args.no_write:
        print(json.dumps(result, indent=2))
    else:
        log.info("wrote %s", write_result("board_in_a_box", result))
    log.info("goals: %s", result["goals"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
