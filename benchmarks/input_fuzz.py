"""Bad input against the code that reads it: every config, bundle manifest and message must be
taken or refused with the error its reader documents, never a traceback.

Each corpus is random mutations of a valid input, nested inputs included:

- configs: the shipped ``deploy/edge.toml`` with bytes flipped, cut short, a key's value
  replaced (wrong types, NaN, huge numbers and strings, arrays and tables nested up to 400
  deep; arrays alone up to 5000) or a table added, read by ``edge.service.config.load_config`` (``run`` and ``check``
  read configs with it): ``ConfigError`` or a config.
- manifests: ``models/default``'s with a value replaced, deleted or nested likewise and the
  manifest resealed (its checksum recomputed, as a forger would), read by
  ``edge.inference.bundle.load_bundle``: ``BundleError`` or a bundle. What is taken is
  counted by the manifest's top-level key changed: the records of where the bundle came
  from (metrics, calibration, training) are not read by the runtime.
- messages: valid pose, status and claim messages with a value replaced, and random JSON
  nested up to 100,000 deep, read by ``decode_message`` and ``message_problem`` (``watch``
  reads messages with them): ``ValueError`` or a message, then a problem or none.

    python -m benchmarks.input_fuzz [--inputs 3000] [--manifests 500] [--seed 0]

Goal (issue 30): 0 tracebacks over the config, bundle and message corpora.
"""
from __future__ import annotations

import argparse
import json
import logging
import math
import random
import shutil
import sys
import tempfile
import time
import traceback
from collections import Counter
from pathlib import Path

from benchmarks.report import write_result
from edge.inference.bundle import MANIFEST_FILE, BundleError, load_bundle, manifest_checksum
from edge.service.config import ConfigError, load_config
from edge.transport.publish import CLAIM_SCHEMA, POSE_SCHEMA, Status, decode_message, message_problem, status_message
from firmware_io.logs import setup_logging

log = logging.getLogger("benchmarks.input_fuzz")

ROOT = Path(__file__).resolve().parents[1]
ODD_VALUES = [None, True, -1, 0, 2**63, -(2**70), 1e308, math.nan, math.inf, -math.inf, "", "x" * 100_000, "\x00",
              "../../etc/passwd", "/proc/self/mem", [], {}, [1, "a", None], {"a": {"b": {}}}]


def nested(depth: int, rng: random.Random):
    value = rng.choice([1, "x", None])
    for _ in range(depth):
        value = [value] if rng.random() < 0.5 else {"k": value}
    return value


def odd_value(rng: random.Random):
    return nested(rng.choice([2, 64, 65, 200, 400]), rng) if rng.random() < 0.25 else rng.choice(ODD_VALUES)


def toml_literal(value) -> str:
    """``value`` as TOML text where TOML has a way to say it (NaN and inf included), else as a
    JSON-ish text that is no valid TOML (a refusal to exercise too). Chains of one-element
    arrays and tables, however deep, are unwound without recursing."""
    opening, closing = [], []
    while isinstance(value, (list, dict)) and len(value) == 1:
        if isinstance(value, list):
            opening.append("[")
            closing.append("]")
            value = value[0]
        else:
            (key, value), = value.items()
            opening.append("{" + f"{key} = ")
            closing.append("}")
    return "".join(opening) + _toml_scalar_or_small(value) + "".join(reversed(closing))


def _toml_scalar_or_small(value) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf") if math.isinf(value) else repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(toml_literal(v) for v in value) + "]"
    return "{" + ", ".join(f"{k} = {toml_literal(v)}" for k, v in value.items()) + "}"


def mutate_config(text: str, rng: random.Random) -> bytes:
    lines = text.splitlines()
    kind = rng.choice(["flip", "cut", "value", "value", "value", "table", "deep-array"])
    if kind == "flip":
        data = bytearray(text.encode())
        for _ in range(rng.randint(1, 8)):
            data[rng.randrange(len(data))] = rng.randrange(256)
        return bytes(data)
    if kind == "cut":
        return text.encode()[: rng.randrange(len(text))]
    if kind == "table":
        return (text + f"\n[{rng.choice(['serial', 'model', 'zenoh', 'nope', 'records'])}.extra]\nx = 1\n").encode()
    if kind == "deep-array":
        depth = rng.choice([100, 1000, 5000])
        return (text + "\n[pipeline]\nfill_max_s = " + "[" * depth + "1" + "]" * depth + "\n").encode()
    assignments = [i for i, line in enumerate(lines) if "=" in line and not line.lstrip().startswith("#")]
    i = rng.choice(assignments)
    lines[i] = lines[i].split("=", 1)[0] + "= " + toml_literal(odd_value(rng))
    return "\n".join(lines).encode()


def paths_of(value, prefix=()) -> list[tuple]:
    out = [prefix] if prefix else []
    if isinstance(value, dict):
        for k, v in value.items():
            out += paths_of(v, prefix + (k,))
    elif isinstance(value, list):
        for k, v in enumerate(value[:4]):
            out += paths_of(v, prefix + (k,))
    return out


def mutate_document(document: dict, rng: random.Random, keep: tuple[str, ...] = ()) -> tuple[dict, str]:
    """A copy with one value replaced or deleted (not the top-level keys in ``keep``), and what was changed."""
    copy = json.loads(json.dumps(document))
    path = rng.choice([p for p in paths_of(copy) if p[0] not in keep])
    parent = copy
    for key in path[:-1]:
        parent = parent[key]
    where = "/".join(map(str, path))
    if rng.random() < 0.2 and isinstance(parent, dict):
        del parent[path[-1]]
        return copy, f"{where} deleted"
    parent[path[-1]] = value = odd_value(rng)
    return copy, f"{where} = {json.dumps(value)[:40]}"


