"""``neurit-edge watch``: print live poses and status of one robot, or all of them.

Zenoh callbacks only hand messages to a queue; printing happens on the main thread.
"""
from __future__ import annotations

import json
import math
import queue
import sys
import threading
import time

import zenoh

from edge.publish import zenoh_config


def describe(message: dict) -> str:
    schema = message.get("schema", "")
    if schema.startswith("neurit.pose/"):
        flags = ",".join(message.get("flags", [])) or "-"
        return (f"pose   {message['robot']} #{message['seq']} t={message['t']:.3f}s x={message['x']:+.2f} y={message['y']:+.2f} "
                f"heading={math.degrees(message['heading']):+.0f}deg speed={message['speed']:.2f}m/s flags={flags}")
    if schema.startswith("neurit.status/"):
        lat = message.get("latency_ms", {})
        dec = message.get("decoder", {})
        power = message.get("power", {})
        watts = f"{power['total_mw'] / 1000:.2f}W ({power['source']})" if "total_mw" in power else power.get("source", "?")
        return (f"status {message['robot']} up={message['uptime_s']:.0f}s mode={message['mode']} windows={message['windows']} "
                f"crc={dec.get('crc_errors')} resyncs={dec.get('resyncs')} dropped={dec.get('dropped_samples')} "
                f"resets={message.get('pipeline', {}).get('state_resets')} "
                f"model p50/p99={lat.get('model', {}).get('p50')}/{lat.get('model', {}).get('p99')}ms "
                f"e2e p50/p99={lat.get('end_to_end', {}).get('p50')}/{lat.get('end_to_end', {}).get('p99')}ms power={watts}")
    return json.dumps(message)


def watch(robot: str | None, mode: str, listen: list[str], connect: list[str], multicast: bool,
          duration_s: float | None, as_json: bool, tracks: bool, stop: threading.Event, out=sys.stdout) -> int:
    inbox: queue.Queue = queue.Queue(maxsize=10000)

    def enqueue(sample: zenoh.Sample) -> None:
        try:
            inbox.put_nowait(sample.payload.to_bytes())
        except queue.Full:
            pass

    who = robot or "*"
    leaves = ["pose", "status"] + (["track"] if tracks else [])
    with zenoh.open(zenoh_config(mode, listen, connect, multicast)) as session:
        subscribers = [session.declare_subscriber(f"neurit/{who}/{leaf}", enqueue) for leaf in leaves]
        deadline = time.monotonic() + duration_s if duration_s else None
        try:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                try:
                    payload = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                try:
                    message = json.loads(payload)
                except json.JSONDecodeError:
                    continue
                out.write((json.dumps(message) if as_json else describe(message)) + "\n")
                out.flush()
        finally:
            for sub in subscribers:
                sub.undeclare()
    return 0
