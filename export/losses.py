"""The paper's three losses, the baselines' displacement loss, and the
coefficient-of-variation weighting that combines several."""
from __future__ import annotations

import math

import torch

MIN_SPEED_FOR_DIRECTION_MPS = 0.05


def window_positions(vel: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """Velocity (..., L, 2) integrated over each window with the real dt (..., L), from zero
    at the window's start: p_k = sum_{j<=k} v_j dt_j, less the first sample's own step."""
    steps = vel * dt.unsqueeze(-1)
    return torch.cumsum(steps, dim=-2) - steps[..., :1, :]


def velocity_loss(vel: torch.Tensor, vel_gt: torch.Tensor) -> torch.Tensor:
    """L_v = sqrt(mean |v - v^g|^2)."""
    return torch.sqrt(torch.mean(torch.sum((vel - vel_gt) ** 2, dim=-1)) + 1e-12)


def position_loss(vel: torch.Tensor, pos_gt: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """L_p = sqrt(mean |p - p^g|^2), positions relative to each window's first sample."""
    pos = window_positions(vel, dt)
    rel_gt = pos_gt - pos_gt[..., :1, :]
    return torch.sqrt(torch.mean(torch.sum((pos - rel_gt) ** 2, dim=-1)) + 1e-12)


def displacement_loss(vel: torch.Tensor, pos_gt: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """L_d = sqrt(mean |d - d^g|^2) of each window's displacement, first to last sample
    (what IONet and LLIO regress)."""
    moved = window_positions(vel, dt)[..., -1, :]
    moved_gt = pos_gt[..., -1, :] - pos_gt[..., 0, :]
    return torch.sqrt(torch.mean(torch.sum((moved - moved_gt) ** 2, dim=-1)) + 1e-12)


def orientation_loss(vel: torch.Tensor, vel_gt: torch.Tensor) -> torch.Tensor:
    """L_o = sqrt(mean |v/|v| - v^g/|v^g||^2) over samples where the truth moves.

    At rest the direction of motion does not exist, so those samples are left out; the
    prediction's norm is softened so a near-zero prediction has a finite gradient.
    """
    speed_gt = torch.linalg.vector_norm(vel_gt, dim=-1, keepdim=True)
    moving = (speed_gt > MIN_SPEED_FOR_DIRECTION_MPS).squeeze(-1)
    unit = vel / torch.sqrt(torch.sum(vel**2, dim=-1, keepdim=True) + 1e-4)
    unit_gt = vel_gt / speed_gt.clamp_min(1e-6)
    err = torch.sum((unit - unit_gt) ** 2, dim=-1)
    count = moving.sum().clamp_min(1)
    return torch.sqrt(torch.sum(err * moving) / count + 1e-12)


LOSSES = ("velocity", "position", "orientation", "displacement")


def training_losses(names: tuple[str, ...], vel: torch.Tensor, vel_gt: torch.Tensor, pos_gt: torch.Tensor, dt: torch.Tensor) -> torch.Tensor:
    """The named losses of a batch, stacked in the order given."""
    compute = {
        "velocity": lambda: velocity_loss(vel, vel_gt),
        "position": lambda: position_loss(vel, pos_gt, dt),
        "orientation": lambda: orientation_loss(vel, vel_gt),
        "displacement": lambda: displacement_loss(vel, pos_gt, dt),
    }
    return torch.stack([compute[name]() for name in names])


class CoVWeighting:
    """Coefficient-of-variation loss weighting (Groenendijk et al., 2021).

    Each loss is tracked as the ratio of its current value to its running mean; a loss
    whose ratio still varies a lot relative to its mean is still being learned and gets
    more weight: w_i = (sigma_i / mu_i) / sum_j (sigma_j / mu_j), with the running mean
    and variance of the ratios (Welford). The first step weights all losses equally.

    Left alone, a loss that falls fast early (the direction of motion) takes nearly all
    the weight and a loss still stuck at its initial level (the speed) is never learned,
    because its ratio hardly varies. Every weight is therefore kept at ``floor`` or more.
    """

    def __init__(self, count: int, floor: float = 0.2) -> None:
        if not 0.0 <= floor * count <= 1.0:
            raise ValueError(f"weight floor {floor} is impossible for {count} losses")
        self.count = count
        self.floor = floor
        self.steps = 0
        self.loss_mean = torch.zeros(count, dtype=torch.float64)
        self.ratio_mean = torch.zeros(count, dtype=torch.float64)
        self.ratio_m2 = torch.zeros(count, dtype=torch.float64)

    def weights(self, losses: torch.Tensor) -> torch.Tensor:
        values = losses.detach().double().cpu()
        self.steps += 1
        if self.steps == 1:
            self.loss_mean = values.clone()
            ratio = torch.ones(self.count, dtype=torch.float64)
        else:
            ratio = values / self.loss_mean.clamp_min(1e-12)
            self.loss_mean += (values - self.loss_mean) / self.steps
        delta = ratio - self.ratio_mean
        self.ratio_mean += delta / self.steps
        self.ratio_m2 += delta * (ratio - self.ratio_mean)
        if self.steps < 2:
            return torch.full((self.count,), 1.0 / self.count, dtype=losses.dtype, device=losses.device)
        std = torch.sqrt(self.ratio_m2 / (self.steps - 1))
        cov = std / self.ratio_mean.clamp_min(1e-12)
        total = cov.sum()
        w = cov / total if total > 0 and math.isfinite(float(total)) else torch.full_like(cov, 1.0 / self.count)
        w = self.floor + (1.0 - self.floor * self.count) * w
        return w.to(dtype=losses.dtype, device=losses.device)

    def state_dict(self) -> dict:
        return {"steps": self.steps, "loss_mean": self.loss_mean, "ratio_mean": self.ratio_mean, "ratio_m2": self.ratio_m2}

    def load_state_dict(self, d: dict) -> None:
        self.steps = int(d["steps"])
        self.loss_mean, self.ratio_mean, self.ratio_m2 = d["loss_mean"], d["ratio_mean"], d["ratio_m2"]
