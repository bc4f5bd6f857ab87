"""``neurit-edge watch`` against hostile and confused peers, over real Zenoh sessions."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time

import pytest
import zenoh

from conftest import Claimant, OutputLines, free_port, wait_for, wait_for_route, wait_matched
from edge.transport.publish import POSE_SCHEMA, RobotIdTaken, encode, zenoh_config


def pose(robot: str, seq: int, source: str) -> dict:
    return {"schema": POSE_SCHEMA, "robot": robot, "source": source, "seq": seq, "t": float(seq), "x": 1.0, "y": 2.0,
            "heading": 0.0, "course": 0.0, "speed": 0.5, "flags": []}


def start_watch(endpoint: str, *extra: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "edge.cli", "watch", "--listen", endpoint, "--no-multicast", "--json", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.e2e
def test_only_the_claiming_sessions_poses_are_shown_and_two_claimants_are_a_conflict():
    """Malformed messages are skipped; poses from a session that holds no claim on the id
    (with an invented source, or none) are hidden and counted, not shown with a warning; a
    second session claiming the id is a conflict, and its poses are shown too."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    watcher = start_watch(endpoint)
    printed = OutputLines(watcher.stdout)
    sessions = [zenoh.open(zenoh_config("peer", [], [endpoint], False)) for _ in range(3)]
    claimants = []
    try:
        hostile, daemon, second = (s.declare_publisher("neurit/r1/pose") for s in sessions)
        claimants.append(Claimant(sessions[1], "r1", "bbbb"))
        for publisher in (hostile, daemon, second):
            wait_matched(publisher)
        for payload in (b"[1,2,3]", b'{"schema":"neurit.pose/2","robot":"r1","seq":1,"x":NaN}', b"\xff\xfe",
                        json.dumps({"schema": POSE_SCHEMA, "robot": "r1", "seq": "one"}).encode(),
                        b"[" * 100000 + b"]" * 100000,  # Python's parser would recurse out of its stack
                        b'{"schema":"neurit.pose/2","pad":"' + b"x" * 300000 + b'"}',  # over the message limit
                        encode(pose("r9", 5, "bbbb")),  # another robot's pose on r1's key
                        b'{"schema":["neurit.pose/2"],"robot":"r1"}'):  # a schema no dict can look up (found by benchmarks/input_fuzz.py)
            hostile.put(payload)
        hostile.put(encode(pose("r1", 1, "aaaa")))
        hostile.put(encode({k: v for k, v in pose("r1", 2, "aaaa").items() if k != "source"}))
        daemon.put(encode(pose("r1", 3, "bbbb")))
        printed.wait_for(lambda lines: len(lines) >= 1, 60, "the claiming session's pose printed")
        claimants.append(Claimant(sessions[2], "r1", "cccc"))
        time.sleep(0.5)  # the claim is known on the watcher's route
        second.put(encode(pose("r1", 7, "cccc")))
        daemon.put(encode(pose("r1", 4, "bbbb")))
        printed.wait_for(lambda lines: len(lines) >= 3, 60, "three poses printed")
        watcher.send_signal(signal.SIGTERM)
        _, err = watcher.communicate(timeout=30)
    finally:
        for claimant in claimants:
            claimant.close()
        for session in sessions:
            session.close()
        watcher.kill()
    assert watcher.returncode == 0, err
    shown = [json.loads(line) for line in printed.join()]
    assert sorted((m["seq"], m["source"]) for m in shown) == [(3, "bbbb"), (4, "bbbb"), (7, "cccc")]
    assert "skipped 8 messages" in err and "hid 2 that no claim attributes, 2 for r1" in err and "Traceback" not in err
    assert "hiding messages for robot r1 from session aaaa, which holds no claim on it (claimed by bbbb" in err
    assert "conflict: robot r1 is claimed by 2 sessions at once (bbbb, cccc)" in err and "1 robot id conflicts" in err


@pytest.mark.e2e
def test_watch_exits_promptly_on_sigterm_and_needs_neither_onnxruntime_nor_the_pipeline():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    watcher = start_watch(endpoint)
    with zenoh.open(zenoh_config("peer", [], [endpoint], False)) as session:
        publisher = session.declare_publisher("neurit/r1/pose")
        claimant = Claimant(session, "r1", "aaaa")
        wait_matched(publisher)
        for seq in range(2000):  # a busy subscription while the signal arrives
            publisher.put(encode(pose("r1", seq, "aaaa")))
        watcher.send_signal(signal.SIGTERM)
        watcher.communicate(timeout=10)  # a watcher deaf to the signal watches on, and this times out
        claimant.close()
        assert watcher.returncode == 0
    probe = ("import sys; from edge.cli import main; main(['watch', '--duration', '0.3', '--no-multicast']); "
             "print(sorted(m for m in ('onnxruntime', 'edge.tracking.pipeline', 'edge.inference.runtime', 'torch') if m in sys.modules))")
    loaded = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=60)
    assert loaded.returncode == 0, loaded.stderr
    assert loaded.stdout.strip() == "[]"


