"""The ``neurit-edge run`` daemon: serial in, poses out.

    read (its own thread) -> decode -> preprocess and step (Tracker) -> integrate -> publish and record

Publishing is our own JSON on Zenoh (``edge.transport.publish``) and, with ``[ros2] enabled``, the same
poses as ROS 2 odometry and tf on the same Zenoh session, as rmw_zenoh speaks it (``edge.transport.ros2``).

It starts only with a valid configuration, a loadable bundle and a serial device; it
checks the stream against the bundle before the first window; it survives the serial
device going away, and re-enables one that stays connected but silent; writing records
never stops it; SIGTERM or SIGINT ends it cleanly (the partial window is dropped with a
note, logs flushed, serial and Zenoh closed, exit code 0). Without a window for
``pipeline.window_timeout_s`` it stops the systemd watchdog pings, so systemd restarts it.
"""
from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np
import zenoh

from edge.inference.backends import open_model
from edge.inference.bundle import load_bundle
from edge.service.cadence import DecodeBatch, StatusCadence
from edge.service.config import ConfigError, EdgeConfig
from edge.tracking.highrate import HighRateOdometry, HighRatePose
from edge.tracking.pipeline import StreamMismatch, Tracker, TrackerFeed, WindowResult, valid_samples
from edge.service.power import open_power
from edge.service.process import memory_mb, return_freed_memory, share_one_malloc_arena
from edge.transport.publish import Publisher, RobotIdTaken, zenoh_config
from edge.service.records import Records, RetentionPolicy
from edge.service.sdnotify import Notifier
from edge.service.stamps import SampleStamps
from firmware_io.decoder import StreamDecoder
from firmware_io.device_config import DeviceConfigurator, DeviceNotAnswering
from firmware_io.link import SerialLink, SerialReader, check_baud
from firmware_io.protocol import IMUSOL_FRAME_LEN

log = logging.getLogger("neurit-edge")

EXIT_OK, EXIT_CONFIG, EXIT_STREAM = 0, 2, 3
# The longest bytes wait to be decoded: each batch costs ~0.5 ms of numpy and wake-ups here,
# and the reader's stall detection counts from the last decoded frames, so at most half of it.
BATCH_S = 0.5
# The loop's longest sleep without bytes or a wake (a silent device: watchdog, window timeout).
# After a sleep a core runs the first fraction of a millisecond of Python and numpy several
# times slower (cold caches, low clocks), so the loop wakes only for work: bytes, a finished
# step, a query, a signal, a status.
IDLE_WAKE_S = 1.0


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


def retention_policy(config: EdgeConfig) -> RetentionPolicy:
    r = config.records
    return RetentionPolicy(max_bytes=int(r.max_mb * 2**20), keep=r.keep, max_age_s=r.max_age_h * 3600.0,
                           min_free_bytes=int(r.min_free_mb * 2**20))


