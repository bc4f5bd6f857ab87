"""Learning curves: test-unseen ATE against training CPU-minutes, for every learned system.

    python -m benchmarks.learning_curves --data DIR [--systems ...] [--budget-min 10]
        [--budget NAME=MIN ...] [--rounds 1 2 4 7 10] [--jobs 2] [--cache DIR] [--out DIR]

Each system trains once as the accuracy benchmark trains it (``benchmarks.systems``: its
configuration and flags, one thread, a budget of process CPU-minutes, seed 0), keeping its
weights at each of the run's ten validation rounds (``neurit-train --keep-rounds``). The
weights of the chosen ``--rounds`` are then scored on ``DIR/test-unseen`` by the training's
own validation (``export.evaluate.validate``: the daemon's pipeline, plain integration, ATE
anchored at the start), in the same worker, one core each. Cost is what a board pays: the
best round's bundle (``neurit-export``) stepped on one thread after every training ended.

A curve's last points say whether the budget was enough: one run's weights swing from
round to round, so a curve whose best scored round is not its last has stopped gaining as
far as the run shows. Where the last round is the best by more than the noise of its mean,
a fit of ``a + b t^-c`` over the scored rounds gives the minutes at which the curve comes
within 5 % of its asymptote ``a``: beyond the budget that figure is an extrapolation, and
labelled so.

``--out`` gets ``learning_curves.json`` (every point with its interval), ``learning_curves.md``
and ``learning_curves.png``; trained runs stay in ``--cache``, reused for the same data,
system, budget, seed and code.
"""
from __future__ import annotations

import argparse
import json
import logging
import multiprocessing
import sys
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import replace
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (the backend must be chosen first)
import numpy as np  # noqa: E402
from scipy.optimize import curve_fit  # noqa: E402

from benchmarks.accuracy import (COST_WARMUP, COST_WINDOWS, ROOT, BenchmarkError, cache_key, code_fingerprint,  # noqa: E402
                                 data_fingerprint, real_windows, step_cost, train_logged, training_run)
from benchmarks.plots import GROUP_STYLE, colours  # noqa: E402
from benchmarks.report import RESULTS_DIR, stamp  # noqa: E402
from benchmarks.statistics import mean_interval  # noqa: E402
from benchmarks.systems import System, select  # noqa: E402
from edge.inference.bundle import load_bundle  # noqa: E402
from edge.inference.runtime import VelocityModel  # noqa: E402
from firmware_io.logs import setup_logging  # noqa: E402
from firmware_io.recording import read_split  # noqa: E402

log = logging.getLogger("learning-curves")

SPLIT = "test-unseen"
DEFAULT_ROUNDS = (1, 2, 4, 7, 10)  # of the ten validation rounds a budget has
CONVERGED_WITHIN = 0.05  # of the fitted asymptote


def learned_systems(names: list[str] | None) -> list[System]:
    return [s for s in select(names) if s.learned]


def run_directory(cache: Path, system: System, data_fp: str, code_fp: str, budget_min: float, seed: int) -> Path:
    return cache / f"{system.name}-{cache_key(system, data_fp, code_fp, budget_min, seed)}-rounds"


def finished(run_dir: Path, budget_min: float) -> bool:
    """Whether the run there trained its whole budget. (A budget of a few seconds can end in
    fewer than ten rounds, when one step outlasts several tenths of it.)"""
    try:
        last = json.loads((run_dir / "log.jsonl").read_text().splitlines()[-1])
    except (OSError, IndexError, ValueError):
        return False
    return last["train_seconds"] >= budget_min * 60.0 and (run_dir / "best.pt").is_file()


