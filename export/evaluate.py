"""A PyTorch velocity network behind the runtime's step/reset contract, so that training
validation runs the one evaluation path (``edge.offline.evaluation``) the bundles are scored by."""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

from edge.offline.evaluation import DatasetResult, evaluate_dataset
from edge.tracking.features import FeatureSpec
from firmware_io.recording import Recording


class TorchStepModel:
    """``step(window) -> velocity`` and ``reset()`` over a network's ``step(x, state)``."""

    def __init__(self, model: nn.Module, spec: FeatureSpec, device: torch.device) -> None:
        self.model, self._features, self.device = model, spec, device
        self.state = None
        self.reset()

    @property
    def features(self) -> FeatureSpec:
        return self._features

    def reset(self) -> None:
        self.state = self.model.initial_state(1, self.device)

    @torch.no_grad()
    def step(self, window: np.ndarray) -> np.ndarray:
        x = torch.from_numpy(np.ascontiguousarray(window, dtype=np.float32)[None]).to(self.device)
        velocity, self.state = self.model.step(x, self.state)
        return velocity[0].cpu().numpy()


def validate(model: nn.Module, spec: FeatureSpec, recordings: Mapping[str, Recording], device: torch.device) -> DatasetResult:
    """The network in eval mode over whole recordings, the state carried across each."""
    was_training = model.training
    model.eval()
    try:
        return evaluate_dataset(TorchStepModel(model, spec, device), recordings)
    finally:
        model.train(was_training)