def test_a_second_daemon_under_a_taken_robot_id_is_refused():
    from edge.transport.publish import Publisher, RobotIdTaken

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Publisher("r1", zenoh_config("peer", [endpoint], [], False)):
        with Publisher("r2", zenoh_config("peer", [], [endpoint], False)):
            pass  # another id is free
        try:
            Publisher("r1", zenoh_config("peer", [], [endpoint], False))
        except RobotIdTaken as exc:
            assert "zenoh.robot_id 'r1' is taken" in str(exc)
        else:
            raise AssertionError("a second publisher under r1 was allowed")


@pytest.mark.parametrize("hub_mode", ["router", "peer"])
def test_a_taken_robot_id_is_seen_through_a_router_or_a_peer_both_daemons_connect_to(hub_mode):
    """Neither daemon links to the other: both connect to one hub. The second is refused at
    start all the same (it used to start when the hub was a peer)."""
    from edge.transport.publish import Publisher

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config(hub_mode, [endpoint], [], False)):
        with Publisher("r1", zenoh_config("peer", [], [endpoint], False), id_recheck_s=0):
            with pytest.raises(RobotIdTaken, match="zenoh.robot_id 'r1' is taken"):
                Publisher("r1", zenoh_config("peer", [], [endpoint], False), id_recheck_s=0)


def test_two_daemons_under_one_id_that_missed_each_other_at_start_both_report_it_while_running():
    """The second daemon starts unseen (its start check skipped, as when the first was behind a
    partition then): within a recheck both name the other in their status; once one leaves,
    the other's clears."""
    from edge.transport.publish import Publisher

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Publisher("r1", zenoh_config("peer", [endpoint], [], False), id_recheck_s=0.3) as first:
        with Publisher("r1", zenoh_config("peer", [], [endpoint], False), id_check_s=0, id_recheck_s=0.3) as second:
            wait_for(lambda: first.robot_id_status()["also_claimed_by"] and second.robot_id_status()["also_claimed_by"], 30,
                     "both daemons to see the other's claim")
            assert first.robot_id_status()["also_claimed_by"] == [second.source]
            assert second.robot_id_status() == {"id": "r1", "also_claimed_by": [first.source], "checks": second.id_checks}
        wait_for(lambda: not first.robot_id_status()["also_claimed_by"], 30, "the claim to clear once the second left")


@pytest.mark.parametrize("token", ["neurit/*/alive", "neurit/**", "neurit/r4/alive"])
def test_a_token_alone_claims_no_robot_id(token, caplog):
    """A peer that declares a wildcard token, or the exact one without answering for it as a
    daemon does, cannot keep a daemon from starting."""
    from edge.transport.publish import Publisher

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config("peer", [endpoint], [], False)) as hostile:
        hostile_token = hostile.liveliness().declare_token(token)
        with caplog.at_level("WARNING", logger="edge.transport.publish"):
            with Publisher("r4", zenoh_config("peer", [], [endpoint], False)) as daemon:
                assert daemon.robot_id == "r4"
        hostile_token.undeclare()
    warned = " ".join(r.getMessage() for r in caplog.records)
    if token == "neurit/r4/alive":
        assert "nothing answers for it as a daemon does: not taken as a claim" in warned
    else:
        assert f"ignoring liveliness tokens {token}" in warned


def test_a_claim_for_another_robot_or_from_a_wildcard_queryable_is_no_claim():
    """The token and an answer that is not a claim on this id (another robot's, or junk) let
    the daemon start; the answer must be on the exact key and name this robot."""
    from edge.transport.publish import Publisher, claim_message, encode

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with zenoh.open(zenoh_config("peer", [endpoint], [], False)) as hostile:
        token = hostile.liveliness().declare_token("neurit/r4/alive")
        answers = [encode(claim_message("r5", "someone")), b"[" * 1000 + b"]" * 1000]
        queryable = hostile.declare_queryable("neurit/r4/alive", handler=zenoh.handlers.FifoChannel(16))
        stop = threading.Event()

        def answer() -> None:
            while not stop.is_set():
                if (query := queryable.try_recv()) is None:
                    time.sleep(0.01)
                    continue
                with query:
                    for payload in answers:
                        query.reply("neurit/r4/alive", payload)

        answering = threading.Thread(target=answer, daemon=True)
        answering.start()
        try:
            with Publisher("r4", zenoh_config("peer", [], [endpoint], False)):
                pass
            answers.append(encode(claim_message("r4", "someone")))  # now a claim on r4: refused
            with pytest.raises(RobotIdTaken, match="the daemon of session someone is alive"):
                Publisher("r4", zenoh_config("peer", [], [endpoint], False))
        finally:
            stop.set()
            answering.join()
            queryable.undeclare()
            token.undeclare()


