"""Power readings: Jetson INA3221 (sysfs), ``tegrastats``, or Intel RAPL; else "unavailable".

Each reader's ``read()`` returns ``{"source": ..., "total_mw": ..., "rails_mw": {...}}``
or None when it has nothing yet. ``open_power`` picks the first that works on this
machine (``auto``) or the one asked for, and otherwise one that always says unavailable.
"""
from __future__ import annotations

import logging
import re
import shutil
import threading
import time
from pathlib import Path

log = logging.getLogger(__name__)

UNAVAILABLE = {"source": "unavailable"}


class Ina3221:
    """Jetson Orin/Xavier power monitor. hwmon layout: ``in{N}_label``, ``in{N}_input`` (mV),
    ``curr{N}_input`` (mA); JetPack 4 iio layout: ``rail_name_{N}``, ``in_power{N}_input`` (mW)."""

    def __init__(self, sysfs_root: str = "/sys") -> None:
        self.rails: dict[str, tuple] = {}
        for name_file in sorted(Path(sysfs_root).glob("bus/i2c/devices/*/name")):
            if name_file.read_text().strip() != "ina3221":
                continue
            device = name_file.parent
            for label in sorted(device.glob("hwmon/hwmon*/in*_label")):
                n = re.match(r"in(\d+)_label", label.name).group(1)
                volts, amps = label.parent / f"in{n}_input", label.parent / f"curr{n}_input"
                if volts.exists() and amps.exists():
                    self.rails[label.read_text().strip()] = ("vi", volts, amps)
            for rail in sorted(device.glob("iio:device*/rail_name_*")):
                n = rail.name.rsplit("_", 1)[1]
                power = rail.parent / f"in_power{n}_input"
                if power.exists():
                    self.rails[rail.read_text().strip()] = ("p", power)
        if not self.rails:
            raise FileNotFoundError(f"no INA3221 power monitor under {sysfs_root}/bus/i2c/devices")

    def read(self) -> dict | None:
        rails = {}
        for name, spec in self.rails.items():
            try:
                if spec[0] == "vi":
                    rails[name] = float(spec[1].read_text()) * float(spec[2].read_text()) / 1000.0
                else:
                    rails[name] = float(spec[1].read_text())
            except (OSError, ValueError):
                continue
        if not rails:
            return None
        total = rails.get("VDD_IN", sum(rails.values()))
        return {"source": "ina3221", "total_mw": total, "rails_mw": rails}

    def close(self) -> None:
        pass


TEGRA_RAIL = re.compile(r"\b([A-Z][A-Z0-9_]+) (\d+)(?:mW)?/(\d+)(?:mW)?(?:/\d+(?:mW)?)?")


def parse_tegrastats(line: str) -> dict | None:
    """Rails (current mW) of one tegrastats line, e.g. ``VDD_IN 5021mW/4980mW``."""
    rails = {name: float(cur) for name, cur, _ in TEGRA_RAIL.findall(line) if name.startswith(("VDD", "POM", "VIN"))}
    if not rails:
        return None
    total = rails.get("VDD_IN", rails.get("POM_5V_IN", sum(rails.values())))
    reading = {"source": "tegrastats", "total_mw": total, "rails_mw": rails}
    ram = re.search(r"RAM (\d+)/(\d+)MB", line)
    if ram:
        reading["ram_used_mb"] = int(ram.group(1))
    gpu = re.search(r"GR3D_FREQ (\d+)%", line)
    if gpu:
        reading["gpu_percent"] = int(gpu.group(1))
    return reading


class Tegrastats:
    """Runs ``tegrastats`` and keeps its latest line (a reader thread; the daemon never waits on it)."""

    def __init__(self, command: str = "tegrastats", interval_ms: int = 1000) -> None:
        import subprocess  # 0.6 MB of modules resident that only this reader needs

        if shutil.which(command) is None:
            raise FileNotFoundError(f"{command} not found")
        self._process = subprocess.Popen([command, "--interval", str(interval_ms)], stdout=subprocess.PIPE, text=True)
        self._latest: dict | None = None
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        for line in self._process.stdout:
            parsed = parse_tegrastats(line)
            if parsed:
                self._latest = parsed

    def read(self) -> dict | None:
        return self._latest

    def close(self) -> None:
        import subprocess

        self._process.terminate()
        try:
            self._process.wait(timeout=2)
        except subprocess.TimeoutExpired:
            self._process.kill()


class Rapl:
    """Intel RAPL package energy counter (µJ, wrapping at ``max_energy_range_uj``)."""

    def __init__(self, sysfs_root: str = "/sys") -> None:
        self.path = Path(sysfs_root) / "class/powercap/intel-rapl:0"
        self.energy = self.path / "energy_uj"
        self.range = float((self.path / "max_energy_range_uj").read_text())
        self._last = (time.monotonic(), float(self.energy.read_text()))

    def read(self) -> dict | None:
        now, energy = time.monotonic(), float(self.energy.read_text())
        (then, before), self._last = self._last, (now, energy)
        if now - then <= 0:
            return None
        used = energy - before if energy >= before else energy + self.range - before
        return {"source": "rapl", "total_mw": used / (now - then) / 1000.0, "rails_mw": {"package": used / (now - then) / 1000.0}}

    def close(self) -> None:
        pass


class Unavailable:
    def read(self) -> dict:
        return dict(UNAVAILABLE)

    def close(self) -> None:
        pass


PowerSource = Ina3221 | Tegrastats | Rapl | Unavailable  # each: read() -> a reading or None, close()


def open_power(source: str = "auto", sysfs_root: str = "/sys", tegrastats: str = "tegrastats") -> PowerSource:
    makers = {
        "ina3221": lambda: Ina3221(sysfs_root),
        "tegrastats": lambda: Tegrastats(tegrastats),
        "rapl": lambda: Rapl(sysfs_root),
    }
    order = list(makers) if source == "auto" else ([source] if source in makers else [])
    for name in order:
        try:
            reader = makers[name]()
            log.info("power: reading %s", name)
            return reader
        except (OSError, ValueError) as exc:
            log.info("power: %s not available (%s)", name, exc)
    log.info("power: unavailable on this machine")
    return Unavailable()
