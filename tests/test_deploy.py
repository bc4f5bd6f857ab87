"""make deploy and make rollback against a real sshd on 127.0.0.1, started with throwaway keys.

The "board" is this machine: its python3 builds the release venv, and it has no systemd, so
the deploy installs the release and says the service was not installed.
"""
from __future__ import annotations

import getpass
import json
import os
import shutil
import subprocess
import time
from pathlib import Path

import pytest

from conftest import free_port

pytestmark = pytest.mark.e2e

REPO = Path(__file__).resolve().parent.parent
SSHD = "/usr/sbin/sshd"


@pytest.fixture(scope="module")
def board(tmp_path_factory):
    """(ssh target, port, ssh options) of an sshd that lets in one throwaway key."""
    if not os.path.exists(SSHD) or shutil.which("rsync") is None:
        pytest.fail("the deploy tests need openssh-server and rsync: `make test` installs them")
    d = tmp_path_factory.mktemp("sshd")
    subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-f", str(d / "host_key")], check=True)
    subprocess.run(["ssh-keygen", "-q", "-t", "ed25519", "-N", "", "-C", "throwaway", "-f", str(d / "user_key")], check=True)
    shutil.copy(d / "user_key.pub", d / "authorized_keys")
    port = free_port()
    (d / "sshd_config").write_text(
        f"Port {port}\nListenAddress 127.0.0.1\nHostKey {d / 'host_key'}\nAuthorizedKeysFile {d / 'authorized_keys'}\n"
        f"PidFile {d / 'sshd.pid'}\nPasswordAuthentication no\nKbdInteractiveAuthentication no\nPubkeyAuthentication yes\n"
        "PermitRootLogin prohibit-password\nStrictModes no\nUsePAM no\n"
    )
    Path("/run/sshd").mkdir(exist_ok=True)  # sshd's privilege-separation directory
    sshd = subprocess.Popen([SSHD, "-D", "-e", "-f", str(d / "sshd_config")], stderr=open(d / "sshd.log", "w"))
    opts = (f"-i {d / 'user_key'} -o IdentitiesOnly=yes -o BatchMode=yes -o UserKnownHostsFile={d / 'known_hosts'} "
            "-o StrictHostKeyChecking=accept-new -o ConnectTimeout=5")
    target = f"{getpass.getuser()}@127.0.0.1"
    deadline = time.monotonic() + 15
    while subprocess.run(["ssh", "-p", str(port), *opts.split(), target, "true"], capture_output=True).returncode != 0:
        assert time.monotonic() < deadline, (d / "sshd.log").read_text()
        time.sleep(0.2)
    yield target, port, opts, d
    sshd.terminate()
    sshd.wait(10)


