"""A PyTorch velocity network behind the runtime's step/reset contract, so that training
validation runs the one evaluation path (``edge.offline.evaluation``) the bundles are scored by.

``validate`` steps every recording's windows in one batch: the daemon's pipeline runs once
to collect the windows it would hand the model (and where it resets the state), the network
steps all the recordings' streams together, and the pipeline runs again with those
velocities replayed, window by window. The network sees exactly the windows, in the order
and with the resets, that ``TorchStepModel`` would; it runs once per window index instead
of once per window, which is what makes scoring small networks on dozens of recordings cheap.
"""
from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torch import nn

from edge.offline.evaluation import DatasetResult, evaluate_recording, mean_metrics, track_windows
from edge.tracking.features import FeatureSpec
from firmware_io.recording import Recording, wire_samples

VALIDATION_BATCH = 32  # streams stepped together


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


class WindowRecorder:
    """A stand-in model that keeps every window it is given, split into streams at each
    reset, and answers zero velocity."""

    def __init__(self, spec: FeatureSpec) -> None:
        self._features = spec
        self.streams: list[list[np.ndarray]] = []

    @property
    def features(self) -> FeatureSpec:
        return self._features

    def reset(self) -> None:
        if not self.streams or self.streams[-1]:
            self.streams.append([])

    def step(self, window: np.ndarray) -> np.ndarray:
        self.streams[-1].append(np.array(window, dtype=np.float32))
        return np.zeros((self._features.window, 2), dtype=np.float32)


class VelocityReplay:
    """A stand-in model that answers the velocities computed beforehand for the windows
    ``WindowRecorder`` kept, in the same order; a different window is an error."""

    def __init__(self, spec: FeatureSpec, windows: list[np.ndarray], velocities: list[np.ndarray]) -> None:
        self._features = spec
        self._windows, self._velocities, self._next = windows, velocities, 0

    @property
    def features(self) -> FeatureSpec:
        return self._features

    def reset(self) -> None:
        pass

    def step(self, window: np.ndarray) -> np.ndarray:
        i = self._next
        if i >= len(self._windows) or not np.array_equal(np.asarray(window, dtype=np.float32), self._windows[i]):
            raise RuntimeError(f"window {i} differs from the one recorded: the pipeline is not deterministic")
        self._next += 1
        return self._velocities[i]


@torch.no_grad()
def step_streams(model: nn.Module, streams: list[list[np.ndarray]], device: torch.device,
                 batch: int = VALIDATION_BATCH) -> list[list[np.ndarray]]:
    """Each stream's velocities, its state starting from the initial one: ``batch`` streams
    stepped together, the shorter ones padded with zeros that nothing reads."""
    out: list[list[np.ndarray]] = []
    for first in range(0, len(streams), batch):
        group = streams[first : first + batch]
        steps = max(len(s) for s in group)
        shape = group[0][0].shape
        x = np.zeros((len(group), steps, *shape), dtype=np.float32)  # (B, N, L, C)
        for row, stream in enumerate(group):
            x[row, : len(stream)] = np.stack(stream)
        x_t = torch.from_numpy(x).to(device)
        state = model.initial_state(len(group), device)
        velocities = []
        for n in range(steps):
            velocity, state = model.step(x_t[:, n], state)  # (B, L, 2)
            velocities.append(velocity.cpu().numpy())
        v = np.stack(velocities, axis=1)  # (B, N, L, 2)
        out += [list(v[row, : len(stream)]) for row, stream in enumerate(group)]
    return out


def validate(model: nn.Module, spec: FeatureSpec, recordings: Mapping[str, Recording], device: torch.device,
             batch: int = VALIDATION_BATCH) -> DatasetResult:
    """The network in eval mode over whole recordings, the state carried across each and
    reset where the pipeline resets it; the recordings stepped ``batch`` at a time."""
    recorders = {name: WindowRecorder(spec) for name in recordings}
    for name, recording in recordings.items():  # the windows only: the zero velocities need no scoring
        track_windows(recorders[name], wire_samples(recording))
    streams = {name: [stream for stream in recorder.streams if stream] for name, recorder in recorders.items()}
    was_training = model.training
    model.eval()
    try:
        velocities = iter(step_streams(model, [stream for own in streams.values() for stream in own], device, batch))
    finally:
        model.train(was_training)
    results = []
    for name, recording in recordings.items():
        replayed = [next(velocities) for _ in streams[name]]
        replay = VelocityReplay(spec, [w for stream in streams[name] for w in stream], [v for vs in replayed for v in vs])
        results.append(evaluate_recording(replay, recording, name))
    return DatasetResult("anchor", mean_metrics(results), results)