def train_and_score(system: System, data: Path, directory: Path, budget_min: float, seed: int, rounds: tuple[int, ...]) -> dict:
    """In a worker: the run (unless a finished one is there), then each kept round scored
    on the unseen split; the scores are written beside the run and returned."""
    import torch

    from export.evaluate import validate
    from export.onnx_export import load_checkpoint

    run_dir = directory / "run"
    scores_path = directory / "scores.json"
    if not finished(run_dir, budget_min):
        if run_dir.exists():  # an interrupted earlier attempt
            for path in run_dir.iterdir():
                path.unlink()
        directory.mkdir(parents=True, exist_ok=True)
        run = training_run(system, data, run_dir, budget_min, seed)
        train_logged(replace(run, keep_rounds=True), directory / "train.log")
    torch.set_num_threads(1)
    records = {r["round"]: r for r in map(json.loads, (run_dir / "log.jsonl").read_text().splitlines())}
    done = json.loads(scores_path.read_text()) if scores_path.is_file() else {}
    recordings = read_split(data, SPLIT)
    for number in rounds:
        if str(number) in done or number not in records:
            continue
        model, spec, _ = load_checkpoint(run_dir / f"round-{number:03d}.pt")
        result = validate(model, spec, recordings, torch.device("cpu"))
        record = records[number]
        done[str(number)] = {"round": number, "train_minutes": round(record["train_seconds"] / 60, 3), "epochs": record["epoch"],
                             "val_ate_m": record["val"]["ate_m"],
                             "per_sequence": {r.name: r.metrics["ate_m"] for r in result.sequences}}
        scores_path.write_text(json.dumps(done, indent=2) + "\n")
    return done


def saturating(t: np.ndarray, a: float, b: float, c: float) -> np.ndarray:
    return a + b * np.power(t, -c)


def convergence(points: list[dict], budget_min: float) -> dict:
    """Whether the curve still falls at its end, and if so when a fit says it flattens. One
    run's weights swing from round to round, so a curve whose best round is not its last has
    stopped gaining (as far as this run shows), and no fit is made of one that is not falling."""
    means = [p["ate"]["mean"] for p in points]
    best = int(np.argmin(means))
    if best < len(points) - 1:
        return {"still_falling": False, "minutes": points[best]["train_minutes"],
                "how": f"measured: best at {points[best]['train_minutes']:.0f} min, no later round better"}
    last = points[-1]["ate"]
    noise = last["high"] - last["mean"] if last["high"] is not None else 0.0
    if len(points) < 2 or means[-2] - means[-1] <= noise:
        return {"still_falling": False, "minutes": points[-1]["train_minutes"],
                "how": "measured: the last two scored rounds agree within the noise"}
    t = np.array([p["train_minutes"] for p in points])
    y = np.array(means)
    try:
        (a, b, c), _ = curve_fit(saturating, t, y, p0=(y.min() * 0.8, (y.max() - y.min()) * t.min() ** 0.5 + 1e-3, 0.5),
                                 bounds=([0.0, 0.0, 0.05], [np.inf, np.inf, 4.0]), maxfev=20000)
    except (RuntimeError, ValueError):
        a = 0.0
    if not a > 0.05 * y.min():
        return {"still_falling": True, "minutes": None, "how": "still falling at the end of the budget; no fit of a + b t^-c holds"}
    minutes = float((b / (CONVERGED_WITHIN * a)) ** (1.0 / c))
    label = "measured" if minutes <= budget_min else "extrapolated"
    return {"still_falling": True, "minutes": minutes, "asymptote_m": float(a), "fit": {"a": float(a), "b": float(b), "c": float(c)},
            "how": f"{label}: a + b t^-c fitted over {len(points)} rounds reaches within {100 * CONVERGED_WITHIN:.0f} % of a = {a:.2f} m"}


