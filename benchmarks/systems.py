"""The systems the accuracy benchmark compares: the paper's baselines, NeurIT with and
without the magnetometer, and the ablations the paper reports.

A learned system is a network configuration (``export.architectures``) and the
``neurit-train`` flags that make it what it is; a classical one builds its filter
(``benchmarks.classical``). As in the paper, the baselines read accelerometer and
gyroscope only (six channels); NeurIT adds the body-frame derivative of the field.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from benchmarks.classical import ConstrainedEKF, Stationary, StrapdownNDI
from edge.tracking.pipeline import StepModel

GROUPS = ("reference", "baseline", "neurit", "ablation", "bundle")


@dataclass(frozen=True)
class System:
    name: str
    label: str
    group: str
    config: str | None = None  # network configuration, for learned systems
    train_args: tuple[str, ...] = ()  # neurit-train flags beyond data, budget and seed
    classical: Callable[[float, int, bool], StepModel] | None = None  # (rate, window, magnetometer) -> model
    needs_magnetometer: bool = False

    @property
    def learned(self) -> bool:
        return self.config is not None


SIX_AXIS = ("--no-magnetometer",)
# The paper's recipe (batch 72, 15 windows a step) needs a GPU's memory and speed; on a CPU
# TF-BRT trains as the shipped model did: 16 streams of 2 windows a step, Adam 5e-4.
NEURIT_CPU = ("--batch", "16", "--windows-per-step", "2", "--lr", "5e-4")

SYSTEMS: tuple[System, ...] = (
    System("stationary", "standing still", "reference", classical=lambda rate, window, _: Stationary(rate, window)),
    System("ndi", "NDI", "baseline", classical=lambda rate, window, _: StrapdownNDI(rate, window)),
    System("ekf", "EKF", "baseline", classical=lambda rate, window, mag: ConstrainedEKF(rate, window, mag)),
    System("ionet", "IONet", "baseline", "ionet", SIX_AXIS),
    System("ronin-lstm", "RoNIN (LSTM)", "baseline", "ronin-lstm", SIX_AXIS),
    System("ronin-resnet", "RoNIN (ResNet)", "baseline", "ronin-resnet", SIX_AXIS),
    System("llio", "LLIO", "baseline", "llio", SIX_AXIS),
    System("units", "UniTS (small)", "baseline", "units", SIX_AXIS),
    System("rfnet", "RF-Net (small)", "baseline", "rfnet", SIX_AXIS),
    System("neurit-no-mag", "NeurIT w/o magn", "neurit", "paper", NEURIT_CPU + SIX_AXIS),
    System("neurit", "NeurIT", "neurit", "paper", NEURIT_CPU, needs_magnetometer=True),
    # The family: the paper's architecture narrower, with fewer heads and a shorter state
    # (export.model.CONFIGS), trained with the same recipe.
    System("neurit-small", "NeurIT small", "neurit", "small", NEURIT_CPU, needs_magnetometer=True),
    System("neurit-tiny", "NeurIT tiny", "neurit", "tiny", NEURIT_CPU, needs_magnetometer=True),
    # Ablations (paper, Sec. "Ablation Study", "Augmentation Study", "Magnetometer Study").
    System("neurit-time-only", "NeurIT, time-only input", "ablation", "paper-time-only", NEURIT_CPU, needs_magnetometer=True),
    System("neurit-self-attention", "NeurIT, self-attention for BR", "ablation", "paper-self-attention", NEURIT_CPU,
           needs_magnetometer=True),
    System("neurit-position-loss", "NeurIT, position loss only", "ablation", "paper", NEURIT_CPU + ("--losses", "position"),
           needs_magnetometer=True),
    System("neurit-no-augment", "NeurIT, no augmentation", "ablation", "paper", NEURIT_CPU + ("--no-augment",),
           needs_magnetometer=True),
    System("neurit-raw-mag", "NeurIT, raw magnetometer", "ablation", "paper", NEURIT_CPU + ("--magnetometer-input", "raw"),
           needs_magnetometer=True),
)
BY_NAME = {s.name: s for s in SYSTEMS}


def select(names: list[str] | None) -> list[System]:
    """The named systems in table order (all of them without names)."""
    if not names:
        return list(SYSTEMS)
    unknown = [n for n in names if n not in BY_NAME]
    if unknown:
        raise ValueError(f"unknown system(s) {', '.join(unknown)}; choose from {', '.join(BY_NAME)}")
    return [s for s in SYSTEMS if s.name in names]
