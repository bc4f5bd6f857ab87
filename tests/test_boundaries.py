"""The board runtime never loads torch, and imports point one way between floors."""
from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TORCH_FREE = ("firmware_io", "sim", "edge")
# Which top-level packages each floor may import from the project.
ALLOWED = {
    "firmware_io": set(),
    "sim": {"firmware_io"},
    "edge": {"firmware_io"},
    "export": {"edge", "firmware_io"},
    "benchmarks": {"export", "edge", "firmware_io", "sim"},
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
