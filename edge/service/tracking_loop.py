"""What the daemon does with each batch of serial bytes, top to bottom:

    decode -> preprocess and step (Tracker) -> integrate (high-rate odometry) -> hand to the sinks

``TrackingLoop`` owns that path and the figures it keeps (latencies, CPU per window); the
daemon around it owns the serial reader, the cadence of batches and statuses, the watchdog
and the signals. ``neurit-edge profile`` runs the same object on a recording's bytes.
"""
from __future__ import annotations

import logging
import time
from collections.abc import Callable

import numpy as np

from edge.service.power import PowerSource, Unavailable
from edge.service.records import Records
from edge.transport.stamps import SampleStamps
from edge.tracking.highrate import HighRateOdometry, HighRatePose
from edge.tracking.pipeline import Tracker, TrackerFeed, WindowResult, valid_samples
from edge.transport.publish import Status
from edge.transport.sink import Sink
from firmware_io.decoder import StreamDecoder
from firmware_io.protocol import packet_name, unread_packets

log = logging.getLogger("neurit-edge")


class CpuPerWindow:
    """The process's CPU per window from the first window on, as the model's steps and the
    rest (the pipeline: reading, decoding, features, odometry, publishing, records)."""

    def __init__(self, model) -> None:
        self.model = model
        self._first: tuple[float, float, int] | None = None  # process CPU s, model CPU s, windows

    def window(self, windows: int) -> None:
        if self._first is None:
            self._first = (time.process_time(), self.model.cpu_s, windows)

    def summary(self, windows: int) -> dict[str, float | None]:
        if self._first is None or windows <= self._first[2]:
            return {"process": None, "model": None, "pipeline": None}
        process_s, model_s, first = self._first
        n = windows - first
        process = (time.process_time() - process_s) * 1000.0 / n
        model = (self.model.cpu_s - model_s) * 1000.0 / n
        return {"process": round(process, 3), "model": round(model, 3), "pipeline": round(process - model, 3)}


class LatencyWindow:
    """Rolling percentiles of the last ``size`` values, interpolated as numpy's
    ``percentile`` does. The values live in a numpy ring: the status reads them once a
    second, and a deque of ten minutes of 50 Hz poses cost ~1.4 ms to turn into an array."""

    QUANTILES = np.array([0.5, 0.99])

    def __init__(self, size: int = 600) -> None:
        self._ring = np.empty(size)
        self.count = 0

    def add(self, value: float) -> None:
        self._ring[self.count % len(self._ring)] = value
        self.count += 1

    def percentiles(self) -> dict[str, float | None]:
        n = min(self.count, len(self._ring))
        if not n:
            return {"p50": None, "p99": None, "max": None}
        position = self.QUANTILES * (n - 1)
        below = position.astype(np.int64)
        above = np.minimum(below + 1, n - 1)
        ordered = np.partition(self._ring[:n], np.unique(np.concatenate([below, above, [n - 1]])))
        p50, p99 = ordered[below] + (ordered[above] - ordered[below]) * (position - below)
        return {"p50": round(float(p50), 3), "p99": round(float(p99), 3), "max": round(float(ordered[n - 1]), 3)}


class LoadShedding:
    """Whether the loop is behind the stream, by how old the bytes it decodes are: over
    ``behind_s`` it sheds the extras (the 50 Hz odometry's poses and the IMU samples to
    their sinks; windows, statuses and records go on) until it is back within ``caught_up_s``,
    so that a backlog drains instead of growing into seconds of latency."""

    def __init__(self, behind_s: float = 0.5, caught_up_s: float = 0.1) -> None:
        self.behind_s, self.caught_up_s = behind_s, caught_up_s
        self.shedding = False
        self.episodes = 0
        self.odometry_shed = 0
        self.imu_batches_shed = 0
        self.lag_s_max = 0.0

    def observe(self, lag_s: float) -> bool:
        """Whether to shed the extras of bytes that arrived ``lag_s`` ago."""
        self.lag_s_max = max(self.lag_s_max, lag_s)
        if not self.shedding and lag_s > self.behind_s:
            self.shedding, self.episodes = True, self.episodes + 1
            log.warning("behind the stream by %.1f s: the 50 Hz odometry and IMU samples are skipped until it catches up", lag_s)
        elif self.shedding and lag_s < self.caught_up_s:
            self.shedding = False
            log.warning("caught up with the stream: %d odometry poses and %d IMU batches were skipped", self.odometry_shed,
                        self.imu_batches_shed)
        return self.shedding

    def counters(self) -> dict:
        return {"shedding": self.shedding, "episodes": self.episodes, "odometry_shed": self.odometry_shed,
                "imu_batches_shed": self.imu_batches_shed, "lag_s_max": round(self.lag_s_max, 3)}


