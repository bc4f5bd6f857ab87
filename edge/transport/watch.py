"""``neurit-edge watch``: print live poses and status of one robot, or all of them.

A subscriber needs only the message schema (``edge.transport.publish``): this imports neither the
pipeline nor onnxruntime. Zenoh delivers into channels that the main thread polls, so no
Python code runs on Zenoh's threads and SIGTERM is seen within one poll. Every message is
checked against its schema; what fails is skipped and counted, never printed as a pose.
Only messages from the session that claims their robot id are shown
(``edge.transport.attribution``); the others are hidden and counted, and two sessions
claiming one id are a conflict, reported on stderr.
"""
from __future__ import annotations

import json
import logging
import math
import sys
import threading
import time

import zenoh

from edge.transport.attribution import Attribution
from edge.transport.publish import Status, decode_message, message_problem, zenoh_config

log = logging.getLogger("neurit-edge")

POLL_S = 0.02
CLIENT_RETRY_S = 0.5


def describe(message: dict) -> str:
    schema = message["schema"]
    if schema.startswith("neurit.pose/"):
        flags = ",".join(message["flags"]) or "-"
        return (f"pose   {message['robot']} #{message['seq']} t={message['t']:.3f}s x={message['x']:+.2f} y={message['y']:+.2f} "
                f"heading={math.degrees(message['heading']):+.0f}deg course={math.degrees(message['course']):+.0f}deg speed={message['speed']:.2f}m/s flags={flags}")
    if schema.startswith("neurit.status/"):
        status = Status.from_message(message)
        lat, dec, power = status.latency_ms, status.decoder, status.power
        watts = f"{power['total_mw'] / 1000:.2f}W ({power['source']})" if "total_mw" in power else power.get("source", "?")
        model, e2e = lat.get("model", {}), lat.get("end_to_end", {})
        return (f"status {message['robot']} up={status.uptime_s:.0f}s mode={status.mode} windows={status.windows} "
                f"crc={dec.get('crc_errors')} resyncs={dec.get('resyncs')} dropped={dec.get('dropped_samples')} lost={dec.get('lost_bytes')}B "
                f"resets={status.pipeline.get('state_resets')} "
                f"model p50/p99={model.get('p50')}/{model.get('p99')}ms e2e p50/p99={e2e.get('p50')}/{e2e.get('p99')}ms power={watts}")
    return json.dumps(message)


def open_session(config: zenoh.Config, stop: threading.Event, deadline: float | None) -> zenoh.Session | None:
    """A session, once it can open: a client fails at once while nothing it may connect to
    answers (a watcher started before its daemon), so it tries every ``CLIENT_RETRY_S``;
    None when stopped or out of time first."""
    waiting = False
    while True:
        try:
            return zenoh.open(config)
        except zenoh.ZError as exc:
            if "Unable to connect" not in str(exc):
                raise
            if not waiting:
                log.info("waiting for a router or daemon to connect to (client mode): %s", str(exc).splitlines()[0][:200])
                waiting = True
        if stop.wait(CLIENT_RETRY_S) or (deadline is not None and time.monotonic() >= deadline):
            return None


def watch(robot: str | None, mode: str, listen: list[str], connect: list[str], multicast: bool,
          duration_s: float | None, as_json: bool, tracks: bool, stop: threading.Event, out=sys.stdout,
          config_file: str = "", view=None) -> int:
    """Print poses and status; with ``view`` (``edge.transport.foxglove_view.FoxgloveView``) also show
    them, the tracks and the high-rate odometry there."""
    who = robot or "*"
    leaves = ["pose", "status"] + (["track"] if tracks or view is not None else []) + (["odom"] if view is not None else [])
    skipped = 0
    deadline = time.monotonic() + duration_s if duration_s else None
    session = open_session(zenoh_config(mode, listen, connect, multicast, config_file), stop, deadline)
    if session is None:
        return 0
    with session:
        attribution = Attribution(session)
        subscribers = [session.declare_subscriber(f"neurit/{who}/{leaf}", zenoh.handlers.FifoChannel(1024)) for leaf in leaves]

        def show(arrived_s: float, message: dict) -> None:
            if view is not None:
                view.show(message, arrived_s)
            if message["schema"].startswith("neurit.odom/") or (message["schema"].startswith("neurit.track/") and not tracks):
                return  # for the view only: 50 lines a second would drown the text
            out.write((json.dumps(message) if as_json else describe(message)) + "\n")

        try:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                samples = [sample for sub in subscribers if (sample := sub.try_recv()) is not None]
                if not samples:
                    for arrived_s, message in attribution.poll(time.monotonic()):
                        show(arrived_s, message)
                    out.flush()
                    stop.wait(POLL_S)
                    continue
                for sample in samples:
                    try:
                        message, problem = decode_message(sample.payload.to_bytes()), None
                    except ValueError as exc:  # not JSON, not UTF-8, too large or nested too deeply
                        message, problem = None, str(exc).splitlines()[0][:200]
                    if problem is None:
                        problem = message_problem(message)
                    if problem is None and message["robot"] != str(sample.key_expr).split("/")[1]:
                        problem = f"robot {message['robot'][:40]!r} on {sample.key_expr}"
                    if problem is not None:
                        skipped += 1
                        log.debug("skipped a message on %s: %s", sample.key_expr, problem)
                        continue
                    for arrived_s, shown in attribution.offer(message, time.monotonic()):
                        show(arrived_s, shown)
                out.flush()
        finally:
            for sub in subscribers:
                sub.undeclare()
    hidden = sum(attribution.hidden.values())
    if skipped or hidden or attribution.conflicts:
        log.warning("skipped %d messages that were not valid neurit messages; hid %d that no claim attributes%s; "
                    "%d robot id conflicts", skipped, hidden,
                    "".join(f", {n} for {robot}" for robot, n in sorted(attribution.hidden.items())[:10]), attribution.conflicts)
    return 0
