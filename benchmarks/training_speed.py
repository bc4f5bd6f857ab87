"""Training on this CPU: windows per second per core for every learned system, by precision.

    python -m benchmarks.training_speed --data DIR [--against REV] [--rounds 4] [--curve-steps 240] [--no-write]

``DIR`` is a dataset with ``train/`` and ``val/`` (``neurit-sim generate --preset bench``).
Everything runs on one thread, so windows per CPU-second are windows per second per core.

1. **Throughput.** Every learned system's training step (``export.train.Trainer``: its
   batches, losses, clipping and Adam, with the recipe the accuracy benchmark trains it
   with) in fp32 and in bf16 (``TrainConfig.precision``), the cases taking turns round by
   round so that a noisy machine slows them all alike.
2. **Against a revision.** With ``--against REV``, TF-BRT's step as ``export/model.py``
   computed it at REV, fp32, in the same rounds on the same batches and weights.
3. **Loss curves.** TF-BRT trained ``--curve-steps`` steps in fp32 and in bf16 from one
   seed (the same batches in the same order), in two processes: the training loss of every
   step and the validation ATE four times along the way, to show the precision changes the
   speed and not what is learnt.
"""
from __future__ import annotations

import argparse
import importlib.util
import logging
import multiprocessing
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from pathlib import Path

import numpy as np

from benchmarks.accuracy import ROOT, training_run
from benchmarks.report import RESULTS_DIR, write_result
from benchmarks.systems import BY_NAME, System, select
from firmware_io.logs import setup_logging

log = logging.getLogger("training-speed")

COMPARED = ("fp32", "bf16")  # TrainConfig.precision values, each case in both
STEPS_PER_ROUND = 2
VALIDATIONS = 4  # along each loss curve
CURVE_SYSTEM = "neurit-no-mag"


def trainer(system: System, data: Path, out: Path, precision: str, seed: int = 0):
    """A ``Trainer`` for ``system`` as the accuracy benchmark makes its run, in ``precision``."""
    from export.train import Trainer

    run = training_run(system, data, out, budget_min=1.0, seed=seed)
    return Trainer(replace(run, recipe=replace(run.recipe, precision=precision)))


