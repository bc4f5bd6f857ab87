"""The tracking pipeline, shared by the live daemon and offline replay.

    samples -> stream check -> gap handling -> features -> windows -> model step -> poses

- Stream check: before the first window, the stream's rate and channels must match the
  bundle (rate within 5 %, a magnetometer if the model reads one, an orientation).
- Gaps (in device time): a short one (up to ``fill_max_s``) is filled by interpolating
  between the samples either side, and the window is flagged ``gap_filled``; a longer
  one, or time going backwards, drops the partial window, resets the features and the
  model's state, and flags the next window ``state_reset``. Dead reckoning cannot know
  how the robot moved meanwhile: the pose carries on from where it was.
- Poses: velocity integrated with the real timestamps from the last pose; heading the
  body's yaw from the device orientation the velocities are expressed in, turned by the
  IMU's mounting; course the direction of motion (``edge.tracking.trajectory``). With
  ``direction = "fused"`` a filter (``edge.tracking.fusion``) gives position, velocity and heading
  instead, and flags the windows it found at rest ``at_rest``.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from functools import partial
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from edge.tracking.features import FeatureSpec, FeatureStream
from edge.tracking.fusion import PlanarFilter, RestDetector, noise_for
from edge.tracking.trajectory import DIRECTIONS, along_heading, body_yaw_rad, course_from_motion, integrate_velocity
from edge.tracking.uncertainty import Extent, extent_along
from edge.tracking.windowing import WindowAssembler
from firmware_io.rotations import quat_normalize, quat_rotate, wrap_angle
from firmware_io.schema import SAMPLE_DTYPE

log = logging.getLogger(__name__)

CHECK_SAMPLES = 100
IDENTITY_QUAT = np.array([1.0, 0.0, 0.0, 0.0])


class StepModel(Protocol):
    """The runtime's model contract: the features it reads, one window in, velocity out."""

    @property
    def features(self) -> FeatureSpec: ...

    def step(self, window: np.ndarray) -> np.ndarray:
        """Velocity (L, 2) in m/s for one feature window (L, C); advances the state."""

    def reset(self) -> None:
        """Back to the initial state, as at the start of a stream."""


class StreamMismatch(RuntimeError):
    """The sensor stream is not what the bundle was trained on."""


@dataclass
class WindowResult:
    seq: int
    t_s: np.ndarray  # (L,)
    vel_mps: np.ndarray  # (L, 2)
    pos_m: np.ndarray  # (L, 2)
    heading_rad: np.ndarray  # (L,) the body's yaw
    course_rad: np.ndarray  # (L,) the direction of motion
    gyro_body_radps: np.ndarray  # (L, 3) angular rate in the body frame
    extent: np.ndarray  # (L, 3) elapsed_s, distance_m, turned_rad since the track started (edge.tracking.uncertainty)
    flags: tuple[str, ...]
    last_arrival_s: float  # host receive time (monotonic) of the window's last sample
    preprocess_ms: float
    model_ms: float
    # the heading less the device orientation's body yaw at the last sample: what the fused
    # filter has corrected (0 otherwise), for poses propagated from the orientation after it
    heading_correction_rad: float = 0.0

    @property
    def speed_mps(self) -> float:
        return float(np.linalg.norm(self.vel_mps[-1]))


@dataclass
class PipelineStats:
    samples: int = 0
    windows: int = 0
    gaps_filled: int = 0
    samples_filled: int = 0
    state_resets: int = 0
    duplicates_dropped: int = 0
    invalid_dropped: int = 0
    nonfinite_steps: int = 0
    partial_dropped: int = 0
    last_gap_s: float = 0.0
    resets_by_reason: dict = field(default_factory=dict)


def check_stream(samples: np.ndarray, spec: FeatureSpec) -> None:
    """Raise ``StreamMismatch`` naming what differs between the stream and the bundle."""
    dt = np.diff(samples["t_s"])
    dt = dt[dt > 0]
    if dt.size:
        rate = 1.0 / float(np.median(dt))
        if abs(rate / spec.rate_hz - 1.0) > 0.05:
            raise StreamMismatch(
                f"the IMU streams at {rate:.0f} Hz but the bundle expects {spec.rate_hz:g} Hz; "
                f"set the device rate (neurit-ch110 configure --rate {spec.rate_hz:g}) or use a bundle trained at {rate:.0f} Hz"
            )
    if spec.magnetometer and not np.isfinite(samples["mag_uT"]).all():
        raise StreamMismatch("the bundle reads the magnetometer but the stream carries none (a 6-axis packet set?)")
    if not np.isfinite(samples["quat_wxyz"]).all():
        raise StreamMismatch("the stream carries no orientation quaternion; the device must send 0x91 (or 0xD1) packets")


