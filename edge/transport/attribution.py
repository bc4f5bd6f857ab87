"""Which received messages a subscriber may take as its robot's: those from the session that
claims the robot id.

Every daemon claims its id with the liveliness token ``neurit/<id>/alive`` and answers a
query there with ``neurit.claim/1`` naming its session (``edge.transport.publish``), and
every message it sends names that session in ``source``. A subscriber asks who claims an id
when it first hears of it, and again (at most every ``recheck_s``) when a message names a
session it does not know (a daemon restarted); until the answer comes, such messages wait
(``MAX_WAITING`` of them per robot; beyond, they are hidden).
A message whose session holds no claim on its robot id is hidden and counted, never shown
with a warning: forged poses without ``source``, with an invented one, or from a session
that only publishes. Two sessions claiming one id at once are a conflict, reported; both are
shown, since either may be the robot.

Without access control a forger can still answer claims and copy a daemon's session id (the
payload is all a subscriber sees); ``deploy/zenoh/fleet.json5`` stops it putting or
answering under another robot's keys at all, at the first node it reaches.
"""
from __future__ import annotations

import logging
import queue
from collections import Counter

import zenoh

from edge.transport.publish import claim_source, key

log = logging.getLogger("neurit-edge")

CLAIM_QUERY_S = 2.0
RECHECK_S = 2.0
MAX_WAITING = 256  # messages per robot held for a claim's answer; beyond, hidden
MAX_ROBOTS = 256  # robot ids asked about; messages for more (a flood of invented ids) are hidden


class Attribution:
    """Messages in, the ones to show out. Only the caller's thread touches the session:
    Zenoh's threads just queue the claims' answers."""

    def __init__(self, session: zenoh.Session, recheck_s: float = RECHECK_S) -> None:
        self.session = session
        self.recheck_s = recheck_s
        self.claimants: dict[str, set[str]] = {}
        self.hidden: Counter[str] = Counter()
        self.conflicts = 0
        self._asked_at: dict[str, float] = {}
        self._asking: dict[str, set[str]] = {}  # robot -> claimants answered so far
        self._waiting: dict[str, list[tuple[float, dict]]] = {}  # robot -> (arrived, message)
        self._answers: queue.SimpleQueue[tuple[str, str | None]] = queue.SimpleQueue()  # (robot, source); None: done
        self._warned: set[tuple[str, str]] = set()

    def offer(self, message: dict, now_s: float) -> list[tuple[float, dict]]:
        """The messages to show now, each with when it arrived: ``message`` (arrived
        ``now_s``) if its session claims its robot, and any held ones the claims answered
        since. A message from a session not known to claim the robot waits for the next
        question (asked at once, or ``recheck_s`` after the last)."""
        shown = self.poll(now_s)
        robot, source = message["robot"], message.get("source")
        if isinstance(source, str) and source in self.claimants.get(robot, ()):
            return shown + [(now_s, message)]
        if robot not in self._asked_at and len(self._asked_at) >= MAX_ROBOTS:
            self._hide(message)
            return shown
        waiting = self._waiting.setdefault(robot, [])
        if len(waiting) < MAX_WAITING:
            waiting.append((now_s, message))
            return shown + self.poll(now_s)
        self._hide(message)
        return shown

    def poll(self, now_s: float) -> list[tuple[float, dict]]:
        """The held messages that answered claims now attribute, with when each arrived; asks
        again where messages wait and the last question is ``recheck_s`` old."""
        for robot, waiting in self._waiting.items():
            if waiting and robot not in self._asking and now_s - self._asked_at.get(robot, -1e9) >= self.recheck_s:
                self._ask(robot, now_s)
        shown: list[tuple[float, dict]] = []
        while not self._answers.empty():
            robot, source = self._answers.get_nowait()
            if source is not None:
                self._asking[robot].add(source)
                continue
            self._settle(robot, self._asking.pop(robot))
            later = []  # came after the question: the next one decides
            for arrived, message in self._waiting.pop(robot, []):
                if message.get("source") in self.claimants[robot]:
                    shown.append((arrived, message))
                elif arrived > self._asked_at[robot]:
                    later.append((arrived, message))
                else:
                    self._hide(message)
            if later:
                self._waiting[robot] = later
        return shown

    def _ask(self, robot: str, now_s: float) -> None:
        self._asked_at[robot] = now_s
        self._asking[robot] = set()
        alive = key(robot, "alive")

        def answered(reply: zenoh.Reply) -> None:  # on a Zenoh thread: queue only
            if reply.ok is not None and str(reply.ok.key_expr) == alive:
                if (source := claim_source(reply.ok.payload.to_bytes(), robot)) is not None:
                    self._answers.put((robot, source))

        # Every claimant's answer, not Zenoh's default of the latest per key: all come on one key.
        self.session.get(alive, zenoh.handlers.Callback(answered, lambda: self._answers.put((robot, None))),
                         consolidation=zenoh.ConsolidationMode.NONE, timeout=CLAIM_QUERY_S)

    def _settle(self, robot: str, claimants: set[str]) -> None:
        before = self.claimants.get(robot, set())
        self.claimants[robot] = claimants
        if len(claimants) > 1 and claimants != before:
            self.conflicts += 1
            log.warning("conflict: robot %s is claimed by %d sessions at once (%s): two daemons share the id, "
                        "or someone else answers for it", robot, len(claimants), ", ".join(sorted(claimants)))
        elif not claimants and (robot, "") not in self._warned and len(self._warned) < 100:
            self._warned.add((robot, ""))
            log.warning("no daemon claims robot id %s: its messages are hidden", robot)

    def _hide(self, message: dict) -> None:
        robot, source = message["robot"], str(message.get("source"))
        self.hidden[robot] += 1
        if (robot, source) not in self._warned and len(self._warned) < 100:
            self._warned.add((robot, source))
            claimed = ", ".join(sorted(self.claimants.get(robot, ()))) or "nobody"
            log.warning("hiding messages for robot %s from session %s, which holds no claim on it (claimed by %s)",
                        robot, source[:64], claimed)
