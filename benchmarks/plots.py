"""The accuracy benchmark's figures, from the evaluation results of every system.

- ``pareto.png``: mean ATE against the cost of a step, per test split, with the Pareto
  front: the systems no other system beats on both.
- ``cdf.png``: cumulative distributions of the per-sample position error (the terms of
  ATE) and of the 60 s relative errors (the terms of RTE), pooled over a split's sequences.
- ``error_growth.png``: mean position error against time since the start and against the
  distance travelled.
- ``trajectories-<sequence>.png``: every system's trajectory on a few test sequences.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402

from edge.offline.evaluation import DatasetResult  # noqa: E402
from edge.tracking.metrics import relative_errors_m  # noqa: E402

GROUP_STYLE = {"reference": dict(ls=(0, (1, 3)), lw=1.0), "baseline": dict(ls="--", lw=1.0), "neurit": dict(ls="-", lw=2.0), "ablation": dict(ls=":", lw=1.2),
               "bundle": dict(ls="-.", lw=1.5)}
TIME_BIN_S, DISTANCE_BIN_M = 15.0, 10.0
TRAJECTORY_SEQUENCES = 3


def colours(names: list[str]) -> dict[str, tuple]:
    cmap = plt.get_cmap("tab20")
    return {name: cmap(i % 20) for i, name in enumerate(names)}


def pareto_front(cost: np.ndarray, error: np.ndarray) -> np.ndarray:
    """Indices of the points no other point beats on both cost and error, cheapest first."""
    order = np.lexsort((error, cost))
    front, best = [], np.inf
    for i in order:
        if error[i] < best:
            front.append(i)
            best = error[i]
    return np.array(front, dtype=int)


def plot_pareto(path: Path, rows: dict, splits: list[str]) -> Path:
    fig, axes = plt.subplots(1, len(splits), figsize=(6.5 * len(splits), 5.5), squeeze=False)
    names = [n for n, r in rows.items() if "splits" in r and "step_ms" in r]  # the references run nowhere: no cost
    colour = colours(list(rows))
    for ax, split in zip(axes[0], splits):
        cost = np.array([max(rows[n]["step_ms"]["p50"], 1e-3) for n in names])
        error = np.array([rows[n]["splits"][split]["mean"]["ate_m"] for n in names])
        for name, x, y in zip(names, cost, error):
            ax.scatter(x, y, color=colour[name], s=40, zorder=3)
            ax.annotate(rows[name]["label"], (x, y), textcoords="offset points", xytext=(4, 3), fontsize=7)
        front = pareto_front(cost, error)
        ax.step(cost[front], error[front], where="post", color="grey", lw=1.0, zorder=2, label="Pareto front")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("step per 1 s window on one CPU thread (ms, log)")
        ax.set_ylabel("mean ATE (m, log)")
        ax.set_title(split)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def pooled_errors(result: DatasetResult) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample position errors and 60 s relative errors over every sequence."""
    ate = np.concatenate([np.linalg.norm(r.estimate.pos_m - r.groundtruth.pos_m, axis=1) for r in result.sequences])
    rte = np.concatenate([relative_errors_m(r.estimate.t_s, r.estimate.pos_m, r.groundtruth.pos_m) for r in result.sequences])
    return ate, rte