def plot(path: Path, rows: dict) -> None:
    fig, ax = plt.subplots(figsize=(8.5, 5.5))
    colour = colours(list(rows))
    for name, row in rows.items():
        if not row.get("points"):
            continue
        t = [p["train_minutes"] for p in row["points"]]
        y = [p["ate"]["mean"] for p in row["points"]]
        low = [p["ate"]["mean"] - p["ate"]["low"] for p in row["points"]]
        high = [p["ate"]["high"] - p["ate"]["mean"] for p in row["points"]]
        ax.errorbar(t, y, yerr=[low, high], color=colour[name], capsize=2, marker="o", ms=3,
                    label=f"{row['label']} ({row['step_ms']['p50']:.2f} ms/step)" if "step_ms" in row else row["label"],
                    **GROUP_STYLE[row["group"]])
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("training, CPU-minutes of one core")
    ax.set_ylabel(f"{SPLIT} ATE, m (mean, 95 % interval)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(result: dict) -> str:
    rows = result["systems"]
    rounds = sorted({p["round"] for row in rows.values() for p in row.get("points", [])})
    lines = [f"# Learning curves on `{result['data']}` ({SPLIT}, {result['sequences']} sequences)", "",
             f"{result['command']}  ", f"{result['date']}, {result['machine']['cpu']} ({result['machine']['cores']} cores)", "",
             "ATE in m (mean over sequences, 95 % interval), plain integration, anchored; each system's weights at the "
             "given validation round of one training run (one thread, process CPU time, seed 0); the minutes are its "
             "training CPU-minutes at that round. Step: the best round's bundle on one thread.", "",
             "| system | params | budget min | step ms | " + " | ".join(f"round {r}" for r in rounds) + " | at the end |",
             "|---|---|---|---|" + "---|" * len(rounds) + "---|"]
    for row in rows.values():
        if "error" in row:
            lines.append(f"| {row['label']} | | | {row['error']} |")
            continue
        by_round = {p["round"]: p for p in row["points"]}
        cells = [row["label"], f"{row['parameters']:,}", f"{row['budget_min']:g}", f"{row['step_ms']['p50']:.2f}"]
        for r in rounds:
            p = by_round.get(r)
            cells.append(f"{p['ate']['mean']:.2f} [{p['ate']['low']:.2f}, {p['ate']['high']:.2f}] at {p['train_minutes']:.1f} min"
                         if p else "")
        c = row["convergence"]
        cells.append(("falling: " if c["still_falling"] else "flat: ") + c["how"])
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Figure: [learning_curves.png](learning_curves.png)", ""]
    return "\n".join(lines)


def budget_of(system: System, default: float, overrides: dict[str, float]) -> float:
    return overrides.get(system.name, default)


def parse_budgets(items: list[str]) -> dict[str, float]:
    budgets = {}
    for item in items:
        name, _, minutes = item.partition("=")
        try:
            budgets[name] = float(minutes)
        except ValueError:
            raise BenchmarkError(f"--budget {item!r}: expected NAME=MINUTES") from None
        if not budgets[name] > 0:
            raise BenchmarkError(f"--budget {item!r}: the minutes must be positive")
    return budgets


def run(args: argparse.Namespace) -> dict:
    data = args.data.resolve()
    if not read_split(data, SPLIT):
        raise BenchmarkError(f"{data}/{SPLIT} holds no sequences to score")
    systems = learned_systems(args.systems)
    magnetometer = next(iter(read_split(data, SPLIT).values())).has_magnetometer
    systems = [s for s in systems if magnetometer or not s.needs_magnetometer]
    budgets = parse_budgets(args.budget)
    unknown = set(budgets) - {s.name for s in systems}
    if unknown:
        raise BenchmarkError(f"--budget for system(s) not run: {', '.join(sorted(unknown))}")
    rounds = tuple(sorted(set(args.rounds)))
    if not all(1 <= r <= 10 for r in rounds):
        raise BenchmarkError(f"--rounds {rounds}: a budget has validation rounds 1 to 10")
    data_fp, code_fp = data_fingerprint(data), code_fingerprint()
    directories = {s.name: run_directory(args.cache.resolve(), s, data_fp, code_fp, budget_of(s, args.budget_min, budgets), args.seed)
                   for s in systems}
    # the longest first, so that the two cores finish together
    order = sorted(systems, key=lambda s: -budget_of(s, args.budget_min, budgets))
    scores, errors = {}, {}
    with ProcessPoolExecutor(args.jobs, mp_context=multiprocessing.get_context("spawn"), max_tasks_per_child=1) as pool:
        running = {pool.submit(train_and_score, s, data, directories[s.name], budget_of(s, args.budget_min, budgets), args.seed,
                               rounds): s for s in order}
        while running:
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                system = running.pop(future)
                if (exc := future.exception()) is not None:
                    errors[system.name] = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                    log.error("%s: %s (log: %s)", system.name, errors[system.name], directories[system.name] / "train.log")
                else:
                    scores[system.name] = future.result()
                    log.info("%s: scored rounds %s", system.name, ", ".join(sorted(scores[system.name], key=int)))

    from export.onnx_export import export_bundle  # torch only here, after the workers

    cost_recording = next(iter(read_split(data, SPLIT).values()))
    rows = {}
    for system in systems:
        row = {"label": system.label, "group": system.group, "config": system.config, "train_args": list(system.train_args),
               "budget_min": budget_of(system, args.budget_min, budgets), "run_dir": str(directories[system.name] / "run")}
        if system.name in errors:
            rows[system.name] = row | {"error": errors[system.name]}
            continue
        bundle_dir = directories[system.name] / "bundle"
        if not (bundle_dir / "manifest.json").is_file():
            export_bundle(directories[system.name] / "run" / "best.pt", bundle_dir, data=data, test_metrics=False)
        model = VelocityModel(load_bundle(bundle_dir), threads=1)
        row["parameters"] = model.bundle.manifest["parameters"]
        row["step_ms"] = step_cost(model, real_windows(model, cost_recording, COST_WINDOWS + COST_WARMUP))
        points = [p | {"ate": mean_interval(list(p["per_sequence"].values()))} for p in sorted(scores[system.name].values(), key=lambda p: p["round"])]
        row["points"] = points
        row["convergence"] = convergence(points, row["budget_min"])
        rows[system.name] = row
    args.out.mkdir(parents=True, exist_ok=True)
    plot(args.out / "learning_curves.png", rows)
    result = stamp("learning_curves", f"{Path(sys.executable).name} -m benchmarks.learning_curves") | {
        "data": str(args.data), "split": SPLIT, "sequences": len(read_split(data, SPLIT)), "rounds": list(rounds),
        "clock": "process CPU time, one thread per training", "seed": args.seed, "systems": rows}
    (args.out / "learning_curves.json").write_text(json.dumps(result, indent=2, default=float) + "\n")
    (args.out / "learning_curves.md").write_text(markdown(result))
    log.info("wrote %s", args.out / "learning_curves.md")
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="dataset root with train/, val/ and test-unseen/")
    parser.add_argument("--systems", nargs="+", metavar="NAME", help="learned systems of benchmarks.systems (default: all)")
    parser.add_argument("--budget-min", type=float, default=10.0, help="CPU-minutes of training per system")
    parser.add_argument("--budget", nargs="*", default=[], metavar="NAME=MIN", help="another budget for the named systems")
    parser.add_argument("--rounds", type=int, nargs="+", default=list(DEFAULT_ROUNDS), help="validation rounds (1-10) to score")
    parser.add_argument("--jobs", type=int, default=2, help="systems at a time, one core each")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cache", type=Path, default=ROOT / ".cache" / "neurit-bench", help="trained runs and bundles")
    parser.add_argument("--out", type=Path, default=RESULTS_DIR / "learning_curves", help="results directory")
    args = parser.parse_args(argv)
    setup_logging()
    if args.budget_min <= 0 or args.jobs < 1:
        parser.error("--budget-min must be positive and --jobs at least 1")
    try:
        run(args)
    except (BenchmarkError, ValueError) as exc:
        log.error("%s", exc)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
