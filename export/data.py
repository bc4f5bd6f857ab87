"""Training data: recordings in the reference layout turned into features and targets.

Features come from ``edge.tracking.features`` on the samples a CH110 would deliver for the
recording (``firmware_io.recording.wire_samples``): the daemon computes the same numbers.
Targets are the ground-truth velocity (central differences of the measured positions)
and the positions themselves, in the navigation frame.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from edge.tracking.features import FeatureSpec, raw_features
from edge.tracking.trajectory import velocity_from_positions
from firmware_io.recording import Recording, read_split, wire_samples

log = logging.getLogger(__name__)


class DataError(ValueError):
    pass


@dataclass(frozen=True)
class Sequence:
    name: str
    t_s: np.ndarray  # (N,)
    features: np.ndarray  # (N, C) float32, not normalised
    vel_mps: np.ndarray  # (N, 2) float32, navigation frame
    pos_m: np.ndarray  # (N, 2) float64, relative to the first sample

    def __len__(self) -> int:
        return len(self.t_s)


def load_sequence(name: str, recording: Recording, spec: FeatureSpec) -> Sequence:
    """Unnormalised features in ``spec``'s channels and the ground-truth targets."""
    if recording.groundtruth is None:
        raise DataError(f"{name}: no groundtruth.npy; training and validation need ground truth")
    if spec.magnetometer and not recording.has_magnetometer:
        raise DataError(f"{name}: has no magnetometer, unlike the rest of the data; train with --no-magnetometer")
    samples = wire_samples(recording)
    features, _ = raw_features(
        samples["t_s"], samples["acc_mps2"], samples["gyro_radps"], samples["mag_uT"], samples["quat_wxyz"], spec
    )
    pos = recording.groundtruth.pos_m[:, :2]
    pos = pos - pos[0]
    vel = velocity_from_positions(samples["t_s"], pos)
    return Sequence(name, samples["t_s"], features.astype(np.float32), vel.astype(np.float32), pos)


def read_training_split(root: Path | str, split: str) -> dict[str, Recording]:
    """A split's recordings; a split without any is an error naming the expected layout."""
    recordings = read_split(root, split)
    if not recordings:
        raise DataError(f"{root}: no sequences in split {split!r} (expected {Path(root) / split}/<sequence>/rawdata.npy)")
    log.info("%s/%s: %d sequences, %.1f min", root, split, len(recordings),
             sum(len(r) / r.rate_hz for r in recordings.values()) / 60)
    return recordings


def fit_feature_spec(sequences: list[Sequence], spec: FeatureSpec) -> FeatureSpec:
    """The spec with its normalisation fitted to the sequences' raw features."""
    return spec.fitted(np.concatenate([s.features for s in sequences]).astype(np.float64))