def make(target: str, args: list[str], timeout_s: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(["make", "--no-print-directory", "-C", str(REPO), target, *args], capture_output=True, text=True, timeout=timeout_s)


def on_board(board, command: str) -> subprocess.CompletedProcess:
    target, port, opts, _ = board
    return subprocess.run(["ssh", "-p", str(port), *opts.split(), target, command], capture_output=True, text=True, timeout=60)


def board_args(board, prefix: Path) -> list[str]:
    target, port, opts, _ = board
    return [f"BOARD={target}", f"SSH_PORT={port}", f"SSH_OPTS={opts}", f"PREFIX={prefix}"]


@pytest.fixture
def board_config(tmp_path, serial_pty) -> Path:
    config = tmp_path / "edge.toml"
    # A pty stands in for the IMU's port: the board's health check wants a serial device.
    config.write_text(f'[serial]\nport = "{serial_pty}"\n\n[zenoh]\nrobot_id = "r1"\nmulticast_scouting = false\n')
    return config


def releases(prefix: Path) -> list[str]:
    return sorted(p.name for p in (prefix / "releases").iterdir()) if (prefix / "releases").exists() else []


def test_deploy_second_deploy_and_rollback(board, tiny_bundle, board_config, tmp_path):
    prefix = tmp_path / "opt" / "neurit"
    args = board_args(board, prefix) + [f"BUNDLE={tiny_bundle}", f"CONFIG={board_config}"]

    first = make("deploy", args)
    assert first.returncode == 0, first.stderr
    assert "service was NOT installed" in first.stderr  # no systemd on this "board"
    [release] = releases(prefix)
    assert os.readlink(prefix / "current") == f"releases/{release}"
    version = on_board(board, f"{prefix}/current/venv/bin/neurit-edge --version")
    assert version.returncode == 0 and version.stdout.startswith("neurit-edge ")
    info = json.loads((prefix / "current" / "release.json").read_text())
    manifest = json.loads((tiny_bundle / "manifest.json").read_text())
    assert info["bundle_sha256"] == manifest["model"]["sha256"]
    assert (prefix / "current" / "bundle" / "model.onnx").read_bytes() == (tiny_bundle / "model.onnx").read_bytes()
    # The release runs: the same check the daemon's start makes, on the board.
    check = on_board(board, f"{prefix}/current/venv/bin/neurit-edge check --config {prefix}/current/edge.toml --bundle {prefix}/current/bundle")
    assert check.returncode == 0 and json.loads(check.stdout)["ok"]
    # Nothing secret travelled: no key material in what was shipped (the venv is built on the board).
    private_key = (board[3] / "user_key").read_text().splitlines()[1]
    shipped = [p for p in (prefix / "releases" / release).rglob("*") if p.is_file() and "venv" not in p.parts]
    assert {p.name for p in shipped} >= {"edge.toml", "release.json", "manifest.json", "model.onnx", "neurit-edge.service"}
    for path in shipped:
        assert private_key not in path.read_text(errors="ignore") and "PRIVATE KEY" not in path.read_text(errors="ignore")
    assert not on_board(board, "ls -d /tmp/neurit-deploy-* 2>/dev/null").stdout  # the staged copy is gone
    # The unit it would install under systemd is one systemd accepts, running this release's daemon.
    unit = on_board(board, f"NEURIT_PREFIX={prefix} {prefix}/bin/neurit-release unit")
    assert f"ExecStart={prefix}/current/venv/bin/neurit-edge run" in unit.stdout and "Type=notify" in unit.stdout
    (tmp_path / "neurit-edge.service").write_text(unit.stdout)
    verify = subprocess.run(["systemd-analyze", "verify", str(tmp_path / "neurit-edge.service")], capture_output=True, text=True)
    assert verify.returncode == 0, verify.stderr

    # make profile runs the board's own neurit-edge profile on its current bundle and brings the report back.
    report = tmp_path / "report"
    profiled = make("profile", board_args(board, prefix) + ["WINDOWS=12", "PACED_WINDOWS=2", f"PROFILE_OUT={report}"])
    assert profiled.returncode == 0, profiled.stderr
    result = json.loads((report / "profile.json").read_text())
    assert result["bundle"]["path"] == f"{prefix}/current/bundle" and result["bundle"]["sha256"] == info["bundle_sha256"]
    assert result["windows"] == 12 and result["paced"]["windows"] == 2 and result["providers"] == ["CPUExecutionProvider"]
    assert "| Indicator | Standby | CPU mode |" in (report / "profile.md").read_text()
    assert not on_board(board, "ls -d /tmp/neurit-profile-* 2>/dev/null").stdout

    second = make("deploy", args)
    assert second.returncode == 0, second.stderr
    old, new = releases(prefix)
    assert old == release and os.readlink(prefix / "current") == f"releases/{new}"

    back = make("rollback", board_args(board, prefix))
    assert back.returncode == 0, back.stderr
    assert os.readlink(prefix / "current") == f"releases/{old}" and f"current -> {old}" in back.stderr
    again = make("rollback", board_args(board, prefix))
    assert again.returncode != 0 and "no release before" in again.stderr
    assert os.readlink(prefix / "current") == f"releases/{old}"


def test_a_broken_bundle_is_refused_before_the_board_changes(board, tiny_bundle, board_config, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(tiny_bundle, broken)
    with open(broken / "model.onnx", "r+b") as f:  # one flipped byte: the checksum no longer matches
        f.seek(100)
        byte = f.read(1)
        f.seek(100)
        f.write(bytes([byte[0] ^ 0xFF]))
    prefix = tmp_path / "opt" / "neurit"
    result = make("deploy", board_args(board, prefix) + [f"BUNDLE={broken}", f"CONFIG={board_config}"])
    assert result.returncode != 0
    assert "refusing to deploy" in result.stderr and "sha256" in result.stderr
    assert not prefix.exists()
    assert not on_board(board, "ls -d /tmp/neurit-deploy-* 2>/dev/null").stdout


def test_a_release_that_fails_on_the_board_leaves_current_alone(board, tiny_bundle, board_config, tmp_path):
    prefix = tmp_path / "opt" / "neurit"
    good = make("deploy", board_args(board, prefix) + [f"BUNDLE={tiny_bundle}", f"CONFIG={board_config}"])
    assert good.returncode == 0, good.stderr
    [release] = releases(prefix)
    # Valid TOML that parses here, but this board has no GPU: the board's health check fails.
    gpu = tmp_path / "gpu.toml"
    gpu.write_text(board_config.read_text() + '\n[model]\nmode = "gpu"\n')
    bad = make("deploy", board_args(board, prefix) + [f"BUNDLE={tiny_bundle}", f"CONFIG={gpu}"])
    assert bad.returncode != 0
    assert "neither TensorRT nor CUDA" in bad.stderr and "failed its health check" in bad.stderr
    assert releases(prefix) == [release] and os.readlink(prefix / "current") == f"releases/{release}"


def test_make_passes_hostile_variables_as_data_not_commands(tmp_path):
    pwned = tmp_path / "pwned"
    cases = [
        ([f"BOARD=x' ; touch {pwned} ; echo '"], "is not user@host"),
        (["BOARD=u@h", "SSH_OPTS=-o 'Unbalanced"], "No closing quotation"),
        (["BOARD=u@h", "PREFIX=/opt/my neurit"], "PREFIX '/opt/my neurit' must be an absolute path"),
        (["BOARD=u@h", f"PREFIX=/opt/`touch {pwned}`"], "must be an absolute path"),
        (["BOARD=u@h", "SSH_PORT=22;id"], "SSH_PORT '22;id' is not a port"),
        (["BOARD=u@h", f"SSH_OPTS=-oProxyCommand=touch {pwned}"], "SSH_OPTS: ProxyCommand would run a command on this machine"),
        (["BOARD=u@h", f"SSH_OPTS=-o 'LocalCommand touch {pwned}' -o PermitLocalCommand=yes"],
         "LocalCommand, PermitLocalCommand would run a command"),
        (["BOARD=u@h", f"SSH_OPTS=-o 'Match exec \"touch {pwned}\"'"], "Match would run a command"),
    ]
    profile_cases = [
        (["BOARD=u@h", f"MODE=cpu; touch {pwned}"], "MODE 'cpu; touch"),
        (["BOARD=u@h", "WINDOWS=12 --out /etc"], "WINDOWS '12 --out /etc' is not a number"),
        (["BOARD=u@h", "WINDOWS=3"], "WINDOWS 3: at least 10"),
    ]
    for target, (args, message) in [("rollback", case) for case in cases] + [("profile", case) for case in profile_cases]:
        result = make(target, args, timeout_s=120)
        assert result.returncode != 0 and message in result.stderr, (args, result.stderr)
        assert "Traceback" not in result.stderr
    assert not pwned.exists()


def test_ssh_options_may_hold_quoted_paths_with_spaces(board, tmp_path):
    target, port, opts, d = board
    spaced = tmp_path / "keys with space"
    spaced.mkdir()
    shutil.copy(d / "user_key", spaced / "robot's key")
    (spaced / "robot's key").chmod(0o600)
    key = spaced / "robot's key"
    quoted_opts = opts.replace(f"-i {d / 'user_key'}", f'-i "{key}"')
    assert "robot's key" in quoted_opts
    result = make("rollback", [f"BOARD={target}", f"SSH_PORT={port}", f"SSH_OPTS={quoted_opts}", f"PREFIX={tmp_path / 'nothing'}"],
                  timeout_s=120)
    # ssh got in (it exits 255 when it cannot): the board side says there is nothing to roll back.
    assert result.returncode != 0 and "exit 255" not in result.stderr, result.stderr


def test_a_release_carries_only_the_bundles_own_files_and_no_local_paths(tiny_bundle, board_config, tmp_path):
    from deploy.ship import DeployError, stage

    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    secret = tmp_path / "secret.key"
    secret.write_text("PRIVATE KEY")
    (bundle / "notes").symlink_to(secret)
    info = stage(tmp_path / "release", bundle, board_config)
    shipped = sorted(p.name for p in (tmp_path / "release" / "bundle").iterdir())
    assert shipped == ["manifest.json", "model.onnx", "state.onnx", "state_keys.onnx", "velocity.onnx"]
    release_json = (tmp_path / "release" / "release.json").read_text()
    assert str(tmp_path) not in release_json and info["bundle"] == "bundle"

    (bundle / "model.onnx").unlink()
    (bundle / "model.onnx").symlink_to(tiny_bundle / "model.onnx")
    with pytest.raises(DeployError, match="is a symlink"):
        stage(tmp_path / "release2", bundle, board_config)


def test_a_release_with_ros2_asks_the_board_for_the_ros2_extra(tiny_bundle, board_config, tmp_path):
    from deploy.ship import DeployError, stage

    assert stage(tmp_path / "plain", tiny_bundle, board_config)["extras"] == []
    ros_config = tmp_path / "ros.toml"
    ros_config.write_text(board_config.read_text() + "\n[ros2]\nenabled = true\n")
    assert stage(tmp_path / "ros", tiny_bundle, ros_config)["extras"] == ["ros2"]
    # without a covariance model the odometry would have none: refused before anything ships
    bare = tmp_path / "bare"
    shutil.copytree(tiny_bundle, bare)
    manifest = json.loads((bare / "manifest.json").read_text())
    del manifest["covariance"]
    from edge.inference.bundle import write_manifest

    write_manifest(bare, manifest)
    with pytest.raises(DeployError, match="no covariance model"):
        stage(tmp_path / "ros-bare", bare, ros_config)