def _measured_view() -> tuple[np.dtype, np.ndarray]:
    """The samples' time and, as one float32 row, the fields a tracked sample must carry
    (acceleration, angular rate, magnetic field, orientation lie back to back in
    ``SAMPLE_DTYPE``); and that row's columns without the magnetic field."""
    names = ("acc_mps2", "gyro_radps", "mag_uT", "quat_wxyz")
    fields = [SAMPLE_DTYPE.fields[name] for name in names]
    start, widths = fields[0][1], [f[0].shape[0] for f in fields]
    assert all(f[0].base == np.float32 for f in fields) and [f[1] for f in fields] == [start + 4 * sum(widths[:i]) for i in range(4)]
    view = np.dtype({"names": ["t_s", "measured"], "formats": [SAMPLE_DTYPE.fields["t_s"][0], ("<f4", sum(widths))],
                     "offsets": [SAMPLE_DTYPE.fields["t_s"][1], start], "itemsize": SAMPLE_DTYPE.itemsize})
    mag_from = sum(widths[:2])
    return view, np.r_[0:mag_from, mag_from + widths[2]:sum(widths)]


_MEASURED_VIEW, _WITHOUT_MAGNETOMETER = _measured_view()


def valid_samples(samples: np.ndarray, magnetometer: bool) -> np.ndarray:
    """Which samples carry a finite time, acceleration, angular rate, orientation (and
    magnetic field, when the model reads it): the others are dropped and counted. Read
    through one view of the fields: the live loop asks this of a few samples 50 times a
    second, where each numpy call costs more than the work."""
    view = samples.view(_MEASURED_VIEW)
    finite = np.isfinite(view["measured"])
    return np.isfinite(view["t_s"]) & (finite if magnetometer else finite[:, _WITHOUT_MAGNETOMETER]).all(axis=1)


def _fill(prev: np.void, nxt: np.void, count: int, rate_hz: float) -> np.ndarray:
    """``count`` samples interpolated between two neighbours at the nominal rate."""
    out = np.repeat(np.asarray(prev).reshape(1), count)
    frac = (np.arange(1, count + 1) / (count + 1))[:, None]
    for name in ("acc_mps2", "gyro_radps", "mag_uT", "quat_wxyz"):
        out[name] = (1 - frac) * prev[name] + frac * nxt[name]
    out["quat_wxyz"] = quat_normalize(out["quat_wxyz"])
    out["t_s"] = prev["t_s"] + np.arange(1, count + 1) / rate_hz
    out["host_t_s"] = nxt["host_t_s"]
    return out


@dataclass
class _Step:
    """A window whose model step is in flight."""

    samples: np.ndarray
    future: Future
    flags: tuple[str, ...]
    preprocess_s: float


def _timed(step, window: np.ndarray) -> tuple[np.ndarray, float]:
    started = time.perf_counter()
    vel = step(window)
    return vel, (time.perf_counter() - started) * 1000.0


def _done(step) -> Future:
    future: Future = Future()
    future.set_result(step())
    return future