class TrackingLoop:
    """Bytes in, every sink fed. ``sinks`` are closed in reverse order by ``close``;
    ``records`` (one of them, if any) also takes a telemetry line per window, with ``power``
    read into it; ``on_frames`` is called when a batch decoded frames (the serial reader's
    stall detection). Behind the stream, it sheds the extras (``LoadShedding``)."""

    def __init__(self, tracker: Tracker, sinks: list[Sink], records: Records | None = None,
                 odometry: HighRateOdometry | None = None, power: PowerSource | None = None,
                 on_frames: Callable[[], None] | None = None) -> None:
        self.tracker = tracker
        self.feed = TrackerFeed(tracker)
        self.decoder = StreamDecoder(rate_hz=tracker.spec.rate_hz)
        self.sinks = sinks
        # Stamping samples costs the loop more than decoding them where batches are small:
        # only for the sinks that take samples.
        self._imu_sinks = [sink for sink in sinks if type(sink).imu is not Sink.imu]
        self.records = records
        self.odometry = odometry
        self.power = power if power is not None else Unavailable()
        self.on_frames = on_frames
        self.stamps = SampleStamps()  # ROS and MCAP stamps: wall-clock time of the device's sample times
        self.model_ms, self.e2e_ms = LatencyWindow(), LatencyWindow()
        self.odom_ms = LatencyWindow(size=30_000)  # ten minutes of poses at 50 Hz
        # From the sample's stamp (its device time at the least delay seen): what any wait
        # before the reader took the bytes adds, which the arrival time cannot show.
        self.odom_stamp_ms = LatencyWindow(size=30_000)
        self.windows = 0
        self.cpu = CpuPerWindow(tracker.model)
        self.load = LoadShedding()
        self._named_tags: set[int] = set()

    def samples_due(self) -> int:
        """Samples until the next one that completes something: a window, or a pose due."""
        if self.odometry is None:
            return self.feed.samples_to_window()
        return min(self.feed.samples_to_window(), self.odometry.samples_to_pose())

    def decode(self, data: bytes, arrived_s: float) -> list[WindowResult]:
        """Decode a batch; its samples out to the sinks and the odometry's poses with them;
        the windows it completed (a stepping model's come later, from ``poll``)."""
        frames, rejected = self.decoder.stats.frames, self.decoder.stats.frames_rejected
        samples = self.decoder.feed(data, arrived_s)
        if self.decoder.stats.frames > frames and self.on_frames is not None:
            self.on_frames()
        if self.decoder.stats.frames_rejected > rejected:
            self._name_rejected_packets()
        # what goes out at once; the Tracker drops and counts the rest
        usable = samples[valid_samples(samples, self.tracker.spec.magnetometer)]
        self.stamps.observe(usable["t_s"], usable["host_t_s"])
        shed = self.load.observe(time.monotonic() - arrived_s)
        if self.odometry is not None:
            for pose in self.odometry.push(usable):
                if shed:
                    self.load.odometry_shed += 1
                else:
                    self._odometry(pose)
        if len(usable) and self._imu_sinks:
            if shed:
                self.load.imu_batches_shed += 1
            else:
                stamps = self.stamps.stamp_ns(usable["t_s"])
                for sink in self._imu_sinks:
                    sink.imu(usable, stamps)
        return self.feed.add(samples)

    def poll(self) -> list[WindowResult]:
        """The windows a stepping model finished since."""
        return self.tracker.poll()

    def stream_restarted(self) -> list[WindowResult]:
        """The port was reopened: the windows the samples before it complete, then the stream
        checked again as at the start (``Tracker.recheck``), since another device may answer."""
        finished = self.feed.push_held()
        self.tracker.recheck("reconnect")
        return finished

    def push_held(self) -> list[WindowResult]:
        """The samples held back for a whole window pushed in now (before a status reads the
        Tracker's counters); the windows they completed."""
        return self.feed.push_held()

    def emit(self, results: list[WindowResult]) -> None:
        for result in results:
            self._window(result)

    def status(self, status: Status) -> None:
        stamp = time.time_ns()
        for sink in self.sinks:
            sink.status(status, stamp)

    def finish(self) -> int:
        """At stop: the windows still held or stepping out; returns the samples of the
        partial window dropped."""
        self.emit(self.feed.push_held() + self.tracker.close())
        return self.tracker.drop_partial()

    def close(self) -> None:
        for sink in reversed(self.sinks):
            sink.close()

    def counters(self) -> dict:
        """The loop's part of the daemon's status."""
        d, p = self.decoder.stats, self.tracker.stats
        return {
            "windows": self.windows,
            "decoder": {"frames": d.frames, "crc_errors": d.crc_errors, "resyncs": d.resyncs, "bytes_skipped": d.bytes_skipped,
                        "bad_lengths": d.bad_lengths, "dropped_samples": d.dropped_samples, "lost_bytes": d.lost_bytes,
                        "frames_rejected": d.frames_rejected,
                        "rejected_packets": {packet_name(tag): n for tag, n in sorted(d.rejected_tags.items())}},
            "pipeline": {"gaps_filled": p.gaps_filled, "samples_filled": p.samples_filled, "state_resets": p.state_resets,
                         "partial_dropped": p.partial_dropped, "invalid_dropped": p.invalid_dropped, "nonfinite_steps": p.nonfinite_steps},
            "load": self.load.counters(),
            "cpu_ms_per_window": self.cpu.summary(self.windows),
            "latency_ms": {"model": self.model_ms.percentiles(), "end_to_end": self.e2e_ms.percentiles(),
                           "odometry": self.odom_ms.percentiles(), "odometry_from_stamp": self.odom_stamp_ms.percentiles()},
        }

    def _name_rejected_packets(self) -> None:
        """Once per packet: a device sending what gives no sample is named, with the fix."""
        for tag in self.decoder.stats.rejected_tags.keys() - self._named_tags:
            self._named_tags.add(tag)
            log.warning("%s", unread_packets([tag]))

    def _odometry(self, pose: HighRatePose) -> None:
        """A pose between windows, out as soon as its sample is in; the latency is from its
        arrival, and from its stamp."""
        stamp = int(self.stamps.stamp_ns(pose.t_s))
        for sink in self.sinks:
            sink.odometry(pose, stamp)
        self.odom_ms.add((time.monotonic() - pose.arrival_s) * 1000.0)
        self.odom_stamp_ms.add((time.time_ns() - stamp) / 1e6)

    def _window(self, result: WindowResult) -> None:
        """A window's pose out everywhere; with high-rate odometry, its correction in."""
        started = time.perf_counter()
        stamp = int(self.stamps.stamp_ns(result.t_s[-1]))
        for sink in self.sinks:
            sink.window(result, stamp)
        publish_ms = (time.perf_counter() - started) * 1000.0
        e2e_ms = (time.monotonic() - result.last_arrival_s) * 1000.0
        self.windows += 1
        self.cpu.window(self.windows)
        self.model_ms.add(result.model_ms)
        self.e2e_ms.add(e2e_ms)
        if self.records is not None:
            self.records.note({
                "seq": result.seq, "t": float(result.t_s[-1]), "preprocess_ms": round(result.preprocess_ms, 3),
                "model_ms": round(result.model_ms, 3), "publish_ms": round(publish_ms, 3), "e2e_ms": round(e2e_ms, 3),
                "flags": list(result.flags), "power": self.power.read() or {"source": "pending"},
            })
        if self.odometry is not None:
            self.odometry.on_window(result)