def test_pose_queries_wake_the_loop_and_a_flood_of_them_stays_bounded():
    """Each pose query calls ``on_query`` (the daemon's loop wakes for it); beyond
    MAX_WAITING_QUERIES unanswered ones, further queries are finalised at once, unanswered,
    instead of queueing without bound; the loop's answer drains the rest."""
    from edge.transport.publish import MAX_WAITING_QUERIES, Publisher

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    woken = []
    with Publisher("flood", zenoh_config("peer", [endpoint], [], False), id_check_s=0.1, on_query=lambda: woken.append(1)) as publisher:
        with zenoh.open(zenoh_config("peer", [], [endpoint], False)) as session:
            wait_for_route(session, publisher.session, "neurit/flood/probe")  # the queryable is known to the querier
            for _ in range(MAX_WAITING_QUERIES + 36):
                session.get("neurit/flood/pose", timeout=30.0)
            wait_for(lambda: len(woken) >= MAX_WAITING_QUERIES, 60, "the flood's queries")
            time.sleep(0.5)  # the flood's tail arrives too
            assert len(woken) == MAX_WAITING_QUERIES  # the 36 beyond were dropped, not queued
            started = time.monotonic()
            late = session.get("neurit/flood/pose", timeout=30.0)
            assert list(late) == [] and time.monotonic() - started < 10.0  # finalised, not left to time out
            publisher.answer_queries()
            started = time.monotonic()
            answered = session.get("neurit/flood/pose", timeout=30.0)
            wait_for(lambda: len(woken) == MAX_WAITING_QUERIES + 1, 20, "the query after the flood")
            publisher.answer_queries()
            assert list(answered) == [] and time.monotonic() - started < 10.0  # no pose yet: an empty final reply
            assert len(woken) == MAX_WAITING_QUERIES + 1


def test_a_session_retries_its_connect_endpoints_every_second_unless_its_file_says_otherwise(tmp_path):
    """A watcher started before its daemon connects once the daemon listens, within a
    second, not Zenoh's own four; a config file's own retry stands."""
    from edge.transport.publish import CONNECT_RETRY

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    retry = json.loads(zenoh_config("peer", [], [endpoint], False).get_json("connect/retry"))
    assert retry == CONNECT_RETRY and retry["period_max_ms"] <= 1000
    own = tmp_path / "own.json5"
    own.write_text('{connect: {retry: {period_init_ms: 5000, period_max_ms: 9000, period_increase_factor: 3}}}')
    assert json.loads(zenoh_config("peer", [], [endpoint], False, str(own)).get_json("connect/retry"))["period_max_ms"] == 9000
    assert zenoh_config("peer", [endpoint], [], False).get_json("connect/retry") in ("null", None)  # nothing to connect to


@pytest.mark.e2e
def test_watch_is_a_client_by_default_and_waits_for_the_daemon_it_connects_to():
    """A client watcher started before anything listens at its endpoint waits, then shows the
    claiming session's poses; a client cannot listen, and says so."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    watcher = subprocess.Popen([sys.executable, "-m", "edge.cli", "watch", "--connect", endpoint, "--no-multicast", "--json"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    printed = OutputLines(watcher.stdout)
    try:
        time.sleep(2.0)  # the watcher's first tries find nothing
        assert watcher.poll() is None
        with zenoh.open(zenoh_config("peer", [endpoint], [], False)) as daemon:
            claimant = Claimant(daemon, "r1", "bbbb")
            publisher = daemon.declare_publisher("neurit/r1/pose")
            wait_matched(publisher)
            publisher.put(encode(pose("r1", 1, "bbbb")))
            printed.wait_for(lambda lines: lines, 60, "the pose printed")
            claimant.close()
        watcher.send_signal(signal.SIGTERM)
        _, err = watcher.communicate(timeout=30)
    finally:
        watcher.kill()
    assert watcher.returncode == 0, err
    assert "waiting for a router or daemon to connect to (client mode)" in err
    assert [json.loads(line)["seq"] for line in printed.join()] == [1]
    refused = subprocess.run([sys.executable, "-m", "edge.cli", "watch", "--zenoh-mode", "client", "--listen", endpoint],
                             capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2 and "a Zenoh client cannot listen" in refused.stderr and "Traceback" not in refused.stderr


def test_a_flood_of_invented_robot_ids_is_hidden_beyond_the_ids_a_watcher_asks_about():
    """Each new robot id costs a question and a queue; past MAX_ROBOTS of them, messages for
    yet another id are hidden at once, so a flood of ids cannot grow the watcher without bound."""
    from edge.transport.attribution import MAX_ROBOTS, Attribution

    with zenoh.open(zenoh_config("peer", [], [], False)) as session:
        attribution = Attribution(session)
        for k in range(MAX_ROBOTS + 50):
            assert attribution.offer(pose(f"r{k}", 1, "forger"), time.monotonic()) == []
        assert len(attribution._asked_at) == MAX_ROBOTS  # no question about the last 50
        wait_for(lambda: (attribution.poll(time.monotonic()), sum(attribution.hidden.values()) == MAX_ROBOTS + 50)[1], 30,
                 "the unanswered questions to hide the rest")
