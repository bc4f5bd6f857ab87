"""Learning curves: every kept round's weights scored on test-unseen, end to end on the tiny
dataset, and the convergence verdict drawn from the points."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from benchmarks.learning_curves import BenchmarkError, convergence, parse_budgets
from export.onnx_export import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]


def point(minutes: float, ates: list[float]) -> dict:
    from benchmarks.statistics import mean_interval

    return {"train_minutes": minutes, "per_sequence": {f"s{i}": a for i, a in enumerate(ates)}, "ate": mean_interval(ates)}


def test_a_flat_end_is_converged_and_a_falling_one_is_extrapolated():
    flat = [point(1, [3.0, 3.2, 2.8]), point(2, [2.0, 2.2, 1.8]), point(4, [1.95, 2.2, 1.75])]
    verdict = convergence(flat, budget_min=4)
    assert verdict["still_falling"] is False and verdict["minutes"] == 4 and verdict["how"].startswith("measured")
    t = np.array([1.0, 2.0, 4.0, 7.0, 10.0])
    truth = 1.0 + 4.0 * t ** -0.5  # within 5 % of 1.0 at t = (4 / 0.05)^2 = 6400 min
    falling = [point(m, [y - 0.01, y, y + 0.01]) for m, y in zip(t, truth)]
    verdict = convergence(falling, budget_min=10)
    assert verdict["still_falling"] and verdict["how"].startswith("extrapolated")
    assert verdict["asymptote_m"] == pytest.approx(1.0, rel=0.05) and verdict["minutes"] == pytest.approx(6400, rel=0.2)


def test_budgets_per_system_are_named_minutes():
    assert parse_budgets(["neurit=40", "units=2.5"]) == {"neurit": 40.0, "units": 2.5}
    with pytest.raises(BenchmarkError, match="NAME=MINUTES"):
        parse_budgets(["neurit:40"])
    with pytest.raises(BenchmarkError, match="positive"):
        parse_budgets(["neurit=0"])


@pytest.mark.slow
def test_the_curves_score_each_kept_round_on_test_unseen(tiny_dataset, tmp_path):
    out, cache = tmp_path / "results", tmp_path / "cache"
    command = [sys.executable, "-m", "benchmarks.learning_curves", "--data", str(tiny_dataset), "--systems", "rfnet", "neurit-tiny",
               "--budget-min", "0.05", "--budget", "neurit-tiny=0.06", "--rounds", "1", "5", "10", "--cache", str(cache), "--out", str(out)]
    done = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads((out / "learning_curves.json").read_text())
    assert list(result["systems"]) == ["rfnet", "neurit-tiny"] and result["split"] == "test-unseen"
    for name, budget in (("rfnet", 0.05), ("neurit-tiny", 0.06)):
        row = result["systems"][name]
        assert row["budget_min"] == budget and row["step_ms"]["p50"] > 0
        run_dir = Path(row["run_dir"])
        # a few seconds' budget has up to ten rounds: fewer when one step outlasts several tenths of it
        run_rounds = [json.loads(line)["round"] for line in (run_dir / "log.jsonl").read_text().splitlines()]
        assert run_rounds == list(range(1, len(run_rounds) + 1))
        assert [p["round"] for p in row["points"]] == [r for r in (1, 5, 10) if r in run_rounds]
        minutes = [p["train_minutes"] for p in row["points"]]
        assert minutes == sorted(minutes) and minutes[0] > 0
        for p in row["points"]:
            assert len(p["per_sequence"]) == 2 and p["ate"]["mean"] == pytest.approx(np.mean(list(p["per_sequence"].values())))
        assert sorted(p.name for p in run_dir.glob("round-*.pt")) == [f"round-{r:03d}.pt" for r in run_rounds]
    # a kept round is the weights alone, loadable as a checkpoint, and differs from the next
    rounds = sorted(Path(result["systems"]["rfnet"]["run_dir"]).glob("round-*.pt"))
    first, last = (torch.load(path, weights_only=False) for path in (rounds[0], rounds[-1]))
    assert len(rounds) >= 2 and "optimizer" not in first and first["rounds"] == 1 and last["rounds"] == len(rounds)
    assert any(not torch.equal(first["model"][k], last["model"][k]) for k in first["model"])
    load_checkpoint(Path(result["systems"]["rfnet"]["run_dir"]) / "round-001.pt")
    assert (out / "learning_curves.png").read_bytes()[:4] == b"\x89PNG"
    table = (out / "learning_curves.md").read_text()
    assert "| RF-Net (small) |" in table and "| NeurIT tiny |" in table and "round 10" in table
    # the second run reuses the runs and their scores
    kept = {p: p.stat().st_mtime_ns for name in result["systems"] for p in Path(result["systems"][name]["run_dir"]).iterdir()}
    again = subprocess.run(command, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert again.returncode == 0, again.stderr[-3000:]
    assert {p: p.stat().st_mtime_ns for p in kept} == kept
    assert json.loads((out / "learning_curves.json").read_text())["systems"]["rfnet"]["points"] == result["systems"]["rfnet"]["points"]
