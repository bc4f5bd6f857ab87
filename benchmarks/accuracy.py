"""``neurit-bench accuracy``: NeurIT against the paper's baselines on one dataset, in one run.

    neurit-bench accuracy --data DIR --out RESULTS_DIR [--systems ...] [--budget-min N]
                          [--jobs 2] [--bundles B ...] [--cache DIR] [--seed S]

Every learned system (``benchmarks.systems``) trains on ``DIR/train`` with ``DIR/val`` for
model selection, for the same budget: N minutes of one core's CPU time (``neurit-train
--budget-min N --threads 1``; ``--jobs`` trainings share the machine, one core each). It is
exported through the one bundle path (``neurit-export``, numerically verified), so what is
scored is what a board would run. A checkpoint made from the same data, configuration,
budget, seed and code is reused from the cache instead of trained again. The classical
systems need no training. ``--bundles`` adds existing bundles (the shipped model, say)
as extra rows, trained however their manifests say.

Every system is then scored on ``test-seen`` and ``test-unseen`` through the daemon's
pipeline and ``edge.offline.evaluation`` (ATE, RTE over 60 s, PDE, AYE; ground truth anchored at
the start, no alignment), and its cost per window measured on this CPU: the step of its
onnxruntime session with the daemon's options on one thread (or of its numpy filter),
over real windows, after everything else has finished. Two reference rows split the error
of dead reckoning in two: the ground truth's speed along the recording's heading (what the
orientation alone costs) and NeurIT's speed along the true course (what its speed costs);
a third keeps NeurIT's speed along the heading (``pipeline.direction = "heading"``, the
non-holonomic constraint of a wheeled robot). Every NeurIT system and added bundle is also
scored with the fused filter (``pipeline.direction = "fused"``, ``edge.tracking.fusion``), a row
beside its plain integration that counts as a NeurIT system. ``RESULTS_DIR`` gets
``accuracy.json`` (everything, per sequence), ``accuracy.md`` (the tables) and the
figures (``benchmarks.plots``).
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import multiprocessing
import shutil
import sys
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from tqdm import tqdm

from benchmarks import plots
from benchmarks.report import stamp
from benchmarks.statistics import mean_interval, paired_comparison
from benchmarks.systems import SYSTEMS, System, select
from edge.inference.bundle import load_bundle
from edge.offline.evaluation import DatasetResult, evaluate_dataset, evaluate_trajectory, mean_metrics
from edge.tracking.features import sample_features
from edge.tracking.pipeline import StepModel
from edge.inference.runtime import VelocityModel
from edge.tracking.trajectory import Trajectory, along_heading, integrate_velocity
from edge.tracking.windowing import window_starts
from firmware_io.recording import read_split, wire_samples
from firmware_io.logs import FORMAT
from firmware_io.rotations import rotate_planar

if TYPE_CHECKING:  # torch is imported only where something trains
    from export.train import TrainingRun

log = logging.getLogger("neurit-bench")

ROOT = Path(__file__).resolve().parents[1]
CODE_PACKAGES = ("firmware_io", "edge", "export")
TEST_SPLITS = ("test-seen", "test-unseen")
TABLE_METRICS = ("ate_m", "rte_m", "pde", "aye")
COST_WINDOWS, COST_WARMUP = 100, 10
# Every system's heading is the recording's, and the networks are trained equivariant to a
# turn about the vertical (the augmentation), so none can see, let alone undo, an error in
# it: the true speed along that heading is the error left with a perfect speed.
PERFECT_SPEED = "true-speed-imported-heading"
# The paper's Table "Evaluation on NeurIT Dataset" (its robot data; per-axis ATE and RTE, m).
PAPER_TABLE = {
    "source": "NeurIT paper, Table 'Evaluation on NeurIT Dataset' (real robot data; its ATE/RTE follow the per-axis convention)",
    "test-seen": {"ate_m": {"NDI": 7.926, "EKF": 7.651, "RoNIN": 3.590, "IONet": 3.262, "LLIO": 3.061, "UniTS": 2.712,
                            "RF-Net": 5.353, "NeurIT w/o magn": 1.539, "NeurIT": 1.010}},
    "test-unseen": {"ate_m": {"NDI": 9.238, "EKF": 8.958, "RoNIN": 4.260, "IONet": 3.446, "LLIO": 3.167, "UniTS": 2.904,
                              "RF-Net": 4.125, "NeurIT w/o magn": 1.755, "NeurIT": 1.140}},
}


class BenchmarkError(RuntimeError):
    pass


# -- what a cached checkpoint must match -------------------------------------------------


def files_digest(root: Path, paths: list[Path], digest) -> None:
    """Every file's path (relative to ``root``) and bytes, in a fixed order."""
    for path in sorted(paths):
        digest.update(str(path.relative_to(root)).encode())
        with open(path, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                digest.update(block)


def data_fingerprint(data: Path) -> str:
    """sha256 of the training and validation recordings (every file of every sequence)."""
    digest = hashlib.sha256()
    files_digest(data, [p for split in ("train", "val") for p in (data / split).rglob("*") if p.is_file()], digest)
    return digest.hexdigest()


def code_fingerprint() -> str:
    """sha256 of the code a checkpoint comes from: features, evaluation, training, export."""
    import torch

    digest = hashlib.sha256(torch.__version__.encode())
    files_digest(ROOT, [p for pkg in CODE_PACKAGES for p in (ROOT / pkg).rglob("*.py")], digest)
    return digest.hexdigest()


def cache_key(system: System, data_fp: str, code_fp: str, budget_min: float, seed: int) -> str:
    spec = json.dumps({"config": system.config, "args": system.train_args, "budget_min": budget_min, "seed": seed,
                       "threads": 1, "data": data_fp, "code": code_fp}, sort_keys=True)
    return hashlib.sha256(spec.encode()).hexdigest()[:16]


# -- training ------------------------------------------------------------------------------


@dataclass
class TrainedSystem:
    system: System
    directory: Path
    cached: bool = False
    error: str | None = None

    @property
    def run_dir(self) -> Path:
        return self.directory / "run"

    @property
    def bundle_dir(self) -> Path:
        return self.directory / "bundle"

    def training_summary(self) -> dict:
        records = [json.loads(line) for line in (self.run_dir / "log.jsonl").read_text().splitlines()]
        best = min(records, key=lambda r: r["val"]["ate_m"])
        last = records[-1]
        return {"cached": self.cached, "rounds": len(records), "steps": last["steps"], "epochs": last["epoch"],
                "train_minutes": round(last["train_seconds"] / 60, 2), "best_round": best["round"],
                "best_val": {k: best["val"][k] for k in TABLE_METRICS}, "run_dir": str(self.run_dir)}


def training_run(system: System, data: Path, run_dir: Path, budget_min: float, seed: int) -> TrainingRun:
    """The system's run as ``neurit-train`` with its flags would make it, on one thread."""
    from export.train import TrainingRun, build_parser  # torch is imported only where something trains

    argv = ["--data", str(data), "--config", system.config, "--out", str(run_dir), "--budget-min", str(budget_min),
            "--seed", str(seed), "--threads", "1", *system.train_args]
    return TrainingRun.from_args(build_parser().parse_args(argv))


def train_logged(run: TrainingRun, log_path: Path) -> None:
    """A training run in a worker process, its log in ``log_path``."""
    from export.train import train

    handler = logging.FileHandler(log_path)
    handler.setFormatter(logging.Formatter(FORMAT))
    logging.basicConfig(level=logging.INFO, handlers=[handler], force=True)
    train(run)


def export_trained(trained: TrainedSystem, data: Path) -> None:
    from export.onnx_export import export_bundle  # torch is imported only when something is exported

    export_bundle(trained.run_dir / "best.pt", trained.bundle_dir, data=data, test_metrics=False)


def progress_seconds(run_dir: Path) -> float:
    try:
        return float(json.loads((run_dir / "progress.json").read_text())["train_seconds"])
    except (OSError, ValueError, KeyError):
        return 0.0


def train_systems(systems: list[System], data: Path, cache: Path, budget_min: float, seed: int, jobs: int) -> dict[str, TrainedSystem]:
    """Train (or find in the cache) every learned system, ``jobs`` at a time, then export each."""
    data_fp, code_fp = data_fingerprint(data), code_fingerprint()
    trained = {}
    for system in systems:
        directory = cache / f"{system.name}-{cache_key(system, data_fp, code_fp, budget_min, seed)}"
        trained[system.name] = TrainedSystem(system, directory, cached=(directory / "bundle" / "manifest.json").is_file())
    pending = [t for t in trained.values() if not t.cached]
    for t in trained.values():
        if t.cached:
            log.info("%s: reusing %s (same data, configuration, budget, seed and code)", t.system.name, t.directory)
    if not pending:
        return trained
    log.info("training %d systems for %g CPU-minutes each, %d at a time", len(pending), budget_min, jobs)
    for job in pending:
        if job.directory.exists():  # an interrupted earlier attempt
            shutil.rmtree(job.directory)
        job.directory.mkdir(parents=True, exist_ok=True)
    # A fresh process per run (spawned: torch's threads never fork), one thread each, ``jobs`` at a time.
    with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn"), max_tasks_per_child=1) as pool, \
            tqdm(total=round(len(pending) * budget_min * 60), desc="training", unit="s", file=sys.stderr) as bar:
        running = {pool.submit(train_logged, training_run(job.system, data, job.run_dir, budget_min, seed),
                               job.directory / "train.log"): job for job in pending}
        while running:
            done, _ = wait(running, timeout=2.0, return_when=FIRST_COMPLETED)
            done_seconds = sum(min(budget_min * 60, progress_seconds(t.run_dir)) for t in pending if t.run_dir.exists())
            bar.update(round(done_seconds) - bar.n)
            for future in done:
                job = running.pop(future)
                if (exc := future.exception()) is not None:
                    job.error = f"training failed: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}"
                    log.error("%s: %s (log: %s)", job.system.name, job.error, job.directory / "train.log")
                    continue
                try:
                    export_trained(job, data)
                except Exception as exc:  # an export failure is reported in the table, not fatal to the benchmark
                    job.error = f"export failed: {exc}"
                    log.error("%s: %s", job.system.name, job.error)
    return trained


# -- scoring -------------------------------------------------------------------------------


def step_cost(model: StepModel, windows: np.ndarray, warmup: int = COST_WARMUP) -> dict:
    """Wall and CPU time of ``model.step`` per window, the state carried, after a warm-up."""
    model.reset()
    for window in windows[:warmup]:
        model.step(window)
    times = []
    cpu_started = time.process_time()
    for window in windows[warmup:]:
        started = time.perf_counter()
        model.step(window)
        times.append(time.perf_counter() - started)
    cpu_ms = (time.process_time() - cpu_started) * 1000.0 / len(times)
    ms = np.asarray(times) * 1000.0
    return {"p50": round(float(np.percentile(ms, 50)), 3), "p99": round(float(np.percentile(ms, 99)), 3),
            "cpu_ms": round(cpu_ms, 3), "windows": len(times)}


def real_windows(model: StepModel, recording, count: int) -> np.ndarray:
    """``count`` consecutive feature windows of a recording, as the model reads them."""
    features, _ = sample_features(wire_samples(recording), model.features)
    starts = window_starts(len(features), model.features.window)[:count]
    return np.stack([features[s : s + model.features.window] for s in starts])


# -- references that split the error into heading and speed ----------------------------------
# "True speed along the imported heading" is what a perfect speed gives with the recording's
# orientation (the error the heading alone causes); "<model> speed along the true course" is
# what the model's speed gives with a perfect direction (the speed's share). Both take half
# their motion from the ground truth; "<model> speed along the imported heading" takes none
# and is what ``pipeline.direction = "heading"`` runs.


def moving_at(estimate: Trajectory, vel_mps: np.ndarray) -> Trajectory:
    """A trajectory at ``estimate``'s times and heading that moves at ``vel_mps`` from where it starts."""
    return Trajectory(estimate.t_s, integrate_velocity(estimate.t_s, vel_mps, estimate.pos_m[0]), vel_mps, estimate.heading_rad)


def true_speed_along(truth: Trajectory, heading_rad: np.ndarray) -> np.ndarray:
    """The ground truth's speed along ``heading_rad`` (N, 2), signed forwards or back by the
    ground truth's own heading: never by the heading under test, which would tell a heading
    that has drifted past 90 deg which way the robot went."""
    return rotate_planar(along_heading(truth.vel_mps, truth.heading_rad), heading_rad - truth.heading_rad)


def reference_evaluations(evaluations: dict[str, dict[str, DatasetResult]], tests: dict, speed_of: str | None,
                          rows: dict) -> dict[str, dict[str, DatasetResult]]:
    """The references per split, scored like the systems; ``speed_of``: the system whose speed is used.
    Its speed along the imported heading needs no ground truth: the non-holonomic constraint
    a wheeled robot could apply to the network's output (a row to show whether it would)."""
    carrier = next(iter(evaluations.values()))  # every system's heading is the recording's: the tracker takes it from there
    references = {PERFECT_SPEED: {
        split: {r.name: moving_at(r.estimate, true_speed_along(r.groundtruth, r.estimate.heading_rad)) for r in result.sequences}
        for split, result in carrier.items()}}
    rows[PERFECT_SPEED] = {"label": "true speed along the imported heading", "group": "reference", "parameters": 0}
    if speed_of is not None:
        directions = {"true course": lambda r: r.groundtruth.course_rad, "imported heading": lambda r: r.estimate.heading_rad}
        for direction, of in directions.items():
            name = f"{speed_of}-speed-{direction.replace(' ', '-')}"
            references[name] = {split: {r.name: moving_at(r.estimate, along_heading(r.estimate.vel_mps, of(r))) for r in result.sequences}
                                for split, result in evaluations[speed_of].items()}
            rows[name] = {"label": f"{rows[speed_of]['label']} speed along the {direction}", "group": "reference", "parameters": 0}
    scored = {}
    for name, splits in references.items():
        scored[name] = {}
        for split, estimates in splits.items():
            results = [evaluate_trajectory(estimates[seq], tests[split][seq], seq) for seq in tests[split]]
            scored[name][split] = DatasetResult("anchor", mean_metrics(results), results)
        rows[name]["splits"] = {split: result.to_dict() for split, result in scored[name].items()}
    return scored


def improvement(rows: dict, split: str, metric: str, system: str) -> dict | None:
    """``system`` against the best baseline on one metric: (best - system) / best."""
    baselines = {name: row["splits"][split]["mean"][metric] for name, row in rows.items()
                 if row["group"] == "baseline" and split in row.get("splits", {})}
    if system not in rows or split not in rows[system].get("splits", {}) or not baselines:
        return None
    best = min(baselines, key=baselines.get)
    value = rows[system]["splits"][split]["mean"][metric]
    return {"best_baseline": best, "best_baseline_value": baselines[best], "value": value,
            "improvement": (baselines[best] - value) / baselines[best] if baselines[best] else None}


def per_sequence(row: dict, split: str, metric: str) -> dict[str, float]:
    return {s["sequence"]: s[metric] for s in row["splits"][split]["per_sequence"]}


def ranking(rows: dict, split: str, metric: str = "ate_m") -> dict:
    """Every system's mean on one split with its 95 % interval over sequences, and the best
    NeurIT row (a NeurIT system or an added bundle, plain or fused; chosen on this split, so
    its interval is if anything optimistic) against the best baseline, paired by sequence.
    ``headroom``: the best baseline against a perfect speed along the imported heading, paired:
    how much any network that takes its heading from the recording could still gain."""
    scored = {name: row for name, row in rows.items() if split in row.get("splits", {})}
    intervals = {name: mean_interval(list(per_sequence(row, split, metric).values())) for name, row in scored.items()}

    def best(groups: tuple[str, ...]) -> str | None:
        names = [name for name, row in scored.items() if row["group"] in groups]
        return min(names, key=lambda name: intervals[name]["mean"]) if names else None

    neurit, baseline = best(("neurit", "bundle")), best(("baseline",))
    paired = headroom = None
    if neurit and baseline:
        paired = {"neurit": neurit, "baseline": baseline} | paired_comparison(
            per_sequence(scored[neurit], split, metric), per_sequence(scored[baseline], split, metric))
    if baseline and PERFECT_SPEED in scored:
        headroom = {"baseline": baseline, "reference": PERFECT_SPEED} | paired_comparison(
            per_sequence(scored[baseline], split, metric), per_sequence(scored[PERFECT_SPEED], split, metric))
    return {"metric": metric, "intervals": intervals, "paired": paired, "headroom": headroom}


def _interval(interval: dict) -> str:
    if interval["low"] is None:
        return f"{interval['mean']:.2f}"
    return f"{interval['mean']:.2f} [{interval['low']:.2f}, {interval['high']:.2f}]"


def ranking_markdown(result: dict) -> list[str]:
    rows, rankings = result["systems"], result["ranking"]
    splits = list(rankings)
    lines = ["", "ATE in m, mean over sequences with its 95 % interval (Student's t over the sequences: each "
             "is one random walk, so they, not the samples, are the independent draws):", "",
             "| system | " + " | ".join(f"{s} ({len(result['data']['test_sequences'][s])} sequences)" for s in splits) + " |",
             "|---|" + "---|" * len(splits)]
    for name, row in rows.items():
        if all(name in rankings[s]["intervals"] for s in splits):
            lines.append(f"| {row['label']} | " + " | ".join(_interval(rankings[s]["intervals"][name]) for s in splits) + " |")
    lines += ["", "The best NeurIT row against the best baseline, paired by sequence (NeurIT minus baseline; "
              "negative: NeurIT is better):", "", "| split | NeurIT | baseline | difference m | relative | decided |",
              "|---|---|---|---|---|---|"]
    for split in splits:
        paired = rankings[split]["paired"]
        if paired:
            d, r = paired["difference"], paired["relative"]
            relative = f"{100 * r['mean']:+.1f} %" + (f" [{100 * r['low']:+.1f}, {100 * r['high']:+.1f}]" if r["low"] is not None else "")
            verdict = ("NeurIT better" if paired["candidate_better"] else "baseline better") if paired["excludes_zero"] else "no"
            lines.append(f"| {split} | {rows[paired['neurit']]['label']} | {rows[paired['baseline']]['label']} | "
                         f"{_interval(d)} | {relative} | {verdict} |")
    headrooms = {split: rankings[split].get("headroom") for split in splits if rankings[split].get("headroom")}
    if headrooms:
        lines += ["", "Headroom: the best baseline against the true speed along the imported heading, paired (what a "
                  "perfect speed would leave: every system takes its heading from the recording, and no network trained "
                  "equivariant to a turn about the vertical can correct it). The last column, 0.7 x the baseline's ATE, is "
                  "a NeurIT 30 % better; where the perfect speed's ATE is above it, no speed along the imported heading "
                  "reaches that on average.", "",
                  "| split | baseline | its ATE | perfect speed's ATE | baseline minus perfect speed | relative | "
                  "target (0.7 x baseline) |", "|---|---|---|---|---|---|---|"]
        for split, h in headrooms.items():
            d, r = h["difference"], h["relative"]
            baseline_mean = rankings[split]["intervals"][h["baseline"]]["mean"]
            lines.append(f"| {split} | {rows[h['baseline']]['label']} | {baseline_mean:.2f} | "
                         f"{_interval(rankings[split]['intervals'][h['reference']])} | {_interval(d)} | "
                         f"{100 * r['mean']:+.1f} %" + (f" [{100 * r['low']:+.1f}, {100 * r['high']:+.1f}]" if r["low"] is not None else "")
                         + f" | {0.7 * baseline_mean:.2f} |")
    return lines


def markdown(result: dict) -> str:
    rows, splits = result["systems"], [s for s in TEST_SPLITS if s in result["splits"]]
    lines = [f"# Accuracy on `{result['data']['root']}`", "",
             f"{result['command']}  ", f"{result['date']}, {result['machine']['cpu']} ({result['machine']['cores']} cores)", "",
             f"Learned systems: {result['budget']['minutes']:g} CPU-minutes of training each ({result['budget']['clock']}), "
             f"seed {result['budget']['seed']}. ATE and RTE: {result['conventions']['ate']}; RTE over 60 s; PDE: final error "
             f"over path length; AYE: RMS of the difference of unit velocity vectors (0 to 2). Mean over sequences; ground "
             f"truth {result['conventions']['alignment']}. Epochs: passes over the training windows the budget allowed. "
             f"Step: one window (1 s of data) through the system on one thread.", ""]
    header = "| system | params | epochs | step ms | " + " | ".join(f"{s} {m}" for s in splits for m in ("ATE", "RTE", "PDE", "AYE")) + " | unseen ATE vs best baseline |"
    lines += [header, "|" + "---|" * (header.count("|") - 1)]
    for name, row in rows.items():
        if "error" in row:
            lines.append(f"| {row['label']} | | | {row['error']} |")
            continue
        epochs = row.get("training", {}).get("epochs")
        cells = [row["label"], f"{row['parameters']:,}" if row.get("parameters") else "-",
                 f"{epochs:.1f}" if epochs is not None else "-", f"{row['step_ms']['p50']:.2f}" if "step_ms" in row else "-"]
        for split in splits:
            mean = row["splits"][split]["mean"]
            cells += [f"{mean['ate_m']:.2f}", f"{mean['rte_m']:.2f}", f"{mean['pde']:.3f}", f"{mean['aye']:.3f}"]
        gain = improvement(rows, "test-unseen", "ate_m", name) if row["group"] not in ("baseline", "reference") else None
        cells.append(f"{100 * gain['improvement']:+.1f} %" if gain and gain["improvement"] is not None else "")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Improvement of NeurIT over the best baseline of each column (positive: NeurIT is better):", "",
              "| split | metric | best baseline | its value | NeurIT | improvement |", "|---|---|---|---|---|---|"]
    for split in splits:
        for metric in TABLE_METRICS:
            gain = improvement(rows, split, metric, "neurit")
            if gain:
                lines.append(f"| {split} | {metric} | {rows[gain['best_baseline']]['label']} | {gain['best_baseline_value']:.3f} | "
                             f"{gain['value']:.3f} | {100 * gain['improvement']:+.1f} % |")
    lines += ranking_markdown(result)
    if result["skipped"]:
        lines += ["", "Not run: " + "; ".join(f"{name} ({why})" for name, why in result["skipped"].items())]
    lines += ["", "Figures: " + ", ".join(f"[{Path(p).name}]({Path(p).name})" for p in result["figures"]), ""]
    return "\n".join(lines)