class Tracker:
    """Turns sample blocks into per-window poses; holds every piece of streaming state."""

    def __init__(self, model: StepModel, fill_max_s: float = 0.05, check: bool = True,
                 mount_quat_bs: np.ndarray = IDENTITY_QUAT, worker: Executor | None = None,
                 on_step_done: Callable[[], None] | None = None, direction: str = "model",
                 covariance: CovarianceModel | None = None) -> None:
        """``mount_quat_bs``: the IMU's mounting, sensor -> body (``ImuMountConfig.quat_bs``).
        ``direction``: one of ``DIRECTIONS``; "fused" weighs the network's velocity by the
        bundle's ``covariance`` where it has one (``edge.tracking.fusion.noise_for``).
        ``worker``: a single-thread executor (its owner shuts it down) on which the model steps
        while the caller goes on (the daemon keeps decoding and publishing high-rate odometry
        meanwhile); a window then comes out of a later ``push`` or ``poll``, in order, one
        step in flight at a time; ``on_step_done`` is called on the worker when a step
        finishes, to wake the caller. Without one the model steps in ``push``."""
        if direction not in DIRECTIONS:
            raise ValueError(f"direction {direction!r}: expected one of {', '.join(DIRECTIONS)}")
        self.model = model
        self.direction = direction
        self.mount_quat_bs = np.asarray(mount_quat_bs, dtype=np.float64)
        self.spec = model.features
        self.fill_max = int(round(fill_max_s * self.spec.rate_hz))
        self.stats = PipelineStats()
        self._features = FeatureStream(self.spec)
        self._windows = WindowAssembler(self.spec.window)
        self._check_pending: list[np.ndarray] | None = [] if check else None
        self._last: np.void | None = None
        self._pos = np.zeros(2)
        self._course = 0.0
        self._extent: Extent | None = None
        self._t_prev: float | None = None
        self._flags: set[str] = set()
        self._preprocess_s = 0.0
        self._seq = 0
        self._worker = worker
        self.on_step_done = on_step_done
        self._in_flight: _Step | None = None
        self._finished: list[WindowResult] = []
        self._filter = PlanarFilter(noise_for(covariance), self.spec.window) if direction == "fused" else None
        self._rest = RestDetector()

    def reset(self, reason: str, detail: str = "") -> int:
        """Drop the partial window and start the stream afresh (the pose carries on).
        ``reason`` is a kind, counted in ``resets_by_reason`` (a bounded set of keys); the log
        says ``detail`` where given."""
        self._complete_in_flight()  # the state it leaves is the one reset
        dropped = self._windows.drop()
        self.stats.partial_dropped += dropped
        self._features.reset()
        self.model.reset()
        self._t_prev = None
        if self._filter is not None:
            self._filter.restart_time()
        self._flags.add("state_reset")
        self.stats.state_resets += 1
        self.stats.resets_by_reason[reason] = self.stats.resets_by_reason.get(reason, 0) + 1
        log.info("stream reset (%s): dropped %d samples of the partial window", detail or reason, dropped)
        return dropped

    def recheck(self, reason: str) -> None:
        """The stream starts afresh, perhaps from another device at the same path (after a
        reconnect): reset, and check the next samples against the bundle as at the start."""
        self.reset(reason)
        self._check_pending = []

    def samples_to_window(self) -> int:
        """How many more samples the next window (or the stream check) waits for."""
        if self._check_pending is not None:
            return max(1, CHECK_SAMPLES - sum(len(s) for s in self._check_pending))
        return self.spec.window - self._windows.pending

    def push(self, samples: np.ndarray) -> list[WindowResult]:
        if self._check_pending is not None:
            self._check_pending.append(samples)
            if sum(len(s) for s in self._check_pending) < CHECK_SAMPLES:
                return []
            samples = np.concatenate(self._check_pending)
            self._check_pending = None
            check_stream(samples, self.spec)
        started = time.perf_counter()
        for segment in self._segments(samples):
            for window_samples in self._windows.push(segment):
                self._preprocess_s += time.perf_counter() - started
                self._complete_in_flight()
                self._submit(window_samples)
                if self._worker is None:
                    self._complete_in_flight()
                started = time.perf_counter()
        self._preprocess_s += time.perf_counter() - started
        return self.poll()

    def poll(self) -> list[WindowResult]:
        """The windows finished since the last ``push`` or ``poll``."""
        if self._in_flight is not None and self._in_flight.future.done():
            self._complete_in_flight()
        finished, self._finished = self._finished, []
        return finished

    def close(self) -> list[WindowResult]:
        """At shutdown: wait for the step in flight; the windows not yet returned."""
        self._complete_in_flight()
        return self.poll()

    def _segments(self, samples: np.ndarray):
        """Split at long gaps (resetting between), fill short ones, drop bad samples."""
        valid = valid_samples(samples, self.spec.magnetometer)
        self.stats.invalid_dropped += int((~valid).sum())
        samples = samples[valid]
        nominal = 1.0 / self.spec.rate_hz
        t = samples["t_s"]
        prev_t = np.concatenate([[self._last["t_s"] if self._last is not None else (t[0] - nominal if len(t) else 0.0)], t[:-1]])
        dt = t - prev_t
        # Pieces go out as they are cut, so that a gap's flag lands on the window holding it,
        # not on the first window this block completes.
        start = 0
        for i in np.flatnonzero((dt <= 0.5 * nominal) | (dt >= 1.5 * nominal)):
            prev = self._last if i == 0 else samples[i - 1]
            yield samples[start:i]
            start = i
            if 0 <= dt[i] <= 0.5 * nominal:
                self.stats.duplicates_dropped += 1
                start = i + 1
                continue
            missing = int(round(dt[i] / nominal)) - 1
            if 0 < missing <= self.fill_max:
                self.stats.gaps_filled += 1
                self.stats.samples_filled += missing
                self._flags.add("gap_filled")
                yield _fill(prev, samples[i], missing, self.spec.rate_hz)
            else:
                self.stats.last_gap_s = float(dt[i])
                if dt[i] < 0:
                    self.reset("time went backwards")
                else:
                    self.reset("gap", f"gap of {dt[i]:.3f} s")
        self.stats.samples += len(samples)
        if len(samples):
            self._last = samples[-1].copy()
        yield samples[start:]

    def _submit(self, samples: np.ndarray) -> None:
        started = time.perf_counter()
        window = self._features.push(samples)  # features a window at a time: one numpy pass
        self._preprocess_s += time.perf_counter() - started
        step = partial(_timed, self.model.step, window)
        if self._worker is None:
            future = _done(step)
        else:
            future = self._worker.submit(step)
            if self.on_step_done is not None:
                future.add_done_callback(lambda _: self.on_step_done())
        self._in_flight = _Step(samples, future, tuple(sorted(self._flags)), self._preprocess_s)
        self._flags = set()
        self._preprocess_s = 0.0

    def _complete_in_flight(self) -> None:
        if self._in_flight is None:
            return
        step, self._in_flight = self._in_flight, None
        vel, model_ms = step.future.result()
        self._finished.append(self._finish(step, vel, model_ms))

    def _finish(self, step: _Step, vel: np.ndarray, model_ms: float) -> WindowResult:
        samples, flags = step.samples, set(step.flags)
        if not np.isfinite(vel).all():
            # One non-finite velocity would poison the pose for good: hold the pose still
            # for this window and start the model's state afresh.
            vel = np.zeros(vel.shape, dtype=np.float32)
            self.model.reset()
            flags |= {"nonfinite_output", "state_reset"}
            self.stats.nonfinite_steps += 1
            self.stats.state_resets += 1
            self.stats.resets_by_reason["non-finite model output"] = self.stats.resets_by_reason.get("non-finite model output", 0) + 1
            log.warning("the model returned a non-finite velocity: window %d held still, state reset", self._seq)
        t = samples["t_s"].astype(np.float64)
        heading = body_yaw_rad(samples["quat_wxyz"], self.mount_quat_bs)
        correction = 0.0
        if self._filter is not None:
            at_rest = self._rest.at_rest(samples["acc_mps2"], samples["gyro_radps"], vel)
            pos, vel, fused = self._filter.step_window(t, heading, vel, at_rest)
            correction, heading, vel = float(wrap_angle(fused[-1] - heading[-1])), fused, vel.astype(np.float32)
            flags |= {"at_rest"} if at_rest else set()
        else:
            if self.direction == "heading":
                vel = along_heading(vel, heading).astype(np.float32)
            pos = integrate_velocity(t, vel, self._pos, self._t_prev)
        course = course_from_motion(vel, self._course)
        extent, self._extent = extent_along(t, pos, heading, self._extent)
        self._pos, self._course, self._t_prev = pos[-1], float(course[-1]), float(t[-1])
        result = WindowResult(
            seq=self._seq,
            t_s=t,
            vel_mps=vel,
            pos_m=pos,
            heading_rad=heading,
            course_rad=course,
            gyro_body_radps=quat_rotate(self.mount_quat_bs, samples["gyro_radps"]),
            extent=extent,
            flags=tuple(sorted(flags)),
            last_arrival_s=float(samples["host_t_s"][-1]),
            preprocess_ms=step.preprocess_s * 1000.0,
            model_ms=model_ms,
            heading_correction_rad=correction,
        )
        self._seq += 1
        self.stats.windows += 1
        return result

    def drop_partial(self) -> int:
        """At shutdown: the partial window cannot be stepped; say how much is dropped."""
        dropped = self._windows.drop()
        self.stats.partial_dropped += dropped
        return dropped


class TrackerFeed:
    """Decoded samples on their way to a ``Tracker``, pushed once they can complete its next
    window, or when ``push_held`` is called (before a status reads the Tracker's counters, and
    at stop). With the 50 Hz odometry the daemon decodes a few samples 50 times a second, and
    the Tracker's gap and window bookkeeping costs about as much per push whatever its size."""

    def __init__(self, tracker: Tracker) -> None:
        self.tracker = tracker
        self._held: list[np.ndarray] = []
        self._count = 0

    def add(self, samples: np.ndarray) -> list[WindowResult]:
        if len(samples):
            self._held.append(samples)
            self._count += len(samples)
        return self.push_held() if self._count >= self.tracker.samples_to_window() else []

    def push_held(self) -> list[WindowResult]:
        if not self._held:
            return []
        samples = self._held[0] if len(self._held) == 1 else np.concatenate(self._held)
        self._held, self._count = [], 0
        return self.tracker.push(samples)

    def samples_to_window(self) -> int:
        return max(1, self.tracker.samples_to_window() - self._count)

