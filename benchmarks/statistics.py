"""How far a benchmark's means can be trusted: intervals over sequences and paired comparisons.

One sequence's error is one random walk, so a split's sequences, not its samples, are the
independent draws: every interval here is Student's t over per-sequence values. Two systems
scored on the same sequences are compared pairwise, on their per-sequence differences,
which cancels what makes one sequence harder than another for every system alike.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from scipy import stats

LEVEL = 0.95


def mean_interval(values: Sequence[float], level: float = LEVEL) -> dict:
    """The mean and its two-sided ``level`` t-interval; no bounds from fewer than two values."""
    x = np.asarray(values, dtype=np.float64)
    mean = float(np.mean(x))
    if len(x) < 2:
        return {"mean": mean, "low": None, "high": None, "sequences": int(len(x))}
    half = float(stats.t.ppf(0.5 + level / 2, len(x) - 1) * np.std(x, ddof=1) / np.sqrt(len(x)))
    return {"mean": mean, "low": mean - half, "high": mean + half, "sequences": int(len(x))}


def paired_comparison(candidate: Mapping[str, float], reference: Mapping[str, float], level: float = LEVEL) -> dict:
    """``candidate`` against ``reference`` on the sequences both have (name -> value, lower is
    better): the mean per-sequence difference (candidate - reference) with its interval, the
    same relative to the reference's mean, and whether the interval excludes zero."""
    common = [name for name in candidate if name in reference]
    if not common:
        raise ValueError("the two systems share no sequence")
    difference = mean_interval([candidate[n] - reference[n] for n in common], level)
    scale = float(np.mean([reference[n] for n in common]))
    relative = {k: (v / scale if v is not None and scale else None) for k, v in difference.items() if k != "sequences"}
    decided = difference["low"] is not None and (difference["low"] > 0 or difference["high"] < 0)
    return {"sequences": len(common), "difference": difference, "relative": relative, "excludes_zero": decided,
            "candidate_better": decided and difference["high"] < 0}