def plot_cdfs(path: Path, rows: dict, evaluations: dict[str, dict[str, DatasetResult]], splits: list[str]) -> Path:
    fig, axes = plt.subplots(2, len(splits), figsize=(6.5 * len(splits), 9), squeeze=False)
    colour = colours(list(rows))
    for col, split in enumerate(splits):
        for name, results in evaluations.items():
            ate, rte = pooled_errors(results[split])
            for row, errors in enumerate((ate, rte)):
                values = np.sort(errors)
                axes[row, col].plot(values, np.linspace(0, 1, len(values)), color=colour[name], label=rows[name]["label"],
                                    **GROUP_STYLE[rows[name]["group"]])
        for row, what in enumerate(("position error (m), the terms of ATE", "60 s relative error (m), the terms of RTE")):
            ax = axes[row, col]
            ax.set_xscale("log")
            ax.set_xlabel(what)
            ax.set_ylabel("fraction of samples")
            ax.set_title(split)
            ax.grid(True, alpha=0.3)
    axes[0, -1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def binned_mean(x: np.ndarray, y: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray]:
    bins = np.floor(x / width).astype(int)
    counts = np.bincount(bins)
    sums = np.bincount(bins, weights=y)
    keep = counts > 0
    return (np.arange(len(counts))[keep] + 0.5) * width, sums[keep] / counts[keep]


def plot_error_growth(path: Path, rows: dict, evaluations: dict[str, dict[str, DatasetResult]], splits: list[str]) -> Path:
    fig, axes = plt.subplots(len(splits), 2, figsize=(13, 4.8 * len(splits)), squeeze=False)
    colour = colours(list(rows))
    for r, split in enumerate(splits):
        for name, results in evaluations.items():
            t, d, e = [], [], []
            for seq in results[split].sequences:
                gt = seq.groundtruth.pos_m
                t.append(seq.estimate.t_s - seq.estimate.t_s[0])
                d.append(np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(gt, axis=0), axis=1))]))
                e.append(np.linalg.norm(seq.estimate.pos_m - gt, axis=1))
            style = dict(color=colour[name], label=rows[name]["label"], **GROUP_STYLE[rows[name]["group"]])
            axes[r, 0].plot(*binned_mean(np.concatenate(t), np.concatenate(e), TIME_BIN_S), **style)
            axes[r, 1].plot(*binned_mean(np.concatenate(d), np.concatenate(e), DISTANCE_BIN_M), **style)
        for c, what in enumerate(("time since the start (s)", "distance travelled (m)")):
            axes[r, c].set_xlabel(what)
            axes[r, c].set_ylabel("mean position error (m)")
            axes[r, c].set_yscale("log")
            axes[r, c].set_title(split)
            axes[r, c].grid(True, alpha=0.3)
    axes[0, 1].legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_trajectories(path: Path, sequence: str, split: str, rows: dict, evaluations: dict[str, dict[str, DatasetResult]]) -> Path:
    names = list(evaluations)
    cols = min(5, len(names))
    grid_rows = -(-len(names) // cols)
    fig, axes = plt.subplots(grid_rows, cols, figsize=(3.4 * cols, 3.4 * grid_rows), squeeze=False)
    for ax, name in zip(axes.flat, names):
        result = next(r for r in evaluations[name][split].sequences if r.name == sequence)
        gt, est = result.groundtruth.pos_m, result.estimate.pos_m
        ax.plot(gt[:, 0], gt[:, 1], color="black", lw=1.0)
        ax.plot(est[:, 0], est[:, 1], color="tab:red", lw=0.9)
        ax.set_title(f"{rows[name]['label']}\nATE {result.metrics['ate_m']:.2f} m", fontsize=8)
        ax.set_aspect("equal")
        span = np.ptp(gt, axis=0).max() * 0.75 + 1.0
        centre = gt.mean(axis=0)
        ax.set_xlim(centre[0] - span, centre[0] + span)  # outliers leave the frame instead of shrinking the truth to a dot
        ax.set_ylim(centre[1] - span, centre[1] + span)
        ax.tick_params(labelsize=6)
    for ax in list(axes.flat)[len(names):]:
        ax.axis("off")
    fig.suptitle(f"{split}/{sequence}: ground truth (black) and estimate (red)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_all(out: Path, rows: dict, evaluations: dict[str, dict[str, DatasetResult]], tests: dict) -> list[Path]:
    splits = list(tests)
    paths = [plot_pareto(out / "pareto.png", rows, splits), plot_cdfs(out / "cdf.png", rows, evaluations, splits),
             plot_error_growth(out / "error_growth.png", rows, evaluations, splits)]
    chosen, seen_prefixes = [], set()
    for split in splits:  # one sequence per building, a few in all
        for sequence in tests[split]:
            prefix = sequence.split("-")[0]
            if prefix not in seen_prefixes and len(chosen) < TRAJECTORY_SEQUENCES:
                chosen.append((split, sequence))
                seen_prefixes.add(prefix)
    for split, sequence in chosen:
        paths.append(plot_trajectories(out / f"trajectories-{sequence}.png", sequence, split, rows, evaluations))
    return paths


def plot_orientation_per_unit(path: Path, rows: list[dict], trajectories: str, units: tuple[str, ...]) -> Path:
    """``benchmarks.real_orientation``'s rows: per unit, the tilt p99 and the heading drift of
    every trajectory, as it comes and calibrated."""
    fig, axes = plt.subplots(2, len(units), figsize=(3.6 * len(units), 6.0), sharey="row", squeeze=False)
    by_key = {(r["trajectory"], r["unit"], r["calibrated"]): r for r in rows}
    for col, unit in enumerate(units):
        present = [t for t in trajectories if (t, unit, False) in by_key]
        x = np.arange(len(present))
        for offset, calibrated, label in ((-0.2, False, "as it comes"), (0.2, True, "calibrated on b-g")):
            chosen = [by_key[(t, unit, calibrated)] for t in present]
            axes[0, col].bar(x + offset, [r["tilt_deg"]["p99"] for r in chosen], width=0.4, label=label)
            axes[1, col].bar(x + offset, [r["heading"]["drift_deg_per_min"] for r in chosen], width=0.4, label=label)
        for row in (0, 1):
            axes[row, col].set_xticks(x, list(present))
            axes[row, col].grid(True, axis="y", alpha=0.3)
        axes[0, col].axhline(3.0, color="grey", lw=0.8, ls="--")
        axes[1, col].axhline(3.0, color="grey", lw=0.8, ls="--")
        axes[1, col].axhline(-3.0, color="grey", lw=0.8, ls="--")
        axes[0, col].set_title(f"unit {unit}")
    axes[0, 0].set_ylabel("tilt error p99 (deg)")
    axes[1, 0].set_ylabel("heading drift (deg/min)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Orientation on MoRPINet: tilt and heading drift per unit (dashed: the goals, 3 deg and 3 deg/min)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
