"""``neurit-sim``: generate datasets of a simulated robot and IMU; plot a sequence."""
from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from pathlib import Path

from firmware_io.recording import RecordingError, read_recording
from sim.generate import PRESETS, generate_dataset
from sim.imu import IMU_PROFILES
from firmware_io.logs import run_command

log = logging.getLogger("neurit-sim")


def cmd_generate(args: argparse.Namespace) -> int:
    start = time.monotonic()
    try:
        names = generate_dataset(args.preset, args.out, args.seed, jobs=args.jobs, overwrite=args.overwrite,
                                 imu=args.imu, fusion=_fusion(args), magnetometer=not args.no_magnetometer)
    except (FileExistsError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    log.info("%d sequences in %s (%.1f s)", len(names), args.out, time.monotonic() - start)
    return 0


def cmd_sequence(args: argparse.Namespace) -> int:
    from firmware_io.recording import write_recording
    from sim.generate import SequenceSpec, robot_constants, simulate

    split = "test-unseen" if args.building != "A" else "test-seen"
    imu = IMU_PROFILES[args.imu]
    spec = SequenceSpec(args.building, args.duration, args.seed, _fusion(args), not args.no_magnetometer)
    recording = simulate(spec, robot_constants(args.robot_seed, imu), imu)
    recording.info.update({"split": split, "dataset_seed": args.robot_seed, "imu_profile": args.imu})
    try:
        write_recording(args.out, recording, overwrite=args.overwrite)
    except FileExistsError as exc:
        log.error("%s", exc)
        return 2
    log.info("wrote %s: building %s (%s), %.0f s, %.0f m", args.out, args.building, split, args.duration, recording.info["distance_m"])
    return 0


def _fusion(args: argparse.Namespace) -> str:
    return "none" if args.no_orientation else "6axis"


def _add_sensor_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--imu", choices=tuple(IMU_PROFILES), default="ch110",
                        help="sensor class: the calibrated CH110, or a consumer 6-axis part with vibration and drift")
    parser.add_argument("--no-orientation", action="store_true",
                        help="the unit reports no orientation; the recording gets the one neurit-import would compute")
    parser.add_argument("--no-magnetometer", action="store_true", help="the unit has no magnetometer")


def cmd_plot(args: argparse.Namespace) -> int:
    from sim.plot import plot_sequence

    try:
        recording = read_recording(args.sequence)
    except RecordingError as exc:
        log.error("%s", exc)
        return 2
    log.info("wrote %s", plot_sequence(recording, args.out, title=str(args.sequence)))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="neurit-sim", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser("generate", help="write a dataset in the reference layout")
    gen.add_argument("--preset", choices=tuple(PRESETS), required=True)
    gen.add_argument("--out", type=Path, required=True)
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="worker processes")
    gen.add_argument("--overwrite", action="store_true", help="replace sequences that exist")
    _add_sensor_arguments(gen)
    gen.set_defaults(func=cmd_generate)
    seq = sub.add_parser("sequence", help="write one sequence")
    seq.add_argument("--building", choices=("A", "B", "C"), default="B")
    seq.add_argument("--duration", type=float, default=120.0, help="seconds")
    seq.add_argument("--seed", type=int, default=0, help="route and power-up seed")
    seq.add_argument("--robot-seed", type=int, default=0, help="the robot's dataset seed (its IMU unit and mounting)")
    seq.add_argument("--out", type=Path, required=True)
    seq.add_argument("--overwrite", action="store_true")
    _add_sensor_arguments(seq)
    seq.set_defaults(func=cmd_sequence)
    plot = sub.add_parser("plot", help="plot one sequence: plan, path, field, yaw drift")
    plot.add_argument("sequence", type=Path)
    plot.add_argument("--out", type=Path, required=True)
    plot.set_defaults(func=cmd_plot)
    return run_command(parser, argv)


if __name__ == "__main__":
    sys.exit(main())
