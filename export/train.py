"""``neurit-train``: train TF-BRT (or a baseline) on recordings in the reference layout.

    neurit-train --data DIR --config NAME --out RUN_DIR [--epochs N | --budget-min M] [--resume | --init CHECKPOINT]

``DIR`` holds ``train/`` and ``val/`` sequences (the simulator's datasets, or your own
recordings brought in with ``neurit-import``). ``NAME`` is a network configuration of
``export.architectures``: ``paper``, ``small``, ``tiny`` (TF-BRT) or a baseline
(``ionet``, ``ronin-lstm``, ``ronin-resnet``, ``llio``, ``units``, ``rfnet``), each with its
own training recipe (``TRAIN_CONFIGS``). The run ends after ``--epochs`` passes over the
training data, or with ``--budget-min`` after that many minutes of optimiser steps,
validated every tenth of it. The budget is the process's CPU time on a CPU (so two runs
sharing a machine each get their full share; ``--threads 1`` makes it one core's minutes)
and wall-clock time on a GPU; validation is not counted, so every network gets the same
time to learn. Validation runs the network over whole ``val/`` recordings through
the daemon's pipeline (``edge.offline.evaluation``); the best validation ATE picks ``best.pt``.

``--init CHECKPOINT`` fine-tunes: the run starts from another run's weights and keeps the
input normalisation they were trained with, after checking that the configuration and
the channels match (your robot's recordings on top of a model trained on more data).

The run directory gets ``best.pt``, ``last.pt``, ``log.jsonl`` (one JSON object per
validation round), ``run.json``, with ``--keep-rounds`` every round's weights
(``round-NNN.pt``), and ``progress.json`` (training time and steps so far, rewritten every
few seconds, for a supervisor such as ``neurit-bench``). The progress bar shows the loss
and windows per second of each step and the time left in the epoch. Uses
a GPU when there is one; under ``torchrun`` it trains with DistributedDataParallel, one
process per GPU (or CPU process with gloo).
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import shlex
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from edge.tracking.features import FeatureSpec
from export.architectures import MODEL_CONFIGS, build_network, config_from_dict, is_stateful
from export.data import DataError, RandomWindowBatcher, StreamBatcher, fit_feature_spec, load_sequence, read_training_split
from export.evaluate import validate
from export.losses import LOSSES, CoVWeighting, training_losses
from export.model import parameter_count
from firmware_io.logs import exit_status, setup_logging

log = logging.getLogger("neurit-train")

VALIDATIONS_PER_BUDGET = 10
PROGRESS_EVERY_S = 5.0
PAPER_LOSSES = ("velocity", "position", "orientation")
RESUME_ONLY = ("optimizer", "scheduler", "weighting", "rng")  # what only --resume reads of a checkpoint


@dataclass(frozen=True)
class TrainConfig:
    epochs: int
    batch: int
    windows_per_step: int = 15  # consecutive windows per stream per optimiser step (stateful networks)
    # Truncated backpropagation horizon, in windows (0: all the windows of a step). The state
    # update only learns from gradients that cross at least one window boundary, so a
    # horizon of 1 would leave it untrained.
    detach_every: int = 0
    lr: float = 3e-4
    plateau_patience: int = 10
    plateau_factor: float = 0.75
    grad_clip: float = 1.0
    augment: bool = True
    seed: int = 0
    losses: tuple[str, ...] = PAPER_LOSSES  # combined by coefficient-of-variation weighting
    budget_min: float | None = None
    precision: str = "auto"  # of the forward pass: a key of PRECISIONS


# The paper's recipe for TF-BRT (Adam 3e-4, batch 72, 300 epochs, plateau 10 / 0.75, chunks of
# 15 windows); each baseline's from its original code where it states one.
PAPER_RECIPE = TrainConfig(epochs=300, batch=72)
TRAIN_CONFIGS = {
    "paper": PAPER_RECIPE,
    "paper-time-only": PAPER_RECIPE,
    "paper-self-attention": PAPER_RECIPE,
    "small": TrainConfig(epochs=60, batch=16, plateau_patience=5),
    "tiny": TrainConfig(epochs=4, batch=4, windows_per_step=3, lr=2e-3, plateau_patience=2),
    # IONet: Adam, displacement loss (Chen et al. 2018); batch and rate are ours.
    "ionet": TrainConfig(epochs=300, batch=128, windows_per_step=1, lr=1e-3, losses=("displacement",)),
    # RoNIN temporal models: config/temporal_model_defaults.json (batch 72, lr 3e-4), MSE on velocity.
    "ronin-lstm": TrainConfig(epochs=300, batch=72, windows_per_step=1, lr=3e-4, losses=("velocity",)),
    # RoNIN ResNet: source/ronin_resnet.py defaults (batch 128, lr 1e-4, plateau factor 0.1), MSE on velocity.
    "ronin-resnet": TrainConfig(epochs=300, batch=128, windows_per_step=1, lr=1e-4, plateau_factor=0.1, losses=("velocity",)),
    # LLIO, UniTS, RF-Net: no public training code for this task; Adam 1e-3, batch 128.
    "llio": TrainConfig(epochs=300, batch=128, windows_per_step=1, lr=1e-3, losses=("displacement",)),
    "units": TrainConfig(epochs=300, batch=128, windows_per_step=1, lr=1e-3, losses=("velocity",)),
    "rfnet": TrainConfig(epochs=300, batch=128, windows_per_step=1, lr=1e-3, losses=("velocity",)),
}


PRECISIONS = {
    "auto": "bf16 where the hardware computes it natively (a CUDA GPU that supports it, a CPU with "
            "AVX512-BF16 or AMX), fp32 elsewhere",
    "bf16": "mixed precision: matrix products and attention in bfloat16 under autocast, weights, "
            "optimiser and losses in fp32",
    "fp32": "everything in fp32",
}


def resolve_precision(precision: str, device: torch.device) -> str:
    """``fp32`` or ``bf16`` for a ``TrainConfig.precision`` on this device. A CPU without
    native bfloat16 emulates it, slower than fp32, so ``auto`` leaves it in fp32."""
    if precision not in PRECISIONS:
        raise DataError(f"precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
    if precision != "auto":
        return precision
    if device.type == "cuda":
        return "bf16" if torch.cuda.is_bf16_supported() else "fp32"
    capabilities = torch.cpu.get_capabilities()
    return "bf16" if capabilities.get("avx512_bf16") or capabilities.get("amx_bf16") else "fp32"


def rotate_about_vertical(x: torch.Tensor, vel: torch.Tensor, pos: torch.Tensor, angle: torch.Tensor):
    """Turn the navigation-frame channels (a^g, w^g), the velocity and the positions about z
    by one angle per stream; the body-frame magnetometer channels do not turn."""
    c = torch.cos(angle).view(-1, 1, 1, 1)
    s = torch.sin(angle).view(-1, 1, 1, 1)

    def turn(xy: torch.Tensor) -> torch.Tensor:
        return torch.cat([c * xy[..., :1] - s * xy[..., 1:2], s * xy[..., :1] + c * xy[..., 1:2]], dim=-1)

    x = torch.cat([turn(x[..., 0:2]), x[..., 2:3], turn(x[..., 3:5]), x[..., 5:]], dim=-1)
    return x, turn(vel), turn(pos)


@dataclass(frozen=True)
class TrainingRun:
    """One run of training, as ``neurit-train``'s flags state it (``from_args``) and as the
    benchmarks build it: the data, the run directory, the model configuration and its recipe."""

    data: Path
    out: Path
    config: str = "paper"  # a key of MODEL_CONFIGS and TRAIN_CONFIGS
    recipe: TrainConfig = PAPER_RECIPE
    magnetometer: bool = True  # False: 6 channels, no field derivative
    magnetometer_input: str = "derivative"  # or "raw": the body-frame field itself
    init: Path | None = None  # fine-tune from this checkpoint's weights and input normalisation
    resume: bool = False  # continue from out/last.pt
    threads: int | None = None  # torch's intra-op threads
    keep_rounds: bool = False  # also keep every validation round's weights, as round-NNN.pt

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "TrainingRun":
        overrides = {k: getattr(args, k) for k in ("epochs", "batch", "lr", "seed", "windows_per_step", "budget_min", "precision")
                     if getattr(args, k) is not None}
        if args.losses:
            overrides["losses"] = tuple(args.losses)
        if not args.augment:
            overrides["augment"] = False
        return cls(data=Path(args.data), out=Path(args.out), config=args.config, recipe=replace(TRAIN_CONFIGS[args.config], **overrides),
                   magnetometer=args.magnetometer, magnetometer_input=args.magnetometer_input, init=args.init, resume=args.resume,
                   threads=args.threads, keep_rounds=args.keep_rounds)

    def problem(self) -> str | None:
        """What makes this run impossible before any data is read, or None."""
        if self.recipe.budget_min is not None and not self.recipe.budget_min > 0:
            return f"--budget-min must be a positive number of minutes, not {self.recipe.budget_min}"
        if self.threads is not None and self.threads < 1:
            return f"--threads must be at least 1, not {self.threads}"
        if not self.resume and (self.out / "last.pt").exists():
            return f"{self.out} already holds a run; pass --resume to continue it or choose another --out"
        return None


def train(run: TrainingRun) -> None:
    """The whole run: checked, trained, its checkpoints in ``run.out``. DataError for bad data
    or settings."""
    if problem := run.problem():
        raise DataError(problem)
    if run.threads is not None:
        torch.set_num_threads(run.threads)
    Trainer(run).run()


class Trainer:
    def __init__(self, run: TrainingRun) -> None:
        self.run_config = run
        self.distributed = int(os.environ.get("WORLD_SIZE", "1")) > 1
        self.rank = int(os.environ.get("RANK", "0"))
        if self.distributed:
            backend = "nccl" if torch.cuda.is_available() else "gloo"
            dist.init_process_group(backend)
            local = int(os.environ.get("LOCAL_RANK", "0"))
            self.device = torch.device(f"cuda:{local}") if torch.cuda.is_available() else torch.device("cpu")
            if torch.cuda.is_available():
                torch.cuda.set_device(self.device)
        else:
            self.device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
        self.main = self.rank == 0
        self.out = run.out
        self.clock = time.process_time if self.device.type == "cpu" else time.monotonic
        self._progress_at = 0.0

        self.train_cfg = run.recipe
        self.precision = resolve_precision(self.train_cfg.precision, self.device)
        self.init_from: dict | None = None
        torch.manual_seed(self.train_cfg.seed + self.rank)
        self.rng = np.random.default_rng(self.train_cfg.seed + 1000 * self.rank)

        train_recordings = read_training_split(run.data, "train")
        self.val_recordings = read_training_split(run.data, "val")
        first = next(iter(train_recordings.values()))
        rates = {round(r.rate_hz) for r in train_recordings.values()}
        if len(rates) > 1:
            raise DataError(f"{run.data}/train: the recordings have different rates ({sorted(rates)} Hz); resample them to one")
        magnetometer = first.has_magnetometer if run.magnetometer else False
        base_cfg = MODEL_CONFIGS[run.config]
        spec = FeatureSpec(rate_hz=float(rates.pop()), window=base_cfg.window, magnetometer=magnetometer,
                           magnetometer_input=run.magnetometer_input)
        self.train_seqs = [load_sequence(name, rec, spec) for name, rec in train_recordings.items()]
        for name, rec in self.val_recordings.items():
            load_sequence(name, rec, spec)  # the same checks on validation data, before hours of training
        self.spec = fit_feature_spec(self.train_seqs, spec)
        self.model_cfg = base_cfg.with_channels(self.spec.num_channels)
        self.model = build_network(self.model_cfg).to(self.device)
        if run.init is not None and not run.resume:
            self._initialise(run.init)
        self.stateful = is_stateful(self.model)
        if self.stateful and (self.train_cfg.detach_every or self.train_cfg.windows_per_step) < 2:
            raise DataError("the backpropagation horizon must span at least 2 windows for the state update to learn")
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.train_cfg.lr)
        self.scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            self.optimizer, factor=self.train_cfg.plateau_factor, patience=self.train_cfg.plateau_patience
        )
        self.weighting = CoVWeighting(len(self.train_cfg.losses))
        self.epoch, self.steps, self.rounds, self.train_seconds, self.best_ate = 0, 0, 0, 0.0, float("inf")
        if run.resume:
            self._resume()
        self.net = DistributedDataParallel(self.model) if self.distributed else self.model
        if self.stateful:
            self.batcher = StreamBatcher(self.train_seqs, self.train_cfg.batch, self.train_cfg.windows_per_step,
                                         self.model_cfg.window, self.rng, self.train_cfg.augment)
        else:
            self.batcher = RandomWindowBatcher(self.train_seqs, self.train_cfg.batch, self.model_cfg.window, self.rng,
                                               self.train_cfg.augment)
        self.state = self.model.initial_state(self.train_cfg.batch, self.device)
        self.mean = torch.tensor(self.spec.mean, device=self.device)
        self.std = torch.tensor(self.spec.std, device=self.device)

    # -- checkpoints ----------------------------------------------------------------------
    def _checkpoint(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "architecture": self.model_cfg.architecture,
            "model_config": self.model_cfg.to_dict(),
            "config_name": self.run_config.config,
            "train_config": asdict(self.train_cfg),
            "feature_spec": self.spec.to_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "weighting": self.weighting.state_dict(),
            "epoch": self.epoch,
            "steps": self.steps,
            "rounds": self.rounds,
            "train_seconds": self.train_seconds,
            "best_val_ate_m": self.best_ate,
            "rng": {"numpy": self.rng.bit_generator.state, "torch": torch.get_rng_state()},
            "data": self.data_description(),
            "init": self.init_from,
            "command": " ".join(shlex.quote(a) for a in sys.argv),
        }

    def data_description(self) -> dict:
        meta_path = Path(self.run_config.data) / "dataset.json"
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        return {
            "root": str(self.run_config.data),
            "preset": meta.get("preset"),
            "seed": meta.get("seed"),
            "train_sequences": [s.name for s in self.train_seqs],
            "val_sequences": list(self.val_recordings),
            "train_minutes": round(sum(len(s) for s in self.train_seqs) / self.spec.rate_hz / 60, 2),
        }

    def _initialise(self, path: Path) -> None:
        """Start from another run's weights, and its input normalisation, which those
        weights were trained against: a fine-tune on this run's data."""
        if path.is_dir():
            raise DataError(f"--init {path}: a bundle's ONNX graph folds batch norm into the convolutions and shares "
                            "equal constants, so its weights do not map back onto the network; pass the checkpoint it "
                            "was exported from (its manifest's training.checkpoint, e.g. runs/NAME/best.pt)")
        if not path.exists():
            raise DataError(f"--init {path}: no such checkpoint")
        ckpt = torch.load(path, map_location=self.device, weights_only=False)
        source_cfg = config_from_dict(ckpt.get("architecture", "tfbrt"), ckpt["model_config"])
        if source_cfg != self.model_cfg:
            differences = {k: (v, self.model_cfg.to_dict().get(k)) for k, v in source_cfg.to_dict().items()
                           if self.model_cfg.to_dict().get(k) != v}
            raise DataError(f"--init {path}: trained as {ckpt.get('config_name')} ({source_cfg.architecture}); this run's "
                            f"--config {self.run_config.config} and data differ in {differences} (source, this run)")
        source_spec = FeatureSpec.from_dict(ckpt["feature_spec"])
        mismatched = [field for field in ("rate_hz", "window", "magnetometer", "magnetometer_input", "frame")
                      if getattr(source_spec, field) != getattr(self.spec, field)]
        if mismatched:
            raise DataError(f"--init {path}: its features differ from this data's in " + ", ".join(
                f"{f} ({getattr(source_spec, f)} against {getattr(self.spec, f)})" for f in mismatched))
        self.model.load_state_dict(ckpt["model"])
        self.spec = source_spec
        self.init_from = {"checkpoint": str(path), "epoch": ckpt.get("epoch"), "data": ckpt.get("data", {}).get("root")}
        log.info("fine-tuning from %s (epoch %s of a run on %s)", path, ckpt.get("epoch"), self.init_from["data"])

    def _resume(self) -> None:
        path = self.out / "last.pt"
        if not path.exists():
            raise DataError(f"--resume: {path} does not exist")
        ckpt = torch.load(path, map_location=self.device, weights_only=False)
        if config_from_dict(ckpt.get("architecture", "tfbrt"), ckpt["model_config"]) != self.model_cfg:
            raise DataError(f"--resume: {path} was trained with another model configuration")
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.weighting.load_state_dict(ckpt["weighting"])
        self.epoch, self.best_ate = ckpt["epoch"], ckpt["best_val_ate_m"]
        self.steps, self.rounds = ckpt.get("steps", 0), ckpt.get("rounds", ckpt["epoch"])
        self.train_seconds = ckpt.get("train_seconds", 0.0)
        self.rng.bit_generator.state = ckpt["rng"]["numpy"]
        torch.set_rng_state(ckpt["rng"]["torch"])
        log.info("resumed from %s at epoch %d", path, self.epoch)

    # -- one step and one round ----------------------------------------------------------
    def losses(self, batch: dict[str, np.ndarray]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The losses of one batch, their weights and weighted total; carries the state on."""
        t = {k: torch.from_numpy(v).to(self.device) for k, v in batch.items()}
        x, vel, pos = t["x"], t["vel"], t["pos"]
        if self.train_cfg.augment:
            x, vel, pos = rotate_about_vertical(x, vel, pos, t["angle"])
        x = (x - self.mean) / self.std
        state = self.state
        if state is not None:
            state = state.detach()
            state = torch.where(t["fresh"].view(-1, 1, 1), torch.zeros_like(state), state)
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.precision == "bf16"):
            pred, self.state = self.net(x, state, self.train_cfg.detach_every)
        losses = training_losses(self.train_cfg.losses, pred.float(), vel, pos, t["dt"])
        weights = self.weighting.weights(losses)
        return losses, weights, torch.sum(weights * losses)

    def _step(self) -> np.ndarray:
        losses, weights, total = self.losses(self.batcher.next())
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.train_cfg.grad_clip)
        self.optimizer.step()
        return np.concatenate([losses.detach().cpu().numpy(), [total.item()], weights.cpu().numpy()])

    def steps_per_epoch(self) -> int:
        total = sum(len(s) for s in self.train_seqs)
        world = dist.get_world_size() if self.distributed else 1
        return max(1, int(round(total / (self.batcher.samples_per_call * world))))

    def _stop_together(self, stop: bool) -> bool:
        """Every process stops at the same step: rank 0's clock decides."""
        if not self.distributed:
            return stop
        flag = torch.tensor([1.0 if stop else 0.0], device=self.device)
        dist.broadcast(flag, 0)
        return bool(flag.item())

    def run(self) -> dict:
        cfg = self.train_cfg
        if self.main:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "run.json").write_text(json.dumps({
                "config": self.run_config.config, "architecture": self.model_cfg.architecture,
                "model_config": self.model_cfg.to_dict(), "train_config": asdict(cfg),
                "parameters": parameter_count(self.model), "device": str(self.device), "threads": torch.get_num_threads(),
                "precision": self.precision,
                "budget_clock": "process CPU time" if self.device.type == "cpu" else "wall clock",
                "world_size": dist.get_world_size() if self.distributed else 1, "data": self.data_description(),
                "init": self.init_from,
            }, indent=2) + "\n")
            log.info("%s (%s): %d parameters on %s, %s", self.run_config.config, self.model_cfg.architecture,
                     parameter_count(self.model), self.device, self.precision)
        steps = self.steps_per_epoch()
        budget_s = cfg.budget_min * 60.0 if cfg.budget_min is not None else None
        record = {}
        while (self.train_seconds < budget_s) if budget_s is not None else (self.epoch < cfg.epochs):
            self.model.train()
            rows = []
            if budget_s is not None:
                round_start = self.train_seconds
                round_end = min(budget_s, (self.rounds + 1) * budget_s / VALIDATIONS_PER_BUDGET)
                total, unit = max(1, round(round_end - round_start)), "s"
                label = f"{self.run_config.config} {self.train_seconds / 60:.1f}-{round_end / 60:.1f}/{cfg.budget_min:g} min"
            else:
                round_start, round_end, total, unit = 0.0, None, steps, "step"
                label = f"{self.run_config.config} epoch {self.epoch + 1}/{cfg.epochs}"
            with tqdm(total=total, desc=label, unit=unit, disable=not self.main, leave=False, file=sys.stderr) as progress:
                while True:
                    started = self.clock()
                    rows.append(self._step())
                    spent = self.clock() - started
                    self.train_seconds += spent
                    self.steps += 1
                    # whole seconds of the round's training time, or steps of the epoch
                    done = min(total, round(self.train_seconds - round_start)) if round_end is not None else len(rows)
                    progress.update(done - progress.n)
                    self._report_progress(budget_s)
                    progress.set_postfix(loss=f"{rows[-1][len(cfg.losses)]:.4f}",
                                         windows_per_s=f"{self.batcher.samples_per_call / self.model_cfg.window / max(spent, 1e-9):.0f}", refresh=False)
                    if round_end is not None:
                        if self._stop_together(self.train_seconds >= round_end):
                            break
                    elif len(rows) == steps:
                        break
            self.epoch = self.steps / steps if budget_s is not None else self.epoch + 1
            self.rounds += 1
            record = self._end_of_round(np.mean(rows, axis=0))
            self._report_progress(budget_s, force=True)
        if self.distributed:
            dist.destroy_process_group()
        return record

    def _report_progress(self, budget_s: float | None, force: bool = False) -> None:
        now = time.monotonic()
        if not self.main or (not force and now - self._progress_at < PROGRESS_EVERY_S):
            return
        self._progress_at = now
        path = self.out / "progress.json"
        path.with_suffix(".tmp").write_text(json.dumps({
            "train_seconds": round(self.train_seconds, 2), "budget_seconds": budget_s, "steps": self.steps,
            "rounds": self.rounds, "epoch": round(float(self.epoch), 3),
        }) + "\n")
        path.with_suffix(".tmp").replace(path)

    def _end_of_round(self, mean: np.ndarray) -> dict:
        record = {}
        names = self.train_cfg.losses
        if self.main:
            started = time.monotonic()
            val = validate(self.model, self.spec, self.val_recordings, self.device).mean
            record = {
                "round": self.rounds,
                "epoch": round(self.epoch, 3) if isinstance(self.epoch, float) else self.epoch,
                "steps": self.steps,
                "train_seconds": round(self.train_seconds, 2),
                "train": {name: mean[i] for i, name in enumerate(names)} | {"total": mean[len(names)]},
                "weights": {name: mean[len(names) + 1 + i] for i, name in enumerate(names)},
                "val": val,
                "lr": self.optimizer.param_groups[0]["lr"],
                "validation_seconds": round(time.monotonic() - started, 2),
            }
            record = json.loads(json.dumps(record, default=float))
            improved = val["ate_m"] < self.best_ate
            if improved:
                self.best_ate = val["ate_m"]
            ckpt = self._checkpoint()
            ckpt["val_metrics"] = record["val"]
            torch.save(ckpt, self.out / "last.pt")
            if improved:
                torch.save(ckpt, self.out / "best.pt")
            if self.run_config.keep_rounds:  # the weights as they were at this round, for a learning curve
                torch.save({k: v for k, v in ckpt.items() if k not in RESUME_ONLY}, self.out / f"round-{self.rounds:03d}.pt")
            with open(self.out / "log.jsonl", "a") as f:
                f.write(json.dumps(record) + "\n")
            losses = " ".join(f"{name[0]} {mean[i]:.3f}" for i, name in enumerate(names))
            log.info("%s round %d (epoch %.1f, %.1f min): train loss %.4f (%s) | val ATE %.2f m RTE %.2f m AYE %.3f%s",
                     self.run_config.config, self.rounds, self.epoch, self.train_seconds / 60, mean[len(names)], losses,
                     val["ate_m"], val["rte_m"], val["aye"], " best" if improved else "")
            self.scheduler.step(val["ate_m"])
        if self.distributed:
            lr = torch.tensor([self.optimizer.param_groups[0]["lr"]], device=self.device)
            dist.broadcast(lr, 0)
            for group in self.optimizer.param_groups:
                group["lr"] = float(lr)
        return record


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="neurit-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="dataset root with train/ and val/")
    parser.add_argument("--config", choices=tuple(MODEL_CONFIGS), default="paper")
    parser.add_argument("--out", type=Path, required=True, help="run directory")
    parser.add_argument("--epochs", type=int)
    parser.add_argument("--budget-min", type=float, help="train for this many minutes of optimiser steps instead of --epochs")
    parser.add_argument("--batch", type=int, help="streams per step (per process)")
    parser.add_argument("--windows-per-step", type=int, help="consecutive windows per stream per optimiser step")
    parser.add_argument("--lr", type=float)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--losses", nargs="+", choices=LOSSES, help="the losses to combine (default: the configuration's)")
    parser.add_argument("--no-augment", dest="augment", action="store_false", help="no random rotation about the vertical")
    parser.add_argument("--threads", type=int, help="torch's intra-op threads (default: torch's choice)")
    parser.add_argument("--precision", choices=tuple(PRECISIONS), help="; ".join(f"{k}: {v}" for k, v in PRECISIONS.items())
                        + " (default auto)")
    parser.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.pt")
    parser.add_argument("--init", type=Path, help="fine-tune: start from this checkpoint's weights and input normalisation")
    parser.add_argument("--keep-rounds", action="store_true",
                        help="also keep each validation round's weights as RUN_DIR/round-NNN.pt (for learning curves)")
    parser.add_argument("--no-magnetometer", dest="magnetometer", action="store_false", help="6 channels, no field derivative")
    parser.add_argument("--magnetometer-input", choices=("derivative", "raw"), default="derivative",
                        help="the body-frame field's time derivative (the paper's) or the field itself")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging()
    return exit_status(lambda: train(TrainingRun.from_args(args)), {DataError: 2}, log)


if __name__ == "__main__":
    sys.exit(main())
