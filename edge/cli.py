"""``neurit-edge``: the tracking daemon and its tools.

    neurit-edge run [--config edge.toml] [--port P] [--bundle B] [--robot-id ID] [--listen EP] [--connect EP] [--log-dir D] [--mode cpu|gpu] [--mcap FILE]
    neurit-edge replay --bundle B --recording SEQ_DIR --out DIR [--mode cpu|gpu] [--backend onnxruntime|tensorrt] [--align anchor|se2] [--mcap FILE]
    neurit-edge watch [--robot ID] [--connect EP] [--json] [--foxglove [--port 8765]]
    neurit-edge check [--config edge.toml] [--bundle B] [--mode cpu|gpu]
    neurit-edge tum [--log-dir neurit-logs] OUT.tum
    neurit-edge profile --bundle B [--mode cpu|gpu] [--backend onnxruntime|tensorrt] [--precision fp32|fp16] [--threads N] [--windows N] [--paced-windows N] [--recording SEQ] [--json] [--out DIR]
"""
from __future__ import annotations

import argparse
import datetime
import json
import logging
import os
import signal
import sys
import threading
from pathlib import Path

import numpy as np
import zenoh

from edge.inference.bundle import BundleError, load_bundle
from edge.service.config import (CHOICES, ConfigError, EdgeConfig, apply_overrides, check_environment, default_of, example_toml, help_of,
                                 load_config)
from firmware_io.logs import run_command

log = logging.getLogger("neurit-edge")


def version() -> str:
    from importlib import metadata  # 1.5 MB of modules resident: looked up only when asked

    try:
        return metadata.version("neurit-edge")
    except metadata.PackageNotFoundError:
        return "unknown"


class VersionAction(argparse.Action):
    """``--version``: argparse's own action would look the version up on every start."""

    def __init__(self, option_strings, dest=argparse.SUPPRESS, default=argparse.SUPPRESS, help="show the version and exit"):
        super().__init__(option_strings, dest=dest, default=default, nargs=0, help=help)

    def __call__(self, parser, namespace, values, option_string=None):
        sys.stdout.write(f"neurit-edge {version()}\n")
        parser.exit()


def daemon_config(args: argparse.Namespace, port_may_be_missing: bool = False) -> EdgeConfig:
    """The configuration ``run`` would start with: the file, the flags over it, paths checked."""
    config = load_config(args.config)
    apply_overrides(config, {
        "serial.port": args.port, "model.bundle": args.bundle, "zenoh.robot_id": args.robot_id,
        "zenoh.listen": args.listen, "zenoh.connect": args.connect, "records.log_dir": args.log_dir,
        "model.mode": args.mode, "zenoh.mode": args.zenoh_mode, "records.mcap": args.mcap,
    })
    check_environment(config, port_may_be_missing)
    if port_may_be_missing and not os.path.lexists(config.serial.port):
        log.warning("serial.port %s does not exist yet: waiting for the device", config.serial.port)
    return config


def cmd_run(args: argparse.Namespace) -> int:
    from edge.service.daemon import EXIT_CONFIG, Daemon
    from edge.service.process import ResourceLimit
    from edge.inference.runtime import GpuUnavailable

    try:
        daemon = Daemon(daemon_config(args, port_may_be_missing=True))
    except (ConfigError, BundleError, GpuUnavailable, ResourceLimit) as exc:
        log.error("%s", exc)
        return EXIT_CONFIG
    daemon.install_signal_handlers()
    return daemon.run()


