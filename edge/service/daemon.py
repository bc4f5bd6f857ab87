"""The ``neurit-edge run`` daemon: serial in, poses out.

    read (its own thread) -> decode -> preprocess and step (Tracker) -> integrate -> publish and record

The path from a batch of bytes to the sinks is ``edge.service.tracking_loop.TrackingLoop``;
the daemon around it reads the serial port, keeps the cadence of batches and statuses, the
watchdog and the signals. Publishing is our own JSON on Zenoh (``edge.transport.publish``) and, with ``[ros2] enabled``, the same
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
from typing import TYPE_CHECKING

import zenoh

from edge.inference.backends import open_model
from edge.inference.bundle import load_bundle
from edge.service.cadence import DecodeBatch, StatusCadence
from edge.service.config import ConfigError, EdgeConfig
from edge.service.power import PowerSource, open_power
from edge.service.process import ensure_open_files, memory_mb, open_files, return_freed_memory, share_one_malloc_arena
from edge.service.records import Records, RetentionPolicy
from edge.service.sdnotify import Notifier
from edge.service.tracking_loop import TrackingLoop
from edge.tracking.highrate import HighRateOdometry
from edge.tracking.pipeline import StreamMismatch, Tracker, WindowResult
from edge.transport.publish import Publisher, RobotIdTaken, Status, ZenohConfigError, zenoh_config
from firmware_io.device_config import DeviceConfigurator, DeviceNotAnswering
from firmware_io.link import STREAM_RESTARTED, SerialLink, SerialReader, check_baud
from firmware_io.protocol import IMUSOL_FRAME_LEN
from firmware_io.probe import StreamProbe, probe_stream

if TYPE_CHECKING:  # the ros2 extra
    from edge.transport.mcap_record import McapRecorder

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
# The serial reader's queue, in seconds of the nominal stream (2 MB at 200 Hz): a loop behind
# sheds its extras to catch up (TrackingLoop's LoadShedding), and poses minutes late are of
# no use to a robot, while each queued megabyte stays in the heap, fragmented, once drained.
QUEUE_S = 120.0
OPEN_FILES_WARN = 0.9  # of the limit, in use
PROBE_S = 2.0  # check --device listens this long: a few hundred frames, a rate to 1 %
# How often freed heap goes back to the system: the steps' and batches' buffers come and go in
# the one malloc arena, and the free holes they leave stay resident (the heap grew 1.2 MB over
# an 8-hour soak with its memory in use flat) until malloc_trim hands their pages back. A trim
# takes a few ms with the arena locked, so it runs just after a window, with the step idle.
TRIM_EVERY_S = 60.0


def retention_policy(config: EdgeConfig) -> RetentionPolicy:
    r = config.records
    return RetentionPolicy(max_bytes=int(r.max_mb * 2**20), keep=r.keep, max_age_s=r.max_age_h * 3600.0,
                           min_free_bytes=int(r.min_free_mb * 2**20))


class Daemon:
    def __init__(self, config: EdgeConfig) -> None:
        self.config = config
        self.stop = threading.Event()
        share_one_malloc_arena()
        ensure_open_files()
        self._files_crowded = False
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
        self._trims = (0, 0.0)  # malloc_trim calls, the longest in ms
        self.odometry = self._highrate()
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
        bytes_per_s = IMUSOL_FRAME_LEN * self.bundle.rate_hz
        reader = SerialReader(link, stall_s=cfg.serial.stall_s, restart=self._restarter(configurator) if cfg.serial.restart_stalled else None,
                              hold_s=batch_s, bytes_per_s=bytes_per_s, max_queued_bytes=int(QUEUE_S * bytes_per_s),
                              reopened=(lambda _link: configurator.configure(rate_hz=cfg.serial.rate_hz)) if cfg.serial.configure else None)
        self._wake = reader.wake
        # The loop sleeps in the reader's queue; a finished step or a pose query wakes it there.
        tracker = Tracker(self.model, fill_max_s=cfg.pipeline.fill_max_s, mount_quat_bs=cfg.imu_mount.quat_bs,
                          worker=self.step_worker, on_step_done=reader.wake, direction=cfg.pipeline.direction,
                          covariance=self.bundle.covariance)
        try:
            publisher = Publisher(cfg.zenoh.robot_id, zenoh_config(cfg.zenoh.mode, cfg.zenoh.listen, cfg.zenoh.connect,
                                                                   cfg.zenoh.multicast_scouting, cfg.zenoh.config_file,
                                                                   cfg.zenoh.shared_memory),
                                  on_query=reader.wake)
        except (zenoh.ZError, ZenohConfigError, RobotIdTaken) as exc:
            log.error("zenoh: %s", str(exc).splitlines()[0][:300])
            return EXIT_CONFIG
        power = open_power(cfg.power.source, cfg.power.sysfs_root, cfg.power.tegrastats)
        records = Records(Path(cfg.records.log_dir), retention_policy(cfg), capture=cfg.records.capture,
                          robot_id=cfg.zenoh.robot_id, source=publisher.source)
        mcap = self._mcap_recorder()
        sinks = [publisher, *self._ros_bridge(publisher), *([mcap] if mcap is not None else []), records]
        loop = TrackingLoop(tracker, sinks, records=records, odometry=self.odometry, power=power, on_frames=reader.frames_seen)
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
            next_trim = last_window + TRIM_EVERY_S
            while not self.stop.is_set():
                now = time.monotonic()
                wait_s = min(cadence.wait_s(now), batch.wait_s(now), idle_wake_s)
                chunk, arrived_s = reader.get(timeout_s=max(wait_s, 0.001))
                if chunk:
                    records.raw(chunk)
                    batch.add(chunk, arrived_s)
                restarted = chunk is STREAM_RESTARTED  # the port came back: perhaps another device
                finished: list[WindowResult] = []  # windows come out here, or later from poll
                if restarted or batch.due(time.monotonic(), loop.samples_due()):
                    finished = loop.decode(batch.take(time.monotonic()), batch.arrived_s)
                if restarted:
                    finished += loop.stream_restarted()
                finished += loop.poll()
                now = time.monotonic()
                status_due = cadence.due(now, with_window=bool(finished))
                if status_due:  # the status counts every sample decoded
                    finished += loop.push_held()
                if finished:
                    loop.emit(finished)
                    last_window = time.monotonic()
                    if last_window >= next_trim:
                        trim_started = time.perf_counter()
                        return_freed_memory()
                        self._trims = (self._trims[0] + 1, max(self._trims[1], (time.perf_counter() - trim_started) * 1000.0))
                        next_trim = last_window + TRIM_EVERY_S
                reader.wanted_bytes = batch.bytes_wanted(loop.samples_due())
                publisher.answer_queries()
                if time.monotonic() - last_window < cfg.pipeline.window_timeout_s:
                    notifier.watchdog()
                    watchdog_stopped = False
                elif not watchdog_stopped:
                    watchdog_stopped = True
                    log.error("no window for %.0f s: watchdog pings stopped, so that systemd restarts the daemon",
                              cfg.pipeline.window_timeout_s)
                if status_due:
                    loop.status(self._status(loop, link, reader, power, records, mcap, publisher))
                    cadence.sent(now)
        except StreamMismatch as exc:
            log.error("stream does not match the bundle: %s", exc)
            exit_code = EXIT_STREAM
        finally:
            self.stop.set()
            reader.join()
            notifier.stopping()
            dropped = loop.finish()
            self.step_worker.shutdown()
            log.info("stopped: %d windows published; partial window of %d samples dropped", loop.windows, dropped)
            records.note({"event": "stop", "utc": time.time(), "windows": loop.windows, "partial_window_dropped_samples": dropped,
                          "decoder": loop.decoder.stats.as_dict(), "cpu_ms_per_window": loop.cpu.summary(loop.windows)})
            loop.close()
            link.close()
            power.close()
            notifier.close()
        return exit_code

    def _ros_bridge(self, publisher: Publisher) -> list:
        """The ROS 2 node on the daemon's Zenoh session; none when ``ros2.enabled`` is false."""
        if not self.config.ros2.enabled:
            return []
        from edge.transport.ros2 import Ros2Bridge  # the ros2 extra, loaded only when asked for

        c = self.config
        bridge = Ros2Bridge(publisher.session, c.ros2, c.odometry.pose_covariance(self.bundle.covariance), self.bundle.features.magnetometer,
                            window_odometry=self.odometry is None, rate_hz=self.bundle.rate_hz, mount=c.imu_mount.mount)
        log.info("ROS 2 (rmw_zenoh, domain %d): node %s publishing %s", self.config.ros2.domain_id, bridge.node_token_key,
                 ", ".join(p.topic for p in bridge.publishers))
        return [bridge]

    def _highrate(self):
        """High-rate odometry (``odometry.rate_hz`` > 0), or None."""
        o = self.config.odometry
        if o.rate_hz <= 0:
            return None
        if o.rate_hz > self.bundle.rate_hz:
            raise ConfigError(f"odometry.rate_hz {o.rate_hz:g} is above the bundle's sample rate of {self.bundle.rate_hz:g} Hz")
        return HighRateOdometry(o.rate_hz, self.bundle.rate_hz, o.blend_s, self.config.imu_mount.quat_bs)

    def _mcap_recorder(self):
        """The MCAP recording of ``records.mcap``, or None when it is not set."""
        if not self.config.records.mcap:
            return None
        from edge.transport.mcap_record import McapRecorder  # the ros2 extra, loaded only when asked for

        r = self.config.records
        c = self.config
        return McapRecorder(Path(r.mcap), c.ros2, c.odometry.pose_covariance(self.bundle.covariance), self.bundle.features.magnetometer,
                            max_bytes=int(r.max_mb * 2**20), keep=r.keep, window_odometry=self.odometry is None,
                            rate_hz=self.bundle.rate_hz, mount=c.imu_mount.mount)

    def probe_device(self, seconds: float = PROBE_S) -> StreamProbe:
        """What ``run`` would hear on the port: the device set up as ``run`` sets it up
        (``serial.configure``), then ``seconds`` of its stream. Raises OSError naming the port."""
        with SerialLink(self.config.serial.port, baud=self.config.serial.baud, stop=self.stop) as link:
            link.open()
            first = self._configure_device(link, DeviceConfigurator(link)) if self.config.serial.configure else b""
            return probe_stream(link, seconds, first)

    def _configure_device(self, link: SerialLink, configurator: DeviceConfigurator) -> bytes:
        """Set the device's rate; returns the stream's first bytes, read with the last reply."""
        try:
            link.open()
            return configurator.configure(rate_hz=self.config.serial.rate_hz)
        except (DeviceNotAnswering, OSError) as exc:
            log.warning("device configuration failed, streaming as it is: %s", exc)
            return b""

    def _open_files(self) -> dict[str, int]:
        """The descriptors in use, with a warning each time they pass 90 % of the limit."""
        files = open_files()
        crowded = files["limit"] > 0 and files["open"] >= OPEN_FILES_WARN * files["limit"]
        if crowded and not self._files_crowded:
            log.warning("open files: %d of the limit of %d are in use; at the limit Zenoh, the port and the records fail",
                        files["open"], files["limit"])
        self._files_crowded = crowded
        return files

    @staticmethod
    def _restarter(configurator: DeviceConfigurator):
        """Switch a silent device's output back on (a power cycle with a saved disabled
        configuration); returns the stream's first bytes."""
        def restart(_link: SerialLink) -> bytes:
            configurator.set_streaming(True)
            return configurator.last_raw
        return restart

    def _status(self, loop: TrackingLoop, link: SerialLink, reader: SerialReader, power: PowerSource, records: Records,
                mcap: McapRecorder | None, publisher: Publisher) -> Status:
        return Status(
            uptime_s=round(time.monotonic() - self.started, 3),
            mode=self.model.mode,
            providers=self.model.providers,
            bundle=str(self.bundle.path),
            sample_rate_hz=self.bundle.rate_hz,
            serial={"port": self.config.serial.port, "connected": link.connected, "reconnects": link.reconnects,
                    "disconnects": link.disconnects} | asdict(reader.stats),
            **loop.counters(),
            odometry={"rate_hz": self.config.odometry.rate_hz, "poses": loop.odom_ms.count,
                      "largest_correction_step_m": round(self.odometry.largest_step_m, 4) if self.odometry else None},
            power=power.read() or {"source": "pending"},
            memory=memory_mb() | {"trims": self._trims[0], "trim_ms_max": round(self._trims[1], 2)},
            records=records.stats(),
            open_files=self._open_files(),
            robot_id=publisher.robot_id_status(),
            mcap=None if mcap is None else mcap.stats(),
        )
