"""The daemon loop's decisions about time, in simulated time: when the bytes it holds are
decoded, and when a status goes out."""
from __future__ import annotations

import math

import numpy as np
import pytest

from edge.service.cadence import DecodeBatch, StatusCadence
from firmware_io.protocol import IMUSOL_FRAME_LEN


def statuses_sent(interval_s: float, windows_s: list[float], until_s: float, held_up: tuple[float, float] = (0.0, 0.0)) -> np.ndarray:
    """The daemon's loop over simulated time: it wakes for a window or when a status is due
    alone, except while ``held_up`` (start, end); the times its statuses went out."""
    cadence = StatusCadence(interval_s, 0.0)
    windows = sorted(windows_s)
    sent, now = [], 0.0
    while now < until_s:
        now = min(now + max(cadence.wait_s(now), 1e-6), windows[0] if windows else math.inf)
        if held_up[0] <= now < held_up[1]:
            now = held_up[1]
        with_window = bool(windows) and windows[0] <= now
        while windows and windows[0] <= now:
            windows.pop(0)
        if cadence.due(now, with_window):
            sent.append(now)
            cadence.sent(now)
    return np.array(sent)


@pytest.mark.parametrize("first_window_s", [0.0, 0.05, 0.13, 0.2])
def test_statuses_keep_their_interval_when_they_ride_with_windows(first_window_s):
    """One status per interval on average, none more than two intervals after the last,
    whether the windows (one a second) fall near a status's time or between two."""
    windows = [first_window_s + k for k in range(30)]
    sent = statuses_sent(0.25, windows, until_s=30.0)
    gaps = np.diff(sent)
    assert len(sent) == pytest.approx(30 / 0.25, abs=2)
    assert gaps.max() <= 2 * 0.25 + 1e-9
    rode = [t for t in sent if np.isclose(t, windows, atol=1e-12).any()]
    assert len(rode) >= 25  # a window within half an interval of a status takes it along


def test_a_loop_held_up_starts_the_cadence_afresh_instead_of_a_burst():
    sent = statuses_sent(0.25, [], until_s=10.0, held_up=(2.0, 5.0))
    after = sent[sent >= 5.0]
    assert after[0] == 5.0 and np.diff(after).min() >= 0.25 - 1e-9  # one at once, then the cadence
    assert len(sent[(sent > 2.0) & (sent < 5.0)]) == 0


def test_bytes_are_decoded_once_they_complete_what_is_wanted_or_after_batch_s():
    batch = DecodeBatch(batch_s=0.5, now_s=0.0)
    assert batch.wait_s(0.0) == math.inf and not batch.due(10.0, samples_wanted=1)  # nothing pending
    batch.add(b"x" * (3 * IMUSOL_FRAME_LEN), arrived_s=0.1)
    assert not batch.due(0.1, samples_wanted=4) and batch.wait_s(0.1) == pytest.approx(0.4)
    assert batch.bytes_wanted(samples_wanted=4) == IMUSOL_FRAME_LEN
    batch.add(b"y" * IMUSOL_FRAME_LEN, arrived_s=0.12)
    assert batch.due(0.12, samples_wanted=4)  # the fourth sample is here: at once
    assert batch.take(0.12) == b"x" * (3 * IMUSOL_FRAME_LEN) + b"y" * IMUSOL_FRAME_LEN and batch.arrived_s == 0.12
    assert not batch.pending and batch.bytes_wanted(samples_wanted=200) == 200 * IMUSOL_FRAME_LEN
    batch.add(b"z" * IMUSOL_FRAME_LEN, arrived_s=0.3)
    assert not batch.due(0.61, samples_wanted=200) and batch.due(0.62, samples_wanted=200)  # batch_s after the last decode
    assert batch.bytes_wanted(samples_wanted=0) == 1