def attempt(read, expected: tuple[type[BaseException], ...], what: str = "") -> tuple[str, str]:
    """("taken" | "refused" | "traceback", a line); ``read`` returning a problem is a refusal."""
    try:
        problem = read()
    except expected as exc:
        return "refused", str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__
    except RecursionError as exc:
        return "traceback", f"RecursionError: {exc}"[:300]
    except Exception as exc:  # what the reader does not document is what this counts
        return "traceback", "".join(traceback.format_exception_only(type(exc), exc)).strip()[:300]
    return ("refused", problem) if problem else ("taken", what)


def tally(outcomes: list[tuple[str, str]], seconds: float) -> dict:
    counts = {kind: sum(1 for k, _ in outcomes if k == kind) for kind in ("taken", "refused", "traceback")}
    return {"inputs": len(outcomes), **counts, "tracebacks_first": [line for k, line in outcomes if k == "traceback"][:5],
            "taken_first": [line for k, line in outcomes if k == "taken" and line][:12],
            "taken_by_top_key": dict(sorted(Counter(line.split("/")[0].split(" ")[0] for k, line in outcomes if k == "taken" and line).items())),
            "seconds": round(seconds, 1)}


def fuzz_configs(n: int, rng: random.Random, work: Path) -> dict:
    text = (ROOT / "deploy" / "edge.toml").read_text()
    path = work / "edge.toml"
    outcomes, started = [], time.perf_counter()
    for _ in range(n):
        path.write_bytes(mutate_config(text, rng))
        outcomes.append(attempt(lambda: load_config(path) and None, (ConfigError,)))
    return tally(outcomes, time.perf_counter() - started)


def fuzz_manifests(n: int, rng: random.Random, work: Path, bundle: Path) -> dict:
    target = work / "bundle"
    shutil.copytree(bundle, target)
    manifest = json.loads((bundle / MANIFEST_FILE).read_text())
    outcomes, started = [], time.perf_counter()
    for _ in range(n):
        mutated, what = mutate_document(manifest, rng, keep=("manifest_sha256",))
        mutated["manifest_sha256"] = manifest_checksum(mutated)  # resealed
        (target / MANIFEST_FILE).write_text(json.dumps(mutated))
        outcomes.append(attempt(lambda: load_bundle(target) and None, (BundleError,), what))
    return tally(outcomes, time.perf_counter() - started)


def fuzz_messages(n: int, rng: random.Random) -> dict:
    pose = {"schema": POSE_SCHEMA, "robot": "r1", "source": "s", "seq": 1, "t": 1.0, "x": 0.0, "y": 0.0, "heading": 0.0,
            "course": 0.0, "speed": 0.0, "flags": []}
    status = status_message("r1", Status(
        uptime_s=1.0, mode="cpu", providers=["CPUExecutionProvider"], bundle="b", sample_rate_hz=200.0, windows=1,
        serial={"port": "/dev/ttyUSB0", "connected": True}, decoder={"frames": 1, "lost_bytes": 0}, pipeline={"state_resets": 0},
        cpu_ms_per_window={"process": 1.0}, latency_ms={"model": {"p50": 1.0, "p99": 2.0, "max": 3.0}}, odometry={"rate_hz": 50},
        power={"source": "unavailable"}, memory={"rss_mb": 100.0}, records={"dir": "/var/log"}, open_files={"open": 20, "limit": 1024},
        robot_id={"id": "r1", "also_claimed_by": [], "checks": 1}, load={"shedding": False}), "s")
    claim = {"schema": CLAIM_SCHEMA, "robot": "r1", "source": "s"}
    documents = [pose, status, claim]

    def read(payload: bytes) -> str | None:
        return message_problem(decode_message(payload))

    outcomes, started = [], time.perf_counter()
    for i in range(n):
        if i % 4 == 3:
            depth = rng.choice([10, 64, 65, 1000, 100_000])
            payload = (("[" * depth + "]" * depth) if rng.random() < 0.5 else ('{"a":' * depth + "1" + "}" * depth)).encode()
        else:
            payload = json.dumps(mutate_document(rng.choice(documents), rng)[0]).encode()  # NaN and inf as JSON5 writes them
        outcomes.append(attempt(lambda: read(payload), (ValueError,)))
    return tally(outcomes, time.perf_counter() - started)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="benchmarks.input_fuzz", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--inputs", type=int, default=3000, help="configs and messages")
    parser.add_argument("--manifests", type=int, default=500, help="manifests (each load checksums the bundle's graphs)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bundle", type=Path, default=ROOT / "models" / "default")
    args = parser.parse_args(argv)
    setup_logging()
    logging.getLogger("neurit-edge").setLevel(logging.ERROR)  # the readers' warnings about odd values, thousands of them
    rng = random.Random(args.seed)
    with tempfile.TemporaryDirectory(prefix="neurit-input-fuzz-") as tmp:
        results = {"configs": fuzz_configs(args.inputs, rng, Path(tmp)),
                   "manifests": fuzz_manifests(args.manifests, rng, Path(tmp), args.bundle),
                   "messages": fuzz_messages(args.inputs, rng)}
    for corpus, result in results.items():
        log.info("%s: %s", corpus, json.dumps(result))
    path = write_result("input_fuzz", {"seed": args.seed, "bundle": str(args.bundle), **results,
                                       "tracebacks": sum(r["traceback"] for r in results.values())})
    log.info("wrote %s", path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
