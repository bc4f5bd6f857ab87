"""The Zenoh messages declared once (``edge.transport.publish.FIELDS``): the builders fill
exactly the declared fields, the check refuses what differs, the docs' examples conform."""
from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np

from edge.tracking.highrate import HighRatePose, OdometryState
from edge.tracking.pipeline import WindowResult
from edge.transport.publish import (CLAIM_SCHEMA, FIELDS, ODOM_SCHEMA, POSE_SCHEMA, STATUS_SCHEMA, TRACK_SCHEMA, Status, message_problem,
                                    claim_message, odom_message, pose_message, status_message, track_message)

ROOT = Path(__file__).resolve().parents[1]


def window() -> WindowResult:
    n = 4
    return WindowResult(seq=3, t_s=np.arange(n) * 0.005, vel_mps=np.ones((n, 2), np.float32), pos_m=np.zeros((n, 2)),
                        heading_rad=np.zeros(n), course_rad=np.zeros(n), gyro_body_radps=np.zeros((n, 3)),
                        extent=np.zeros((n, 3)), flags=("gap_filled",), last_arrival_s=0.0, preprocess_ms=0.0, model_ms=0.0)


def status() -> Status:
    section = {"p50": 1.0}
    return Status(uptime_s=3.5, mode="cpu", providers=["CPUExecutionProvider"], bundle="models/default", sample_rate_hz=200.0,
                  windows=3, serial=section, decoder=section, pipeline=section, cpu_ms_per_window=section, latency_ms=section,
                  odometry=section, power={"source": "unavailable"}, memory=section, records=section)


def test_the_builders_fill_exactly_the_declared_fields():
    pose = HighRatePose(1.0, 0.0, OdometryState(0.1, 0.2, 0.3, (0.5, 0.0), (0.0, 0.0, 0.01), (1.0, 0.5, 0.0)), 0.002)
    built = {POSE_SCHEMA: pose_message("r1", window()), TRACK_SCHEMA: track_message("r1", window()),
             ODOM_SCHEMA: odom_message("r1", pose), STATUS_SCHEMA: status_message("r1", status()),
             CLAIM_SCHEMA: claim_message("r1", "zid")}
    for schema, message in built.items():
        assert message["schema"] == schema
        assert set(message) - {"schema"} == set(FIELDS[schema]), schema
        assert message_problem(json.loads(json.dumps(message))) is None
        for name in FIELDS[schema]:
            broken = {k: v for k, v in message.items() if k != name}
            assert message_problem(broken) == f"{schema}: field {name!r} missing or malformed"
    assert set(pose_message("r1", window(), source="replay")) - {"schema", "source"} == set(FIELDS[POSE_SCHEMA])


def test_a_status_reads_back_as_it_was_built_and_its_optional_sections_only_when_set():
    sent = status()
    received = json.loads(json.dumps(status_message("r1", sent, source="zid")))
    assert "mcap" not in received and Status.from_message(received) == sent
    with_mcap = dataclasses.replace(sent, mcap={"files": [], "messages": 0, "failed": None})
    received = status_message("r1", with_mcap)
    assert received["mcap"]["messages"] == 0 and message_problem(received) is None
    with_files = status_message("r1", dataclasses.replace(sent, open_files={"open": 30, "limit": 256}))
    assert with_files["open_files"] == {"open": 30, "limit": 256} and message_problem(with_files) is None
    assert message_problem(status_message("r1", dataclasses.replace(sent, providers="CPU"))) == \
        f"{STATUS_SCHEMA}: field 'providers' missing or malformed"


def test_the_docs_examples_are_messages_of_the_declared_fields():
    page = (ROOT / "docs" / "daemon.md").read_text()
    examples = {m.group(1): json.loads(m.group(2)) for m in re.finditer(r"^(neurit\.\w+/\d+)\s+(\{.*\})$", page, re.M)}
    assert set(examples) == {POSE_SCHEMA, TRACK_SCHEMA, ODOM_SCHEMA}
    for schema, message in examples.items():
        assert message["schema"] == schema and set(message) - {"schema"} == set(FIELDS[schema]), schema
        assert message_problem(message) is None, schema
