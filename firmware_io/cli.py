"""``neurit-ch110``: emulate a CH110, decode captures, record raw bytes, configure a device."""
from __future__ import annotations

import argparse
import csv
import json
import logging
import signal
import sys
import threading
import time
from pathlib import Path

import numpy as np

from firmware_io.decoder import decode_capture
from firmware_io.device_config import DeviceConfigurator, DeviceNotAnswering
from firmware_io.emulator import Ch110Emulator, FaultSpec, FaultSpecError
from firmware_io.link import DEFAULT_BAUD, SerialLink, check_baud
from firmware_io.recording import RecordingError, read_recording
from firmware_io.schema import column_names, table_rows
from firmware_io.logs import run_command

log = logging.getLogger("neurit-ch110")


def stop_on_signals() -> threading.Event:
    """An event set by SIGINT or SIGTERM, so loops end cleanly instead of dying mid-write."""
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    return stop


def cmd_emulate(args: argparse.Namespace) -> int:
    try:
        recording = read_recording(args.recording)
        faults = FaultSpec.parse(args.faults)
    except (RecordingError, FaultSpecError) as exc:
        log.error("%s", exc)
        return 2
    speed = None if args.max_speed else args.speed
    try:
        emulator = Ch110Emulator(
            recording, args.link, rate_hz=args.rate, speed=speed, faults=faults, firmware=args.firmware,
            start_disabled=args.start_disabled, repeat=args.repeat, packet=args.packet,
        )
    except (ValueError, FileExistsError) as exc:
        log.error("%s", exc)
        return 2
    stop = stop_on_signals()
    stats = emulator.run(stop)
    log.info(
        "emulator done: %d frames sent, %d dropped, %d corrupted, %d stalled, %d garbage bytes, %d overrun bytes "
        "(their frames due up to %.1f ms before)",
        stats.frames_sent, stats.frames_dropped, stats.frames_corrupted, stats.frames_stalled,
        stats.garbage_bytes, stats.overrun_bytes, stats.overrun_late_s_max * 1000,
    )
    return 0


def cmd_decode(args: argparse.Namespace) -> int:
    try:
        data = Path(args.capture).read_bytes()
    except OSError as exc:
        log.error("cannot read capture %s: %s", args.capture, exc)
        return 2
    samples, stats = decode_capture(data, rate_hz=args.rate)
    out = sys.stdout
    if args.format == "summary":
        summary = stats.as_dict()
        t = samples["t_s"][np.isfinite(samples["t_s"])]
        summary["duration_s"] = float(t[-1] - t[0]) if t.size > 1 else 0.0
        summary["rate_hz"] = float((t.size - 1) / summary["duration_s"]) if summary["duration_s"] > 0 else None
        json.dump(summary, out)
        out.write("\n")
    elif args.format == "csv":
        writer = csv.writer(out)
        writer.writerow(column_names())
        writer.writerows(table_rows(samples))
    else:
        columns = column_names()
        for row in table_rows(samples):
            out.write(json.dumps({k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in zip(columns, row)}))
            out.write("\n")
    return 0


def cmd_record(args: argparse.Namespace) -> int:
    out_path = Path(args.out)
    if out_path.exists() and not args.append:
        log.error("%s exists; refusing to overwrite a capture (pass --append to add to it)", out_path)
        return 2
    stop = stop_on_signals()
    link = SerialLink(args.port, baud=args.baud, stop=stop)
    deadline = time.monotonic() + args.duration if args.duration else None
    total = 0
    with open(out_path, "ab") as out, link:
        while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
            chunk = link.read()
            if chunk:
                out.write(chunk)
                total += len(chunk)
        out.flush()
    log.info("recorded %d bytes to %s", total, out_path)
    return 0


def cmd_configure(args: argparse.Namespace) -> int:
    if args.rate and (warning := check_baud(args.rate, args.set_baud or args.baud)):
        log.warning("%s", warning)
    with SerialLink(args.port, baud=args.baud) as link:
        try:
            link.open()
            configurator = DeviceConfigurator(link, generation=args.firmware)
            if args.version:
                sys.stdout.write(configurator.version() + "\n")
            configurator.configure(rate_hz=args.rate, baud=args.set_baud, packets=args.packets)
        except (DeviceNotAnswering, ValueError, OSError) as exc:
            log.error("%s", exc)
            return 2
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="neurit-ch110", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true")
    sub = parser.add_subparsers(dest="command", required=True)

    emulate = sub.add_parser("emulate", help="stream a recording as a CH110 on a pseudo-terminal")
    emulate.add_argument("--recording", required=True, help="sequence directory (rawdata.npy)")
    emulate.add_argument("--link", required=True, help="symlink to create, pointing at the pty device")
    emulate.add_argument("--rate", type=float, help="output rate, Hz (default: the recording's)")
    pace = emulate.add_mutually_exclusive_group()
    pace.add_argument("--speed", type=float, default=1.0, help="time scale: 1 is real time, 10 is ten times faster")
    pace.add_argument("--max-speed", action="store_true", help="as fast as the reader takes the frames")
    emulate.add_argument("--faults", help="e.g. garbage=0.01,crc=0.005,drop=0.01,stall=20:1.5,disconnect=40:2,seed=7")
    emulate.add_argument("--firmware", choices=("log", "at"), default="log", help="command set to answer")
    emulate.add_argument("--packet", choices=("91", "83"), default="91",
                         help="packet it sends (83: HI83, AT firmware only; AT+SETPTL=91 sets 0x91)")
    emulate.add_argument("--start-disabled", action="store_true", help="send nothing until a host enables the stream")
    emulate.add_argument("--repeat", type=int, default=1, help="stream the recording this many times back to back (soaks)")
    emulate.set_defaults(func=cmd_emulate)

    decode = sub.add_parser("decode", help="decode a raw capture file")
    decode.add_argument("capture")
    decode.add_argument("--format", choices=("csv", "jsonl", "summary"), default="summary")
    decode.add_argument("--rate", type=float, help="nominal rate, Hz, for dropped-sample counting")
    decode.set_defaults(func=cmd_decode)

    record = sub.add_parser("record", help="write the raw bytes a port delivers to a file")
    record.add_argument("--port", required=True)
    record.add_argument("--out", required=True)
    record.add_argument("--baud", type=int, default=DEFAULT_BAUD)
    record.add_argument("--duration", type=float, help="stop after this many seconds")
    record.add_argument("--append", action="store_true", help="add to an existing capture")
    record.set_defaults(func=cmd_record)

    configure = sub.add_parser("configure", help="set rate, baud and packets on a device")
    configure.add_argument("--port", required=True)
    configure.add_argument("--baud", type=int, default=DEFAULT_BAUD, help="baud the device speaks now")
    configure.add_argument("--firmware", choices=("auto", "log", "at"), default="auto")
    configure.add_argument("--rate", type=int, help="output rate, Hz")
    configure.add_argument("--set-baud", type=int, help="new baud")
    configure.add_argument("--packets", help="packet set (AT firmware), e.g. 91")
    configure.add_argument("--version", action="store_true", help="print the firmware version")
    configure.set_defaults(func=cmd_configure)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_command(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