def run(args: argparse.Namespace, program: str = "neurit-bench") -> dict:
    """``program``: how the command that runs it is written in the result."""
    data, out = args.data.resolve(), args.out.resolve()
    for split in ("train", "val"):
        if not read_split(data, split):
            raise BenchmarkError(f"{data}/{split} holds no sequences; the benchmark trains on train/ and selects on val/")
    tests = {split: read_split(data, split) for split in TEST_SPLITS}
    tests = {split: recs for split, recs in tests.items() if recs}
    if not tests:
        raise BenchmarkError(f"{data} has neither test-seen/ nor test-unseen/ sequences to score")
    first = next(iter(next(iter(tests.values())).values()))
    magnetometer = first.has_magnetometer
    systems, skipped = [], {}
    for system in select(args.systems):
        if system.needs_magnetometer and not magnetometer:
            skipped[system.name] = "the data has no magnetometer"
        else:
            systems.append(system)

    trained = train_systems([s for s in systems if s.learned], data, args.cache.resolve(), args.budget_min, args.seed, args.jobs)
    rows, models = {}, {}
    for system in systems:
        row = {"label": system.label, "group": system.group, "config": system.config, "train_args": list(system.train_args)}
        if system.learned:
            job = trained[system.name]
            if job.error:
                rows[system.name] = row | {"error": job.error}
                continue
            row["training"] = job.training_summary()
            models[system.name] = VelocityModel(load_bundle(job.bundle_dir), threads=1)
            row["bundle"] = str(job.bundle_dir)
            row["parameters"] = models[system.name].bundle.manifest["parameters"]
        else:
            models[system.name] = system.classical(first.rate_hz, 200, magnetometer)
            row["parameters"] = 0
        rows[system.name] = row
    for path in args.bundles:
        bundle = load_bundle(path)
        name = f"bundle:{path.name}"
        models[name] = VelocityModel(bundle, threads=1)
        training = bundle.manifest.get("training", {})
        rows[name] = {"label": f"{path.name} (bundle, {training.get('epoch')} epochs)", "group": "bundle", "bundle": str(path),
                      "parameters": bundle.manifest.get("parameters"), "training": {"command": training.get("command"), "epochs": training.get("epoch")}}

    evaluations: dict[str, dict[str, DatasetResult]] = {}
    for name, model in tqdm(models.items(), desc="scoring", unit="system", file=sys.stderr):
        evaluations[name] = {split: evaluate_dataset(model, recordings) for split, recordings in tests.items()}
        rows[name]["splits"] = {split: result.to_dict() for split, result in evaluations[name].items()}
        log.info("%-28s %s", rows[name]["label"], "  ".join(
            f"{split} ATE {r.mean['ate_m']:.2f} m RTE {r.mean['rte_m']:.2f} m" for split, r in evaluations[name].items()))
    for name in [n for n in models if rows[n]["group"] in ("neurit", "bundle")]:
        fused = f"{name}-fused"
        evaluations[fused] = {split: evaluate_dataset(models[name], recordings, direction="fused",
                                                      covariance=models[name].bundle.covariance) for split, recordings in tests.items()}
        rows[fused] = {"label": f"{rows[name]['label']}, fused", "group": rows[name]["group"], "parameters": rows[name]["parameters"],
                       "splits": {split: result.to_dict() for split, result in evaluations[fused].items()}}
        log.info("%-28s %s", rows[fused]["label"], "  ".join(
            f"{split} ATE {r.mean['ate_m']:.2f} m" for split, r in evaluations[fused].items()))
    speed_of = next((n for n in ("neurit", "neurit-no-mag") if n in evaluations), None)
    evaluations |= reference_evaluations(evaluations, tests, speed_of, rows)
    cost_recording = next(iter(next(iter(tests.values())).values()))
    for name, model in models.items():  # alone on the machine now: every training has finished
        rows[name]["step_ms"] = step_cost(model, real_windows(model, cost_recording, COST_WINDOWS + COST_WARMUP))

    out.mkdir(parents=True, exist_ok=True)
    figures = plots.write_all(out, rows, evaluations, tests)
    result = stamp("accuracy", program) | {
        "data": {"root": str(args.data), **_dataset_meta(data), "test_sequences": {s: list(r) for s, r in tests.items()}},
        "budget": {"minutes": args.budget_min, "clock": "process CPU time, one thread per training", "seed": args.seed,
                   "jobs": args.jobs},
        "conventions": {"ate": "Euclidean RMSE (the paper's formula; the per-axis values, /sqrt 2, are in accuracy.json)",
                        "alignment": "anchored at the first sample, no rotation (edge.offline.evaluation, alignment 'anchor')"},
        "splits": list(tests),
        "systems": rows,
        "improvement": {split: {m: improvement(rows, split, m, "neurit") for m in TABLE_METRICS} for split in tests},
        "ranking": {split: ranking(rows, split) for split in tests},
        "skipped": skipped,
        "figures": [str(p.relative_to(out)) for p in figures],
        "paper": PAPER_TABLE,
    }
    (out / "accuracy.json").write_text(json.dumps(result, indent=2, default=float) + "\n")
    (out / "accuracy.md").write_text(markdown(result))
    log.info("wrote %s and %s", out / "accuracy.json", out / "accuracy.md")
    return result


def _dataset_meta(data: Path) -> dict:
    meta = data / "dataset.json"
    if not meta.exists():
        return {}
    d = json.loads(meta.read_text())
    return {k: d[k] for k in ("preset", "seed", "source", "splits", "calibrations") if k in d}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", type=Path, required=True, help="dataset root with train/, val/, test-seen/ and/or test-unseen/")
    parser.add_argument("--out", type=Path, required=True, help="results directory")
    parser.add_argument("--systems", nargs="+", metavar="NAME", help=f"default: all of {', '.join(s.name for s in SYSTEMS)}")
    parser.add_argument("--budget-min", type=float, default=20.0, help="CPU-minutes of training per learned system")
    parser.add_argument("--jobs", type=int, default=2, help="trainings at a time, one core each")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bundles", type=Path, nargs="*", default=[], help="existing bundles to score beside the systems")
    parser.add_argument("--cache", type=Path, default=ROOT / ".cache" / "neurit-bench", help="trained checkpoints and bundles")