def model_at(revision: str):
    """``export/model.py`` as it was at ``revision``, imported as a module of its own."""
    source = subprocess.run(["git", "show", f"{revision}:export/model.py"], cwd=ROOT, check=True, capture_output=True, text=True).stdout
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "model_at_revision.py"
        path.write_text(source)
        spec = importlib.util.spec_from_file_location("model_at_revision", path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = module  # dataclasses look their module up
        spec.loader.exec_module(module)
    return module


def with_model_at(case, revision: str):
    """``case`` (a TF-BRT Trainer) stepping the network as ``revision`` computed it, with the same weights."""
    import torch

    old = model_at(revision).TFBRT(case.model_cfg)
    old.load_state_dict(case.model.state_dict())
    case.model = case.net = old
    case.optimizer = torch.optim.Adam(old.parameters(), lr=case.train_cfg.lr)
    return case


def windows_per_step(case) -> int:
    return case.batcher.samples_per_call // case.model_cfg.window


def throughput(cases: dict, rounds: int) -> dict:
    """Windows per CPU-second of each case, every round; the cases take turns."""
    import torch

    torch.set_num_threads(1)
    for case in cases.values():
        case._step()  # warm: first-call allocations and oneDNN's kernel choice
    rates: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(rounds):
        for name, case in cases.items():
            started = time.process_time()
            for _ in range(STEPS_PER_ROUND):
                case._step()
            rates[name].append(STEPS_PER_ROUND * windows_per_step(case) / (time.process_time() - started))
    return {name: {"windows_per_cpu_s": [round(r, 2) for r in values], "median": round(float(np.median(values)), 2),
                   "windows_per_step": windows_per_step(cases[name])} for name, values in rates.items()}


def loss_curve(data: Path, precision: str, steps: int) -> dict:
    """TF-BRT trained ``steps`` steps in ``precision`` on one thread: the loss of each step,
    the CPU time of the steps, and the validation ATE (fp32, as the export runs it) after
    every ``VALIDATIONS``-th part of them."""
    import torch

    from export.evaluate import validate

    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as out:
        case = trainer(BY_NAME[CURVE_SYSTEM], data, Path(out), precision)
        cpu_s, losses, validations = 0.0, [], []
        for step in range(1, steps + 1):
            started = time.process_time()
            losses.append(float(case._step()[len(case.train_cfg.losses)]))
            cpu_s += time.process_time() - started
            if step % max(1, steps // VALIDATIONS) == 0 or step == steps:
                ate = validate(case.model, case.spec, case.val_recordings, case.device).mean["ate_m"]
                validations.append({"step": step, "ate_m": round(ate, 3)})
    return {"precision": case.precision, "steps": steps, "windows": steps * windows_per_step(case), "cpu_s": round(cpu_s, 1),
            "loss": [round(v, 5) for v in losses], "validations": validations}


def curve_summary(curves: dict) -> dict:
    """The mean loss over the last fifth of the steps, per precision, and bf16 against fp32."""
    tail = {p: float(np.mean(c["loss"][-max(1, len(c["loss"]) // 5):])) for p, c in curves.items()}
    return {"final_loss": {p: round(v, 5) for p, v in tail.items()},
            "bf16_over_fp32_final_loss": round(tail["bf16"] / tail["fp32"], 4),
            "val_ate_m": {p: [v["ate_m"] for v in c["validations"]] for p, c in curves.items()},
            "speed_up": round(curves["fp32"]["cpu_s"] / curves["bf16"]["cpu_s"], 2)}


def plot_curves(path: Path, curves: dict) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (by_step, by_time) = plt.subplots(1, 2, figsize=(10, 3.8))
    for precision, curve in curves.items():
        loss = np.asarray(curve["loss"])
        smooth = np.convolve(loss, np.ones(10) / 10, mode="valid")
        steps = np.arange(len(smooth)) + 10
        by_step.plot(steps, smooth, label=f"{precision} (val ATE " + ", ".join(f"{v['ate_m']:.1f}" for v in curve["validations"]) + " m)")
        by_time.plot(steps * curve["cpu_s"] / 60 / len(loss), smooth, label=precision)
    by_step.set(xlabel="optimiser step", ylabel="training loss (10-step mean)", title="same batches, same seed")
    by_time.set(xlabel="CPU minutes (one core)", title="against time")
    for axes in (by_step, by_time):
        axes.legend()
        axes.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.training_speed", description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="a dataset with train/ and val/")
    parser.add_argument("--systems", nargs="+", help="learned systems to time (default every learned one)")
    parser.add_argument("--against", metavar="REV", help="also time TF-BRT's network as export/model.py had it at this git revision")
    parser.add_argument("--rounds", type=int, default=4, help=f"rounds of {STEPS_PER_ROUND} steps per case (default 4)")
    parser.add_argument("--curve-steps", type=int, default=240, help="steps of each loss curve (0: none; default 240)")
    parser.add_argument("--no-write", action="store_true", help="print, do not write benchmarks/results/")
    args = parser.parse_args(argv)
    setup_logging()
    systems = [s for s in select(args.systems) if s.learned]
    result: dict = {"threads": 1}
    if args.curve_steps:
        with ProcessPoolExecutor(2, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {p: pool.submit(loss_curve, args.data, p, args.curve_steps) for p in COMPARED}
            curves = {p: f.result() for p, f in futures.items()}
        result["loss_curves"] = curves
        result["loss_curves_summary"] = curve_summary(curves)
        log.info("loss curves: %s", result["loss_curves_summary"])
    with tempfile.TemporaryDirectory() as out:
        cases = {f"{s.name} {p}": trainer(s, args.data, Path(out) / f"{s.name}-{p}", p) for s in systems for p in COMPARED}
        if args.against:
            name = f"{CURVE_SYSTEM} fp32 at {args.against}"
            cases[name] = with_model_at(trainer(BY_NAME[CURVE_SYSTEM], args.data, Path(out) / "against", "fp32"), args.against)
        result["throughput"] = throughput(cases, args.rounds)
    for name, row in result["throughput"].items():
        log.info("%-40s %7.1f windows per CPU-second (%s)", name, row["median"], row["windows_per_cpu_s"])
    if args.no_write:
        return 0
    log.info("wrote %s", write_result("training_speed", result))
    if args.curve_steps:
        plot_curves(RESULTS_DIR / "training_speed.png", result["loss_curves"])
    return 0


if __name__ == "__main__":
    sys.exit(main())
