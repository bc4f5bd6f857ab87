"""Streaming evaluation in PyTorch: a sequence's windows in order, the state carried across
all of them, exactly as the daemon steps the exported model."""
from __future__ import annotations

import numpy as np
import torch

from edge.features import FeatureSpec
from edge.metrics import trajectory_metrics
from edge.trajectory import integrate_velocity
from edge.windowing import window_starts
from export.data import Sequence
from export.model import TFBRT


@torch.no_grad()
def stream_velocity(model: TFBRT, features: np.ndarray, window: int, device: torch.device) -> np.ndarray:
    """Velocity (W * L, 2) for the complete windows of a normalised (N, C) feature array."""
    model.eval()
    starts = window_starts(len(features), window)
    state = model.initial_state(1, device)
    out = np.empty((len(starts) * window, 2), dtype=np.float32)
    for k, start in enumerate(starts):
        x = torch.from_numpy(features[start : start + window][None]).to(device)
        v, state = model.step(x, state)
        out[k * window : (k + 1) * window] = v[0].cpu().numpy()
    return out


def evaluate_sequences(model: TFBRT, sequences: list[Sequence], spec: FeatureSpec, device: torch.device) -> dict[str, float]:
    """Mean trajectory metrics over sequences, and the per-sequence ones."""
    per_sequence = []
    for seq in sequences:
        vel = stream_velocity(model, spec.normalise(seq.features), spec.window, device)
        n = len(vel)
        pos = integrate_velocity(seq.t_s[:n], vel, seq.pos_m[0])
        metrics = trajectory_metrics(seq.t_s[:n], pos, seq.pos_m[:n], spec.rate_hz)
        metrics["velocity_rmse_mps"] = float(np.sqrt(np.mean(np.sum((vel - seq.vel_mps[:n]) ** 2, axis=1))))
        metrics["sequence"] = seq.name
        per_sequence.append(metrics)
    keys = [k for k in per_sequence[0] if k != "sequence"]
    mean = {k: float(np.mean([m[k] for m in per_sequence])) for k in keys}
    mean["sequences"] = per_sequence
    return mean