class Daemon:
    def __init__(self, config: EdgeConfig) -> None:
        self.config = config
        self.stop = threading.Event()
        share_one_malloc_arena()
        self.bundle = load_bundle(config.model.bundle)
        m = config.model
        # The model steps on this thread, both stages of a staged bundle: meanwhile the loop
        # goes on reading, decoding and publishing high-rate odometry (a step can take
        # about as long as the interval between 50 Hz poses).
        self.step_worker = ThreadPoolExecutor(1, thread_name_prefix="model-step")
        self.model = open_model(self.bundle, backend=m.backend, mode=m.mode, threads=m.threads, precision=m.precision,
                                allow_cpu_fallback=m.allow_cpu_fallback, trt_cache_dir=m.trt_cache_dir or None,
                                state_worker=self.step_worker)
        return_freed_memory()
        if warning := check_baud(config.serial.rate_hz, config.serial.baud):
            log.warning("%s", warning)
        if config.serial.rate_hz != self.bundle.rate_hz:
            log.warning("serial.rate_hz %d differs from the bundle's %g Hz; the stream check will decide",
                        config.serial.rate_hz, self.bundle.rate_hz)
        if (config.ros2.enabled or config.records.mcap) and self.bundle.covariance is None:
            raise ConfigError(f"ros2.enabled / records.mcap: the bundle {config.model.bundle} has no covariance model for the "
                              "odometry; score it on a dataset (neurit-export --rescore BUNDLE --data DIR)")
        self.started = time.monotonic()
        self.stamps = SampleStamps()  # ROS and MCAP stamps: wall-clock time of the device's sample times
        self.model_ms, self.e2e_ms = LatencyWindow(), LatencyWindow()
        self.odom_ms = LatencyWindow(size=30_000)  # ten minutes of poses at 50 Hz
        # From the sample's stamp (its device time at the least delay seen): what any wait
        # before the reader took the bytes adds, which the arrival time cannot show.
        self.odom_stamp_ms = LatencyWindow(size=30_000)
        self.odometry = self._highrate()
        self.windows = 0
        self.cpu = CpuPerWindow(self.model)
        self._wake: Callable[[], None] | None = None  # wakes the loop's wait (the reader's queue)

    def install_signal_handlers(self) -> None:
        for signum in (signal.SIGTERM, signal.SIGINT):
            signal.signal(signum, self._on_signal)

    def _on_signal(self, signum, _frame) -> None:
        log.info("%s: stopping", signal.Signals(signum).name)
        self.stop.set()
        if self._wake is not None:
            self._wake()

    def run(self) -> int:
        cfg = self.config
        notifier = Notifier()
        link = SerialLink(cfg.serial.port, baud=cfg.serial.baud, stop=self.stop)
        configurator = DeviceConfigurator(link)
        batch_s = min(BATCH_S, cfg.serial.stall_s / 2)
        reader = SerialReader(link, stall_s=cfg.serial.stall_s, restart=self._restarter(configurator) if cfg.serial.restart_stalled else None,
                              hold_s=batch_s, bytes_per_s=IMUSOL_FRAME_LEN * self.bundle.rate_hz)
        self._wake = reader.wake
        decoder = StreamDecoder(rate_hz=self.bundle.rate_hz)
        # The loop sleeps in the reader's queue; a finished step or a pose query wakes it there.
        tracker = Tracker(self.model, fill_max_s=cfg.pipeline.fill_max_s, mount_quat_bs=cfg.imu_mount.quat_bs,
                          worker=self.step_worker, on_step_done=reader.wake, direction=cfg.pipeline.direction,
                          covariance=self.bundle.covariance)
        feed = TrackerFeed(tracker)
        try:
            publisher = Publisher(cfg.zenoh.robot_id, zenoh_config(cfg.zenoh.mode, cfg.zenoh.listen, cfg.zenoh.connect,
                                                                   cfg.zenoh.multicast_scouting, cfg.zenoh.config_file,
                                                                   cfg.zenoh.shared_memory),
                                  on_query=reader.wake)
        except (zenoh.ZError, RobotIdTaken) as exc:
            log.error("zenoh: %s", str(exc).splitlines()[0][:300])
            return EXIT_CONFIG
        ros = self._ros_bridge(publisher)
        mcap = self._mcap_recorder()
        power = open_power(cfg.power.source, cfg.power.sysfs_root, cfg.power.tegrastats)
        records = Records(Path(cfg.records.log_dir), retention_policy(cfg), capture=cfg.records.capture)
        exit_code = EXIT_OK
        try:
            # The stream's first frames arrive with the device's last reply.
            reader.start(self._configure_device(link, configurator) if cfg.serial.configure else b"")
            records.note({"event": "start", "utc": time.time(), "bundle": str(self.bundle.path), "mode": self.model.mode,
                          "providers": self.model.providers, "port": cfg.serial.port,
                          "capture": str(records.capture.path) if records.capture is not None and records.capture.path else None})
            notifier.ready(f"tracking on {cfg.serial.port} ({self.model.mode})")
            log.info("tracking on %s with %s (%s, providers %s), publishing under neurit/%s/",
                     cfg.serial.port, self.bundle.path, self.model.mode, ",".join(self.model.providers), cfg.zenoh.robot_id)
            last_window = time.monotonic()
            batch = DecodeBatch(batch_s, last_window)
            cadence = StatusCadence(cfg.zenoh.status_interval_s, last_window)
            idle_wake_s = min(IDLE_WAKE_S, notifier.watchdog_interval_s / 2) if notifier.watchdog_interval_s else IDLE_WAKE_S
            watchdog_stopped = False
            while not self.stop.is_set():
                now = time.monotonic()
                wait_s = min(cadence.wait_s(now), batch.wait_s(now), idle_wake_s)
                chunk, arrived_s = reader.get(timeout_s=max(wait_s, 0.001))
                if chunk:
                    records.raw(chunk)
                    batch.add(chunk, arrived_s)
                finished: list[WindowResult] = []  # windows come out here, or later from poll
                if batch.due(time.monotonic(), self._samples_due(feed)):
                    frames = decoder.stats.frames
                    samples = decoder.feed(batch.take(time.monotonic()), batch.arrived_s)
                    if decoder.stats.frames > frames:
                        reader.frames_seen()
                    # what goes out at once; the Tracker drops and counts the rest
                    usable = samples[valid_samples(samples, self.bundle.features.magnetometer)]
                    self.stamps.observe(usable["t_s"], usable["host_t_s"])
                    if self.odometry is not None:
                        for pose in self.odometry.push(usable):
                            self._emit_odometry(pose, publisher, ros, mcap)
                    if len(usable) and (ros is not None or mcap is not None):
                        stamps = self.stamps.stamp_ns(usable["t_s"])
                        if ros is not None:
                            ros.publish_imu(usable, stamps)
                        if mcap is not None:
                            mcap.imu(usable, stamps)
                    finished = feed.add(samples)
                finished += tracker.poll()
                now = time.monotonic()
                status_due = cadence.due(now, with_window=bool(finished))
                if status_due:  # the status counts every sample decoded
                    finished += feed.push_held()
                for result in finished:
                    self._emit_window(result, publisher, records, power, ros, mcap)
                    last_window = time.monotonic()
                reader.wanted_bytes = batch.bytes_wanted(self._samples_due(feed))
                publisher.answer_queries()
                if time.monotonic() - last_window < cfg.pipeline.window_timeout_s:
                    notifier.watchdog()
                    watchdog_stopped = False
                elif not watchdog_stopped:
                    watchdog_stopped = True
                    log.error("no window for %.0f s: watchdog pings stopped, so that systemd restarts the daemon",
                              cfg.pipeline.window_timeout_s)
                if status_due:
                    status = self._status(decoder, tracker, link, reader, power, records, mcap)
                    publisher.publish_status(status)
                    if mcap is not None:
                        mcap.status(status, time.time_ns())
                    # A power cut loses the records since the last status: one interval on
                    # average, at most two (an early status, then none until the next one's slack ends).
                    records.flush()
                    cadence.sent(now)
        except StreamMismatch as exc:
            log.error("stream does not match the bundle: %s", exc)
            exit_code = EXIT_STREAM
        finally:
            self.stop.set()
            reader.join()
            notifier.stopping()
            for result in feed.push_held() + tracker.close():
                self._emit_window(result, publisher, records, power, ros, mcap)
            self.step_worker.shutdown()
            dropped = tracker.drop_partial()
            log.info("stopped: %d windows published; partial window of %d samples dropped", self.windows, dropped)
            records.note({"event": "stop", "utc": time.time(), "windows": self.windows, "partial_window_dropped_samples": dropped,
                          "decoder": decoder.stats.as_dict(), "cpu_ms_per_window": self.cpu.summary(self.windows)})
            records.close()
            if mcap is not None:
                mcap.close()
            link.close()
            if ros is not None:
                ros.close()
            publisher.close()
            power.close()
            notifier.close()
        return exit_code

    def _ros_bridge(self, publisher: Publisher):
        """The ROS 2 node on the daemon's Zenoh session, or None when ``ros2.enabled`` is false."""
        if not self.config.ros2.enabled:
            return None
        from edge.transport.ros2 import Ros2Bridge  # the ros2 extra, loaded only when asked for

        bridge = Ros2Bridge(publisher.session, self.config.ros2, self.bundle.covariance, self.bundle.features.magnetometer)
        log.info("ROS 2 (rmw_zenoh, domain %d): node %s publishing %s", self.config.ros2.domain_id, bridge.node_token_key,
                 ", ".join(p.topic for p in (bridge.odometry, bridge.tf, bridge.imu) if p is not None))
        return bridge

    def _samples_due(self, feed: TrackerFeed) -> int:
        """Samples until the next one that completes something: a window, or a pose due."""
        if self.odometry is None:
            return feed.samples_to_window()
        return min(feed.samples_to_window(), self.odometry.samples_to_pose())

    def _highrate(self):
        """High-rate odometry (``odometry.rate_hz`` > 0), or None."""
        o = self.config.odometry
        if o.rate_hz <= 0:
            return None
        if o.rate_hz > self.bundle.rate_hz:
            raise ConfigError(f"odometry.rate_hz {o.rate_hz:g} is above the bundle's sample rate of {self.bundle.rate_hz:g} Hz")
        return HighRateOdometry(o.rate_hz, self.bundle.rate_hz, o.blend_s, self.config.imu_mount.quat_bs)

    def _emit_odometry(self, pose: HighRatePose, publisher: Publisher, ros, mcap) -> None:
        """A pose between windows, out as soon as its sample is in; the latency is from its
        arrival, and from its stamp."""
        publisher.publish_odom(pose)
        stamp = int(self.stamps.stamp_ns(pose.t_s))
        if ros is not None:
            ros.publish_odometry(pose.state, stamp)
        if mcap is not None:
            mcap.odometry(pose.state, stamp)
        self.odom_ms.add((time.monotonic() - pose.arrival_s) * 1000.0)
        self.odom_stamp_ms.add((time.time_ns() - stamp) / 1e6)

    def _mcap_recorder(self):
        """The MCAP recording of ``records.mcap``, or None when it is not set."""
        if not self.config.records.mcap:
            return None
        from edge.transport.mcap_record import McapRecorder  # the ros2 extra, loaded only when asked for

        r = self.config.records
        return McapRecorder(Path(r.mcap), self.config.ros2, self.bundle.covariance, self.bundle.features.magnetometer,
                            max_bytes=int(r.max_mb * 2**20), keep=r.keep)

    def _configure_device(self, link: SerialLink, configurator: DeviceConfigurator) -> bytes:
        """Set the device's rate; returns the stream's first bytes, read with the last reply."""
        try:
            link.open()
            return configurator.configure(rate_hz=self.config.serial.rate_hz)
        except (DeviceNotAnswering, OSError) as exc:
            log.warning("device configuration failed, streaming as it is: %s", exc)
            return b""

    @staticmethod
    def _restarter(configurator: DeviceConfigurator):
        """Switch a silent device's output back on (a power cycle with a saved disabled
        configuration); returns the stream's first bytes."""
        def restart(_link: SerialLink) -> bytes:
            configurator.set_streaming(True)
            return configurator.last_raw
        return restart

    def _emit_window(self, result: WindowResult, publisher: Publisher, records: Records, power, ros, mcap) -> None:
        """A window's pose out everywhere; with high-rate odometry, its correction in."""
        self._emit(result, publisher, records, power)
        if self.odometry is not None:
            self.odometry.on_window(result)
            return
        stamp = int(self.stamps.stamp_ns(result.t_s[-1]))
        if ros is not None:
            ros.publish_window(result, stamp)
        if mcap is not None:
            mcap.window(result, stamp)

    def _emit(self, result: WindowResult, publisher: Publisher, records: Records, power) -> None:
        started = time.perf_counter()
        pose = publisher.publish_window(result)
        publish_ms = (time.perf_counter() - started) * 1000.0
        e2e_ms = (time.monotonic() - result.last_arrival_s) * 1000.0
        self.windows += 1
        self.cpu.window(self.windows)
        self.model_ms.add(result.model_ms)
        self.e2e_ms.add(e2e_ms)
        records.window(pose, result.t_s, result.pos_m, result.heading_rad, {
            "seq": result.seq, "t": float(result.t_s[-1]), "preprocess_ms": round(result.preprocess_ms, 3),
            "model_ms": round(result.model_ms, 3), "publish_ms": round(publish_ms, 3), "e2e_ms": round(e2e_ms, 3),
            "flags": list(result.flags), "power": power.read() or {"source": "pending"},
        })

    def _status(self, decoder: StreamDecoder, tracker: Tracker, link: SerialLink, reader: SerialReader, power, records: Records,
                mcap=None) -> dict:
        stats = decoder.stats
        p = tracker.stats
        return {
            "uptime_s": round(time.monotonic() - self.started, 3),
            "mode": self.model.mode,
            "providers": self.model.providers,
            "bundle": str(self.bundle.path),
            "sample_rate_hz": self.bundle.rate_hz,
            "windows": self.windows,
            "serial": {"port": self.config.serial.port, "connected": link.connected, "reconnects": link.reconnects,
                       "disconnects": link.disconnects} | asdict(reader.stats),
            "decoder": {"frames": stats.frames, "crc_errors": stats.crc_errors, "resyncs": stats.resyncs,
                        "bytes_skipped": stats.bytes_skipped, "bad_lengths": stats.bad_lengths, "dropped_samples": stats.dropped_samples,
                        "frames_rejected": stats.frames_rejected},
            "pipeline": {"gaps_filled": p.gaps_filled, "samples_filled": p.samples_filled, "state_resets": p.state_resets,
                         "partial_dropped": p.partial_dropped, "invalid_dropped": p.invalid_dropped, "nonfinite_steps": p.nonfinite_steps},
            "cpu_ms_per_window": self.cpu.summary(self.windows),
            "latency_ms": {"model": self.model_ms.percentiles(), "end_to_end": self.e2e_ms.percentiles(),
                           "odometry": self.odom_ms.percentiles(), "odometry_from_stamp": self.odom_stamp_ms.percentiles()},
            "odometry": {"rate_hz": self.config.odometry.rate_hz, "poses": self.odom_ms.count,
                         "largest_correction_step_m": round(self.odometry.largest_step_m, 4) if self.odometry else None},
            "power": power.read() or {"source": "pending"},
            "memory": memory_mb(),
            "records": records.status(),
            **({"mcap": {"files": [str(p) for p in mcap.files], "messages": mcap.messages, "failed": mcap.failed}}
               if mcap is not None else {}),
        }
