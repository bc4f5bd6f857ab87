"""Ship neurit-edge and a model bundle to a board over ssh, or roll the board back.

    python -m deploy.ship deploy --board user@host [--ssh-port 22] [--prefix /opt/neurit]
                                 [--bundle models/default] [--config deploy/edge.toml] [--ssh-opts "..."]
    python -m deploy.ship rollback --board user@host [--ssh-port 22] [--prefix /opt/neurit]
    python -m deploy.ship profile --board user@host [--mode cpu|gpu] [--windows N] [--paced-windows N] [--out DIR] [...]

(``make deploy`` and ``make rollback`` call these with ``--from-env``: the Makefile's
variables arrive as ``NEURIT_BOARD``, ``NEURIT_SSH_PORT``, ``NEURIT_SSH_OPTS``,
``NEURIT_PREFIX``, ``NEURIT_BUNDLE`` and ``NEURIT_CONFIG`` in the environment, so no
shell ever parses them.) Everything that can be checked here is checked before the board
is touched: the bundle loads (checksums, shapes), the config parses, the prefix is one
the unit file can hold. ``profile`` runs ``neurit-edge profile`` on the board's current
release and bundle (beside the running service, as the robot would) and copies the
report back. The release carries the wheel, the bundle's declared files (never
a symlink), the config, the unit file and ``release.json``; nothing from the user's
environment, paths or ssh setup goes into it. The board side is ``deploy/neurit-release``.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from edge.inference import MODES
from edge.inference.bundle import BundleError, load_bundle
from edge.cli import version
from edge.service.config import ConfigError, load_config
from firmware_io.logs import exit_status, setup_logging

log = logging.getLogger("neurit-deploy")

REPO = Path(__file__).resolve().parent.parent
DEPLOY = REPO / "deploy"
UNIT = "neurit-edge.service"
# What the unit's ExecStart, the sed that fills it in and the shell scripts take as is.
_PREFIX = re.compile(r"/[A-Za-z0-9._/-]*")
ENV_ARGS = {"board": "NEURIT_BOARD", "ssh_port": "NEURIT_SSH_PORT", "ssh_opts": "NEURIT_SSH_OPTS", "prefix": "NEURIT_PREFIX",
            "bundle": "NEURIT_BUNDLE", "config": "NEURIT_CONFIG", "mode": "NEURIT_MODE", "windows": "NEURIT_WINDOWS",
            "paced_windows": "NEURIT_PACED_WINDOWS", "out": "NEURIT_OUT"}
MIN_PROFILE_WINDOWS = 10


class DeployError(RuntimeError):
    pass


class DeployInputError(DeployError):
    """A board, prefix, port or ssh option that cannot be right: exit 2, nothing touched."""


def run(cmd: list[str], what: str, capture: bool = False) -> str:
    try:
        result = subprocess.run(cmd, check=False, text=True, stdout=subprocess.PIPE if capture else None)
    except FileNotFoundError:
        raise DeployError(f"{what}: {cmd[0]} is not installed here") from None
    if result.returncode != 0:
        raise DeployError(f"{what} failed (exit {result.returncode})")
    return result.stdout or ""


def git_revision() -> str:
    try:
        rev = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "nogit"
    return rev + ("-dirty" if dirty else "")


def release_name(version: str, revision: str) -> str:
    """Sortable by time: ``20261214T101502123Z-0.1.0-81a2914``."""
    now = time.time()
    stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime(now)) + f"{int(now * 1000) % 1000:03d}Z"
    return f"{stamp}-{version}-{revision}"


def build_wheel(out: Path) -> Path:
    run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "-w", str(out), str(REPO)], "building the wheel")
    wheels = sorted(out.glob("neurit_edge-*.whl"))
    if len(wheels) != 1:
        raise DeployError(f"building the wheel left {len(wheels)} wheels in {out}")
    return wheels[0]


def stage(staging: Path, bundle_dir: Path, config: Path) -> dict:
    """The release directory as it will travel; refuses a bundle or config that would not run."""
    try:
        bundle = load_bundle(bundle_dir)
    except BundleError as exc:
        raise DeployError(f"refusing to deploy: {exc}") from None
    try:
        edge_config = load_config(config)
    except ConfigError as exc:
        raise DeployError(f"refusing to deploy: {exc}") from None
    if edge_config.ros2.enabled and bundle.covariance is None:
        raise DeployError(f"refusing to deploy: ros2.enabled, but {bundle_dir} has no covariance model for the odometry")
    staging.mkdir(parents=True)
    wheel = build_wheel(staging)
    (staging / "bundle").mkdir()
    for name in bundle.files:
        source = Path(bundle_dir) / name
        if source.is_symlink():
            raise DeployError(f"refusing to deploy: {source} is a symlink; a release carries only the bundle's own files")
        shutil.copyfile(source, staging / "bundle" / name)
    if Path(config).is_symlink():
        raise DeployError(f"refusing to deploy: {config} is a symlink")
    shutil.copyfile(config, staging / "edge.toml")
    shutil.copy2(DEPLOY / UNIT, staging / UNIT)
    shutil.copy2(DEPLOY / "neurit-release", staging / "neurit-release")
    info = {
        "release": staging.name,
        "wheel": wheel.name,
        "revision": git_revision(),
        "built_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "bundle_sha256": bundle.manifest["model"]["sha256"],
        "manifest_sha256": bundle.manifest["manifest_sha256"],
        "bundle": Path(bundle_dir).resolve().name,
        "config": Path(config).name,
        # what the board installs beside the edge extra
        "extras": ["ros2"] if edge_config.ros2.enabled else [],
    }
    (staging / "release.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


# ssh options that make ssh itself run a command here, not on the board (lower case).
LOCAL_COMMAND_OPTIONS = ("proxycommand", "localcommand", "permitlocalcommand", "knownhostscommand", "match")


def local_command_options(options: list[str]) -> list[str]:
    """The ``-o`` options among ``options`` (ssh's arguments) that run a local command."""
    found = []
    for i, option in enumerate(options):
        if option == "-o" and i + 1 < len(options):
            value = options[i + 1]
        elif option.startswith("-o") and option != "-o":
            value = option[2:]
        else:
            continue
        key = re.split(r"[\s=]", value.strip(), maxsplit=1)[0]
        if key.lower() in LOCAL_COMMAND_OPTIONS:
            found.append(key)
    return found


class Board:
    def __init__(self, host: str, port: int, ssh_opts: str, prefix: str) -> None:
        if not host:
            raise DeployInputError("no board: pass BOARD=user@host")
        if host.startswith("-") or any(c.isspace() or c in "'\"`$;|&<>" for c in host):
            raise DeployInputError(f"BOARD {host!r} is not user@host")
        if not _PREFIX.fullmatch(prefix) or "/../" in prefix + "/":
            raise DeployInputError(f"PREFIX {prefix!r} must be an absolute path of letters, digits and . _ - / (no spaces or quotes)")
        if not 0 < port < 65536:
            raise DeployInputError(f"SSH_PORT {port} is not a port")
        try:
            options = shlex.split(ssh_opts)
        except ValueError as exc:
            raise DeployInputError(f"SSH_OPTS {ssh_opts!r}: {exc}") from None
        if runs := local_command_options(options):
            raise DeployInputError(f"SSH_OPTS: {', '.join(runs)} would run a command on this machine; use -J for a jump host "
                                   "or put it in your ssh config")
        self.host = host
        self.ssh = ["ssh", "-p", str(port), *options]
        self.prefix = prefix

    def shell(self, script: str, what: str) -> None:
        run([*self.ssh, self.host, script], what)

    def release_tool(self, args: str, tool: str) -> str:
        """A neurit-release call, as root where the prefix is not the ssh user's to write."""
        prefix = shlex.quote(self.prefix)
        return (f'if [ "$(id -u)" -eq 0 ] || [ -w {prefix} ] || {{ [ ! -e {prefix} ] && [ -w "$(dirname {prefix})" ]; }}; '
                f'then S=; else S="sudo -n"; fi; $S env NEURIT_PREFIX={prefix} bash {tool} {args}')

    def upload(self, staging: Path, remote: str) -> None:
        run(["rsync", "-a", "--delete", "-e", shlex.join(self.ssh), f"{staging}/", f"{self.host}:{remote}/"], f"copying the release to {self.host}")


def deploy(board: Board, bundle_dir: Path, config: Path) -> None:
    with tempfile.TemporaryDirectory(prefix="neurit-deploy-") as tmp:
        name = release_name(version(), git_revision())
        staging = Path(tmp) / name
        info = stage(staging, bundle_dir, config)
        log.info("release %s: %s, bundle %s (sha256 %s...)", name, info["wheel"], bundle_dir, info["bundle_sha256"][:12])
        remote = f"/tmp/neurit-deploy-{name}"
        board.upload(staging, remote)
        try:
            board.shell(board.release_tool(f"install {remote}", f"{remote}/neurit-release"), f"installing {name} on {board.host}")
        finally:
            board.shell(f"rm -rf {shlex.quote(remote)}", f"removing the staged copy on {board.host}")
    log.info("deployed %s to %s:%s", name, board.host, board.prefix)


def rollback(board: Board) -> None:
    board.shell(board.release_tool("rollback", f"{shlex.quote(board.prefix)}/bin/neurit-release"), f"rolling back {board.host}")


def profile(board: Board, mode: str, windows: int, out: Path | None, paced_windows: int = 20) -> Path:
    """Profile the board's current release (``windows`` back to back, then ``paced_windows``
    a window's time apart); the report lands in ``out``."""
    if mode not in MODES:
        raise DeployInputError(f"MODE {mode!r}: expected cpu or gpu")
    if windows < MIN_PROFILE_WINDOWS:
        raise DeployInputError(f"WINDOWS {windows}: at least {MIN_PROFILE_WINDOWS}")
    if paced_windows < 0:
        raise DeployInputError(f"PACED_WINDOWS {paced_windows}: must not be negative")
    out = out or REPO / "out" / "profile" / f"{re.sub(r'[^A-Za-z0-9._-]', '_', board.host)}-{mode}"
    current = shlex.quote(f"{board.prefix}/current")
    remote = f"/tmp/neurit-profile-{int(time.time())}-{os.getpid()}"
    try:
        board.shell(f"{current}/venv/bin/neurit-edge profile --bundle {current}/bundle --mode {mode} --windows {windows} "
                    f"--paced-windows {paced_windows} --out {remote}", f"profiling {board.host} in {mode} mode")
        out.mkdir(parents=True, exist_ok=True)
        run(["rsync", "-a", "-e", shlex.join(board.ssh), f"{board.host}:{remote}/", f"{out}/"], f"copying the report from {board.host}")
    finally:
        board.shell(f"rm -rf {remote}", f"removing the report's copy on {board.host}")
    log.info("profile of %s (%s mode): %s", board.host, mode, out / "profile.md")
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="deploy.ship", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in ("deploy", "rollback", "profile"):
        cmd = sub.add_parser(name)
        cmd.add_argument("--from-env", action="store_true", help="take every option from NEURIT_* variables (make deploy)")
        cmd.add_argument("--board", help="user@host")
        cmd.add_argument("--ssh-port", type=int, default=22)
        cmd.add_argument("--ssh-opts", default="", help="extra ssh options, e.g. \"-i ~/.ssh/robot\"")
        cmd.add_argument("--prefix", default="/opt/neurit")
        if name == "deploy":
            cmd.add_argument("--bundle", type=Path, default=REPO / "models" / "default")
            cmd.add_argument("--config", type=Path, default=DEPLOY / "edge.toml")
        if name == "profile":
            cmd.add_argument("--mode", default="cpu", help="cpu or gpu")
            cmd.add_argument("--windows", type=int, default=300)
            cmd.add_argument("--paced-windows", type=int, default=20, help="windows stepped a window's time apart after those")
            cmd.add_argument("--out", type=Path, help="where the report goes (default out/profile/HOST-MODE)")
    return parser


def from_environment(args: argparse.Namespace) -> None:
    """Fill the options from the NEURIT_* variables the Makefile exports (unset or empty
    keeps the default)."""
    for name, variable in ENV_ARGS.items():
        value = os.environ.get(variable, "")
        if not value or not hasattr(args, name):
            continue
        if name in ("ssh_port", "windows", "paced_windows"):
            if not value.isdigit():
                what = "a port" if name == "ssh_port" else "a number"
                raise DeployInputError(f"{variable.removeprefix('NEURIT_')} {value!r} is not {what}")
            value = int(value)
        elif name in ("bundle", "config", "out"):
            value = Path(value)
        setattr(args, name, value)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging()

    def run() -> None:
        if args.from_env:
            from_environment(args)
        board = Board(args.board, args.ssh_port, args.ssh_opts, args.prefix)
        if args.command == "deploy":
            deploy(board, args.bundle, args.config)
        elif args.command == "profile":
            profile(board, args.mode, args.windows, args.out, args.paced_windows)
        else:
            rollback(board)

    return exit_status(run, {DeployInputError: 2, DeployError: 1}, log)


if __name__ == "__main__":
    sys.exit(main())
