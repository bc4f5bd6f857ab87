"""The board runtime never loads torch, and imports point one way between floors."""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TORCH_FREE = ("firmware_io", "sim", "dataset_import", "edge")
# Which top-level packages each floor may import from the project.
ALLOWED = {
    "firmware_io": set(),
    "sim": {"firmware_io"},
    "dataset_import": {"sim", "firmware_io"},
    "edge": {"firmware_io"},
    "export": {"edge", "firmware_io"},
    "benchmarks": {"export", "edge", "firmware_io", "sim", "dataset_import"},
}


def modules_of(package: str) -> list[str]:
    return sorted(
        ".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
        for p in (ROOT / package).rglob("*.py")
    )


def test_board_packages_import_without_torch():
    modules = [m for pkg in TORCH_FREE for m in modules_of(pkg)]
    assert len(modules) > 5
    script = (
        "import importlib, json, sys\n"
        f"for m in {modules!r}: importlib.import_module(m)\n"
        "print(json.dumps(sorted(k for k in sys.modules if k == 'torch' or k.startswith('torch.'))))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.strip().splitlines()[-1]) == []


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_imports_point_one_way():
    project = set(ALLOWED)
    violations = []
    for package, allowed in ALLOWED.items():
        for path in (ROOT / package).rglob("*.py"):
            used = imported_packages(path) & project - {package}
            if used - allowed:
                violations.append(f"{path.relative_to(ROOT)} imports {sorted(used - allowed)}")
            if package in TORCH_FREE and "torch" in imported_packages(path):
                violations.append(f"{path.relative_to(ROOT)} imports torch")
    assert violations == []


# The rooms of edge/, lowest first: a room imports from itself and the rooms before it only.
EDGE_ROOMS = ("tracking", "inference", "transport", "service", "offline")


def edge_rooms_imported(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        modules = [a.name for a in node.names] if isinstance(node, ast.Import) else (
            [node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else [])
        names |= {m.split(".")[1] for m in modules if m.startswith("edge.") and m.count(".") >= 1}
    return names


def test_edge_lives_in_rooms_that_import_downwards():
    loose = sorted(p.name for p in (ROOT / "edge").glob("*.py"))
    assert loose == ["__init__.py", "cli.py"], "a module of edge/ outside its rooms"
    assert sorted(p.name for p in (ROOT / "edge").iterdir() if p.is_dir() and p.name != "__pycache__") == sorted(EDGE_ROOMS)
    violations = []
    for level, room in enumerate(EDGE_ROOMS):
        for path in (ROOT / "edge" / room).rglob("*.py"):
            above = edge_rooms_imported(path) - set(EDGE_ROOMS[: level + 1])
            if above:
                violations.append(f"{path.relative_to(ROOT)} imports edge.{sorted(above)}")
    assert violations == []


def test_the_daemon_and_its_tools_run_without_loading_scipy(tiny_bundle, recording_dir):
    """scipy.spatial alone costs a board 34 MB of resident memory: the daemon, profile and
    watch import, load a bundle and push a recording through the pipeline without it (and
    without rosbags, the ros2 extra, while ROS 2 is off)."""
    code = (
        "import json, sys\n"
        "import edge.service.daemon, edge.offline.profile, edge.transport.watch, edge.cli\n"
        "from edge.inference.backends import open_model\n"
        "from edge.inference.bundle import load_bundle\n"
        "from edge.tracking.pipeline import Tracker\n"
        "from firmware_io.recording import read_recording, wire_samples\n"
        f"tracker = Tracker(open_model(load_bundle({str(tiny_bundle)!r})))\n"
        f"results = tracker.push(wire_samples(read_recording({str(recording_dir)!r})))\n"
        "print(json.dumps([len(results), sorted(k for k in sys.modules if k.split('.')[0] in ('scipy', 'rosbags'))]))\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert done.returncode == 0, done.stderr
    windows, scipy_modules = json.loads(done.stdout)
    assert windows >= 3 and scipy_modules == []


def test_the_daemon_leaves_openssl_and_subprocess_unloaded():
    """hashlib's OpenSSL (3.5 MB resident), subprocess and importlib.metadata stay out of
    the daemon unless a part that needs them is switched on (ROS 2, tegrastats, --version)."""
    script = (
        "import json, sys\n"
        "import edge.service.daemon, edge.cli\n"
        "from edge.inference.bundle import load_bundle\n"
        "edge.cli.build_parser().parse_args(['run', '--config', 'edge.toml'])\n"
        "load_bundle('models/default')\n"
        "print(json.dumps(sorted(m for m in ('_hashlib', 'hashlib', 'subprocess', 'importlib.metadata') if m in sys.modules)))\n"
    )
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout.strip().splitlines()[-1]) == []
