"""The board in a box (deploy/board-in-a-box) end to end: make deploy to an emulated aarch64
board booted with systemd, the service on an emulated CH110 publishing every window over
Zenoh to a watcher here, velocities equal to x86's, a second release and make rollback.

It needs the box built (`deploy/board-in-a-box build`, about 10 minutes, cached), so a fresh
machine's CI leaves it out with that reason; NEURIT_BOX_BUILD=1 builds it first. It takes
about 10 minutes (two installs under emulation); `benchmarks/board_in_a_box.py` runs the
same steps on a 2-minute recording and commits its result.
"""
from __future__ import annotations

import glob
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from benchmarks.board_in_a_box import BOX_DIR, BOX_SCRIPT, Box, board_in_a_box, jetpack_python, profile_here

pytestmark = [pytest.mark.e2e, pytest.mark.slow]

REPO = Path(__file__).resolve().parent.parent


def aarch64_registered() -> str | None:
    """Why aarch64 programs cannot run here, or None."""
    if os.path.exists("/proc/sys/fs/binfmt_misc/qemu-aarch64"):
        return None
    if os.geteuid() != 0 and subprocess.run(["sudo", "-n", "true"], capture_output=True).returncode != 0:
        return "binfmt_misc's aarch64 interpreter is not registered and this user cannot register it (root or sudo -n)"
    if not os.path.exists("/proc/sys/fs/binfmt_misc/status") and not os.path.isdir("/proc/sys/fs/binfmt_misc"):
        return "this kernel has no binfmt_misc: aarch64 programs cannot run"
    return None


@pytest.fixture(scope="module")
def box() -> Box:
    if why := aarch64_registered():
        pytest.skip(why)
    box = Box(BOX_DIR, 2222)
    if not box.built:
        if os.environ.get("NEURIT_BOX_BUILD") != "1":
            pytest.skip(f"the board in a box is not built in {BOX_DIR} (deploy/board-in-a-box build, about 10 minutes; "
                        "NEURIT_BOX_BUILD=1 builds it here)")
        subprocess.run([str(BOX_SCRIPT), "build"], check=True, env=dict(os.environ, BOX_DIR=str(BOX_DIR)), timeout=1800)
    return box


def test_deploy_run_watch_rollback_on_the_box(box, tmp_path):
    result = board_in_a_box(tmp_path, box, source=REPO, seconds=6.0, speed=0.1, profile=False, parity_windows=2, jetpack=False)
    daemon, deploy = result["daemon"], result["deploy"]
    assert result["box"]["init"] == "systemd", "the box booted no systemd: the unit was not run"
    assert daemon["expected_windows"] == 6 and daemon["every_window"], daemon
    assert daemon["decoder"]["dropped_samples"] == 0 and daemon["decoder"]["lost_bytes"] == 0, daemon["decoder"]
    # the service ran under the box's systemd, its watchdog armed, never restarted
    assert daemon["watchdog"]["held"], daemon["watchdog"]
    assert result["unit"]["checked"] and result["unit"]["passed"], result["unit"]
    assert result["parity"]["within"], result["parity"]
    assert result["emulation"]["box"]["machine"] == "aarch64"
    assert deploy["rolled_back"], deploy
    assert deploy["service_after_rollback"]["ActiveState"] == "active", deploy
    if "mounts_left" in result["box"]:
        assert result["box"]["mounts_left"] == 0


def python310() -> str | None:
    """A Python 3.10 interpreter (JetPack 5's and 6's), on the path or under pyenv."""
    for candidate in [shutil.which("python3.10"), *sorted(glob.glob(os.path.expanduser("~/.pyenv/versions/3.10*/bin/python3.10")))]:
        if candidate and subprocess.run([candidate, "-c", "import venv"], capture_output=True).returncode == 0:
            return candidate
    return None


def test_the_edge_extra_installs_and_profiles_under_jetpacks_python_310(tmp_path):
    interpreter = python310()
    if interpreter is None:
        pytest.skip("no Python 3.10 interpreter here (JetPack's): python3.10 on the path or under ~/.pyenv")
    x86 = profile_here([sys.executable, "-m", "edge.cli"], REPO / "models" / "default", tmp_path / "profile-x86")
    result = jetpack_python(REPO, interpreter, x86, tmp_path)
    assert result["python310"].startswith("Python 3.10")
    assert result["profile"]["same_keys"], result["profile"]
    # what a JetPack board's pip would take: the edge extra's compiled parts as cp310 aarch64 wheels
    names = " ".join(result["cp310_aarch64_wheels"])
    for package in ("numpy", "scipy", "onnxruntime", "eclipse_zenoh"):
        assert f"{package}-" in names and "aarch64" in names, names