class StreamBatcher:
    """``batch`` streams, each walking one training sequence window after window.

    Every call gives each stream its next ``windows`` consecutive windows, so the
    recurrent state carried from call to call ages as it does at test time. A stream that
    reaches the end of its sequence starts over on a random sequence at a random offset,
    with a fresh state and a fresh random rotation about the vertical (the augmentation,
    constant along a stream so the state sees one consistent frame).
    """

    def __init__(self, sequences: list[Sequence], batch: int, windows: int, window: int, rng: np.random.Generator, augment: bool = True) -> None:
        usable = [s for s in sequences if len(s) >= windows * window + window]
        if not usable:
            raise DataError(f"no training sequence holds {windows * window + window} samples ({windows} windows of {window})")
        self.sequences, self.batch, self.windows, self.window = usable, batch, windows, window
        self.rng, self.augment = rng, augment
        lengths = np.array([len(s) for s in usable], dtype=np.float64)
        self._weights = lengths / lengths.sum()
        self._streams = [self._new_stream() for _ in range(batch)]

    @property
    def samples_per_call(self) -> int:
        return self.batch * self.windows * self.window

    def _new_stream(self) -> list:
        seq = int(self.rng.choice(len(self.sequences), p=self._weights))
        angle = float(self.rng.uniform(0, 2 * np.pi)) if self.augment else 0.0
        return [seq, int(self.rng.integers(0, self.window)), angle, True]

    def next(self) -> dict[str, np.ndarray]:
        span = self.windows * self.window
        x = np.empty((self.batch, span, self.sequences[0].features.shape[1]), dtype=np.float32)
        vel = np.empty((self.batch, span, 2), dtype=np.float32)
        pos = np.empty((self.batch, span, 2), dtype=np.float32)
        dt = np.empty((self.batch, span), dtype=np.float32)
        fresh = np.zeros(self.batch, dtype=bool)
        angles = np.empty(self.batch, dtype=np.float32)
        for b, stream in enumerate(self._streams):
            if stream[1] + span > len(self.sequences[stream[0]]):
                stream[:] = self._new_stream()
            seq_index, start, angle, is_new = stream
            seq = self.sequences[seq_index]
            sl = slice(start, start + span)
            x[b], vel[b] = seq.features[sl], seq.vel_mps[sl]
            pos[b] = seq.pos_m[sl] - seq.pos_m[start]
            t = seq.t_s[max(start - 1, 0) : start + span]
            dt[b] = np.diff(t) if start > 0 else np.concatenate([[np.median(np.diff(t))], np.diff(t)])
            fresh[b], angles[b] = is_new, angle
            stream[1], stream[3] = start + span, False
        shape = (self.batch, self.windows, self.window)
        return {
            "x": x.reshape(*shape, -1),
            "vel": vel.reshape(*shape, 2),
            "pos": pos.reshape(*shape, 2),
            "dt": dt.reshape(shape),
            "fresh": fresh,
            "angle": angles,
        }


class RandomWindowBatcher:
    """``batch`` windows from random places in the training sequences, for networks that
    carry no state from window to window (RoNIN's training draws windows the same way,
    at a stride of 10 with a random shift). Each window gets its own random rotation about
    the vertical; the arrays have the layout of ``StreamBatcher``'s with one window per stream.
    """

    def __init__(self, sequences: list[Sequence], batch: int, window: int, rng: np.random.Generator, augment: bool = True) -> None:
        usable = [s for s in sequences if len(s) > window]
        if not usable:
            raise DataError(f"no training sequence holds more than one window of {window} samples")
        self.sequences, self.batch, self.window, self.rng, self.augment = usable, batch, window, rng, augment
        lengths = np.array([len(s) - window for s in usable], dtype=np.float64)
        self._weights = lengths / lengths.sum()
        self.windows = 1

    @property
    def samples_per_call(self) -> int:
        return self.batch * self.window

    def next(self) -> dict[str, np.ndarray]:
        L = self.window
        x = np.empty((self.batch, 1, L, self.sequences[0].features.shape[1]), dtype=np.float32)
        vel = np.empty((self.batch, 1, L, 2), dtype=np.float32)
        pos = np.empty((self.batch, 1, L, 2), dtype=np.float32)
        dt = np.empty((self.batch, 1, L), dtype=np.float32)
        for b, k in enumerate(self.rng.choice(len(self.sequences), size=self.batch, p=self._weights)):
            seq = self.sequences[k]
            start = int(self.rng.integers(1, len(seq) - L + 1))
            x[b, 0], vel[b, 0] = seq.features[start : start + L], seq.vel_mps[start : start + L]
            pos[b, 0] = seq.pos_m[start : start + L] - seq.pos_m[start]
            dt[b, 0] = np.diff(seq.t_s[start - 1 : start + L])
        angles = self.rng.uniform(0, 2 * np.pi, self.batch) if self.augment else np.zeros(self.batch)
        return {"x": x, "vel": vel, "pos": pos, "dt": dt, "fresh": np.ones(self.batch, dtype=bool), "angle": angles.astype(np.float32)}