def cmd_check(args: argparse.Namespace) -> int:
    """Would ``run`` start here? Everything it does before opening the port and Zenoh: the
    config, the paths, the bundle, and the model session proven by a first step; with
    ``--device``, also the device: set up as run sets it up, and its stream heard and checked
    against the bundle as run checks it."""
    from edge.service.daemon import EXIT_CONFIG, EXIT_STREAM, Daemon
    from edge.service.process import ResourceLimit
    from edge.inference.runtime import GpuUnavailable
    from edge.tracking.pipeline import StreamMismatch, check_stream

    try:
        daemon = Daemon(daemon_config(args))
    except (ConfigError, BundleError, GpuUnavailable, ResourceLimit) as exc:
        log.error("%s", exc)
        return EXIT_CONFIG
    bundle, model = daemon.bundle, daemon.model
    report = {"ok": True, "version": version(), "bundle": str(bundle.path), "sha256": bundle.manifest["model"]["sha256"],
              "mode": model.mode, "providers": model.providers, "port": daemon.config.serial.port}
    if args.device:
        try:
            probe = daemon.probe_device()
        except OSError as exc:
            log.error("serial.port: %s", str(exc).splitlines()[0][:300])
            return EXIT_STREAM
        problem = probe.problem()
        if problem is None:
            try:
                check_stream(probe.samples, bundle.features)
            except StreamMismatch as exc:
                problem = f"stream does not match the bundle: {exc}"
        if problem is not None:
            log.error("%s", problem)
            return EXIT_STREAM
        report["device"] = probe.as_dict()
    sys.stdout.write(json.dumps(report) + "\n")
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from edge.offline.evaluation import EvaluationError
    from edge.tracking.pipeline import StreamMismatch
    from edge.inference.backends import open_model
    from edge.offline.replay import metrics_line, replay, write_outputs
    from edge.inference.runtime import GpuUnavailable
    from firmware_io.recording import RecordingError, read_recording

    out = Path(args.out)
    if (out / "trajectory.tum").exists() and not args.overwrite:
        log.error("%s already holds a replay; pass --overwrite or choose another --out", out)
        return 2
    if args.mcap and Path(args.mcap).exists():
        log.error("%s exists; choose another --mcap (a recording is never written over)", args.mcap)
        return 2
    mcap_start_ns = None
    if args.mcap_start:
        try:
            start = datetime.datetime.fromisoformat(args.mcap_start)
        except ValueError:
            log.error("--mcap-start %r: not an ISO 8601 time (e.g. 2026-12-21T09:00:00Z)", args.mcap_start[:60])
            return 2
        if start.tzinfo is None:
            log.error("--mcap-start %r: give the time zone (Z or +01:00)", args.mcap_start[:60])
            return 2
        mcap_start_ns = round(start.timestamp() * 1e9)
    try:
        bundle = load_bundle(args.bundle)
        model = open_model(bundle, backend=args.backend, mode=args.mode, precision=args.precision)
        recording = read_recording(args.recording)
    except (BundleError, GpuUnavailable, RecordingError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    name = Path(args.recording).name
    try:
        trajectory, result = replay(model, recording, name, args.align, Path(args.mcap) if args.mcap else None, bundle.covariance,
                                    args.direction, mcap_start_ns)
    except (StreamMismatch, EvaluationError, ValueError, OSError) as exc:
        log.error("%s: %s", args.recording, exc)
        return 2
    written = write_outputs(out, trajectory, result, name)
    if result is not None:
        log.info("%s over %.0f m (%s)", metrics_line(result.metrics), result.metrics["length_m"], result.alignment)
    log.info("wrote %s", ", ".join(str(p) for p in written))
    return 0


def cmd_example_config(args: argparse.Namespace) -> int:
    """Every key of edge.toml with its default and help (``docs/config.md`` is this output)."""
    print(example_toml(), end="")
    return 0


def cmd_tum(args: argparse.Namespace) -> int:
    """The records' per-sample track as one TUM trajectory, for evo."""
    from edge.service.records import read_track, tum_lines

    track = read_track(Path(args.log_dir))
    if not len(track):
        log.error("%s holds no track records (track-*.bin)", args.log_dir)
        return 2
    Path(args.out).write_text(tum_lines(track["t_s"], np.column_stack([track["x_m"], track["y_m"]]), track["heading_rad"]))
    log.info("wrote %d poses (device time %.3f to %.3f s) to %s", len(track), track["t_s"][0], track["t_s"][-1], args.out)
    return 0


def cmd_profile(args: argparse.Namespace) -> int:
    from edge.offline.profile import ProfileError, markdown_report, profile, write_report
    from edge.inference.runtime import GpuUnavailable
    from firmware_io.recording import RecordingError

    try:
        result = profile(Path(args.bundle), args.mode, args.threads, args.windows, args.warmup,
                         Path(args.recording) if args.recording else None, args.power, args.allow_cpu_fallback,
                         args.backend, args.precision, args.paced_windows)
    except (BundleError, GpuUnavailable, RecordingError, ProfileError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    if args.out:
        log.info("wrote %s", ", ".join(str(p) for p in write_report(result, Path(args.out))))
    if args.json:
        sys.stdout.write(json.dumps({k: v for k, v in result.items() if k != "times_ms"}) + "\n")
    elif not args.out:
        sys.stdout.write(markdown_report(result))
    return 0


def cmd_watch(args: argparse.Namespace) -> int:
    from edge.transport.publish import ZenohConfigError, endpoint_problem
    from edge.transport.watch import watch

    for flag, endpoints in (("--listen", args.listen or []), ("--connect", args.connect or [])):
        for endpoint in endpoints:
            if problem := endpoint_problem(endpoint, listen=flag == "--listen"):
                log.error("%s: %s", flag, problem)
                return 2

    stop = threading.Event()
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: stop.set())
    if args.robot is not None:
        try:
            apply_overrides(EdgeConfig(), {"zenoh.robot_id": args.robot})
        except ConfigError as exc:
            log.error("--robot: %s", exc)
            return 2
    view = None
    if args.foxglove:
        try:
            from edge.transport.foxglove_view import FoxgloveView  # the view extra
        except ModuleNotFoundError:
            log.error("--foxglove needs the view extra: pip install 'neurit-edge[view]'")
            return 2
        try:
            view = FoxgloveView(args.foxglove_host, args.port, one_robot=args.robot is not None)
        except RuntimeError as exc:
            log.error("--foxglove: cannot serve on %s:%d: %s", args.foxglove_host, args.port, exc)
            return 2
    mode = args.zenoh_mode or ("peer" if args.listen else "client")
    if mode == "client" and args.listen:
        log.error("--listen: a Zenoh client cannot listen; use --zenoh-mode peer, or --connect to the daemon")
        return 2
    try:
        return watch(args.robot, mode, args.listen or [], args.connect or [], not args.no_multicast,
                     args.duration, args.json, args.tracks, stop, config_file=args.zenoh_config or "", view=view)
    except (zenoh.ZError, ZenohConfigError) as exc:
        log.error("zenoh: %s", str(exc).splitlines()[0][:300])
        return 2
    finally:
        if view is not None:
            view.close()


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="neurit-edge", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action=VersionAction)
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="track from the serial IMU and publish over Zenoh")
    check = sub.add_parser("check", help="check that run would start: config, paths, bundle, one model step")
    for command in (run, check):
        command.add_argument("--config", type=Path, help="edge.toml (defaults apply without one)")
        command.add_argument("--port")
        command.add_argument("--bundle")
        command.add_argument("--robot-id")
        command.add_argument("--listen", action="append", help="Zenoh endpoint to listen on (repeatable)")
        command.add_argument("--connect", action="append", help="Zenoh endpoint to connect to (repeatable)")
        command.add_argument("--zenoh-mode", choices=CHOICES[("zenoh", "mode")])
        command.add_argument("--log-dir")
        command.add_argument("--mode", choices=CHOICES[("model", "mode")])
        command.add_argument("--mcap", help="also record the raw IMU, odometry, tf and status as MCAP here (records.mcap)")
    check.add_argument("--device", action="store_true",
                       help="also open the port, set the device up as run does (serial.configure), and check 2 s of its "
                            "stream (with the daemon stopped: one reader gets a port's bytes)")
    run.set_defaults(func=cmd_run)
    check.set_defaults(func=cmd_check)

    replay = sub.add_parser("replay", help="the same pipeline over a recording, offline")
    replay.add_argument("--bundle", required=True)
    replay.add_argument("--recording", required=True)
    replay.add_argument("--out", required=True)
    replay.add_argument("--mode", choices=CHOICES[("model", "mode")], default=default_of("model", "mode"))
    replay.add_argument("--backend", choices=CHOICES[("model", "backend")], default=default_of("model", "backend"))
    replay.add_argument("--precision", choices=CHOICES[("model", "precision")], default=default_of("model", "precision"))
    replay.add_argument("--overwrite", action="store_true")
    replay.add_argument("--mcap", help="also record the samples, odometry, tf and status as MCAP (ROS 2 messages) here")
    replay.add_argument("--mcap-start", help="the wall-clock time (ISO 8601 with a zone) of the recording's first sample in the "
                                              "MCAP; default: now, unless the recording is timed by the UNIX epoch already")
    replay.add_argument("--align", choices=("anchor", "se2"), default="anchor",
                        help="anchor: ground truth from the same start (default); se2: also fit rotation and shift")
    replay.add_argument("--direction", choices=CHOICES[("pipeline", "direction")], default=default_of("pipeline", "direction"),
                        help=f"as the daemon's pipeline.direction: {help_of('pipeline', 'direction')}")
    replay.set_defaults(func=cmd_replay)

    example = sub.add_parser("example-config", help="print an edge.toml with every key, its default and its help")
    example.set_defaults(func=cmd_example_config)

    tum = sub.add_parser("tum", help="write the records' per-sample track as a TUM trajectory (for evo)")
    tum.add_argument("--log-dir", default="neurit-logs")
    tum.add_argument("out")
    tum.set_defaults(func=cmd_tum)

    prof = sub.add_parser("profile", help="what a window costs here: model latency, pipeline CPU, memory, power")
    prof.add_argument("--bundle", required=True)
    prof.add_argument("--mode", choices=CHOICES[("model", "mode")], default=default_of("model", "mode"))
    prof.add_argument("--backend", choices=CHOICES[("model", "backend")], default=default_of("model", "backend"))
    prof.add_argument("--precision", choices=CHOICES[("model", "precision")], default=default_of("model", "precision"),
                      help=help_of("model", "precision"))
    prof.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads (the daemon's model.threads)")
    prof.add_argument("--windows", type=int, default=200, help="timed windows")
    prof.add_argument("--warmup", type=int, default=10)
    prof.add_argument("--paced-windows", type=int, default=20,
                      help="then step this many windows at the device's rate, a window's time apart, as the daemon does (0: none)")
    prof.add_argument("--recording", help="a recording's sequence directory (default: synthetic windows of a robot at rest)")
    prof.add_argument("--power", choices=CHOICES[("power", "source")], default=default_of("power", "source"))
    prof.add_argument("--allow-cpu-fallback", action="store_true", help="in GPU mode, run on the CPU where no GPU provider runs")
    prof.add_argument("--json", action="store_true", help="print one JSON object")
    prof.add_argument("--out", help="write profile.json, profile.md and latency.png here")
    prof.set_defaults(func=cmd_profile)

    watch = sub.add_parser("watch", help="print live poses and status")
    watch.add_argument("--robot", help="robot id (default: all)")
    watch.add_argument("--listen", action="append")
    watch.add_argument("--connect", action="append")
    watch.add_argument("--zenoh-mode", choices=CHOICES[("zenoh", "mode")],
                       help="client (the default: everything comes through the daemon or router it connects to, "
                            "past their access control), or peer (the default with --listen, which a client cannot)")
    watch.add_argument("--no-multicast", action="store_true")
    watch.add_argument("--zenoh-config", help="a Zenoh JSON5 config (TLS certificates, credentials); the flags go on top")
    watch.add_argument("--duration", type=float, help="stop after this many seconds")
    watch.add_argument("--json", action="store_true", help="one JSON message per line")
    watch.add_argument("--tracks", action="store_true", help="also the per-sample tracks")
    watch.add_argument("--foxglove", action="store_true", help="also serve poses, trajectory, odometry and status to Foxglove")
    watch.add_argument("--port", type=int, default=8765, help="the Foxglove WebSocket port (0: any free one)")
    watch.add_argument("--foxglove-host", default="127.0.0.1", help="the address to serve Foxglove on (0.0.0.0: every interface)")
    watch.set_defaults(func=cmd_watch)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_command(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
