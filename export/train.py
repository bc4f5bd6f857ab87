"""``neurit-train``: train TF-BRT on recordings in the reference layout.

    neurit-train --data DIR --config paper|small|tiny --out RUN_DIR [--epochs N] [--resume]

``DIR`` holds ``train/`` and ``val/`` sequences (the simulator's datasets, or your own
recordings brought in with ``neurit-import``). The run directory gets ``best.pt`` (by
validation ATE), ``last.pt``, ``log.jsonl`` (one JSON object per epoch) and
``run.json``. Uses a GPU when there is one; under ``torchrun`` it trains with
DistributedDataParallel, one process per GPU (or CPU process with gloo).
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

from export.data import DataError, StreamBatcher, fit_feature_spec, load_split
from export.evaluate import evaluate_sequences
from export.losses import CoVWeighting, orientation_loss, position_loss, velocity_loss
from export.model import CONFIGS, TFBRT, TFBRTConfig, parameter_count

log = logging.getLogger("neurit-train")


@dataclass(frozen=True)
class TrainConfig:
    epochs: int
    batch: int
    windows_per_step: int = 15  # consecutive windows per stream per optimiser step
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


TRAIN_CONFIGS = {
    "paper": TrainConfig(epochs=300, batch=72),
    "small": TrainConfig(epochs=60, batch=16, plateau_patience=5),
    "tiny": TrainConfig(epochs=4, batch=4, windows_per_step=3, lr=2e-3, plateau_patience=2),
}


def rotate_about_vertical(x: torch.Tensor, vel: torch.Tensor, pos: torch.Tensor, angle: torch.Tensor):
    """Turn the navigation-frame channels (a^g, w^g), the velocity and the positions about z
    by one angle per stream; the body-frame field derivative does not turn."""
    c = torch.cos(angle).view(-1, 1, 1, 1)
    s = torch.sin(angle).view(-1, 1, 1, 1)

    def turn(xy: torch.Tensor) -> torch.Tensor:
        return torch.cat([c * xy[..., :1] - s * xy[..., 1:2], s * xy[..., :1] + c * xy[..., 1:2]], dim=-1)

    x = torch.cat([turn(x[..., 0:2]), x[..., 2:3], turn(x[..., 3:5]), x[..., 5:]], dim=-1)
    return x, turn(vel), turn(pos)


class Trainer:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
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
        self.out = Path(args.out)

        base = TRAIN_CONFIGS[args.config]
        names = ("epochs", "batch", "lr", "seed", "windows_per_step")
        overrides = {k: getattr(args, k) for k in names if getattr(args, k) is not None}
        self.train_cfg = replace(base, **overrides)
        horizon = self.train_cfg.detach_every or self.train_cfg.windows_per_step
        if horizon < 2:
            raise DataError("the backpropagation horizon must span at least 2 windows for the state update to learn")
        torch.manual_seed(self.train_cfg.seed + self.rank)
        self.rng = np.random.default_rng(self.train_cfg.seed + 1000 * self.rank)

        magnetometer = None if args.magnetometer else False
        self.train_seqs, magnetometer = load_split(args.data, "train", magnetometer)
        self.val_seqs, _ = load_split(args.data, "val", magnetometer)
        model_cfg = CONFIGS[args.config]
        self.spec = fit_feature_spec(self.train_seqs, rate_hz=200.0, window=model_cfg.window, magnetometer=magnetometer)
        self.model_cfg = model_cfg.with_channels(self.spec.num_channels)
        self.model = TFBRT(self.model_cfg).to(self.device)
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=self.train_cfg.lr)
        self.scheduler = torch.optim.lr_scheduler.ReduceLROnPlateau(
            self.optimizer, factor=self.train_cfg.plateau_factor, patience=self.train_cfg.plateau_patience
        )
        self.weighting = CoVWeighting(3)
        self.epoch, self.best_ate = 0, float("inf")
        if args.resume:
            self._resume()
        self.net = DistributedDataParallel(self.model) if self.distributed else self.model
        self.batcher = StreamBatcher(
            self.train_seqs, self.train_cfg.batch, self.train_cfg.windows_per_step, self.model_cfg.window, self.rng, self.train_cfg.augment
        )
        self.state = self.model.initial_state(self.train_cfg.batch, self.device)
        self.mean = torch.tensor(self.spec.mean, device=self.device)
        self.std = torch.tensor(self.spec.std, device=self.device)

    # -- checkpoints ----------------------------------------------------------------------
    def _checkpoint(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "model_config": self.model_cfg.to_dict(),
            "train_config": asdict(self.train_cfg),
            "feature_spec": self.spec.to_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "weighting": self.weighting.state_dict(),
            "epoch": self.epoch,
            "best_val_ate_m": self.best_ate,
            "rng": {"numpy": self.rng.bit_generator.state, "torch": torch.get_rng_state()},
            "data": self.data_description(),
            "command": " ".join(shlex.quote(a) for a in sys.argv),
        }

    def data_description(self) -> dict:
        meta_path = Path(self.args.data) / "dataset.json"
        meta = json.loads(meta_path.read_text()) if meta_path.exists() else {}
        return {
            "root": str(self.args.data),
            "preset": meta.get("preset"),
            "seed": meta.get("seed"),
            "train_sequences": [Path(s.name).name for s in self.train_seqs],
            "val_sequences": [Path(s.name).name for s in self.val_seqs],
            "train_minutes": round(sum(len(s) for s in self.train_seqs) / self.spec.rate_hz / 60, 2),
        }

    def _resume(self) -> None:
        path = self.out / "last.pt"
        if not path.exists():
            raise DataError(f"--resume: {path} does not exist")
        ckpt = torch.load(path, map_location=self.device, weights_only=False)
        if TFBRTConfig.from_dict(ckpt["model_config"]) != self.model_cfg:
            raise DataError(f"--resume: {path} was trained with another model configuration")
        self.model.load_state_dict(ckpt["model"])
        self.optimizer.load_state_dict(ckpt["optimizer"])
        self.scheduler.load_state_dict(ckpt["scheduler"])
        self.weighting.load_state_dict(ckpt["weighting"])
        self.epoch, self.best_ate = ckpt["epoch"], ckpt["best_val_ate_m"]
        self.rng.bit_generator.state = ckpt["rng"]["numpy"]
        torch.set_rng_state(ckpt["rng"]["torch"])
        log.info("resumed from %s at epoch %d", path, self.epoch)

    # -- one step and one epoch ----------------------------------------------------------
    def _step(self) -> np.ndarray:
        batch = self.batcher.next()
        t = {k: torch.from_numpy(v).to(self.device) for k, v in batch.items()}
        x, vel, pos = t["x"], t["vel"], t["pos"]
        if self.train_cfg.augment:
            x, vel, pos = rotate_about_vertical(x, vel, pos, t["angle"])
        x = (x - self.mean) / self.std
        state = self.state.detach()
        state = torch.where(t["fresh"].view(-1, 1, 1), torch.zeros_like(state), state)
        pred, self.state = self.net(x, state, self.train_cfg.detach_every)
        losses = torch.stack([velocity_loss(pred, vel), position_loss(pred, pos, t["dt"]), orientation_loss(pred, vel)])
        weights = self.weighting.weights(losses)
        total = torch.sum(weights * losses)
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.train_cfg.grad_clip)
        self.optimizer.step()
        return np.concatenate([losses.detach().cpu().numpy(), [total.item()], weights.cpu().numpy()])

    def steps_per_epoch(self) -> int:
        total = sum(len(s) for s in self.train_seqs)
        world = dist.get_world_size() if self.distributed else 1
        return max(1, int(round(total / (self.batcher.samples_per_call * world))))

    def run(self) -> dict:
        if self.main:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "run.json").write_text(json.dumps({
                "model_config": self.model_cfg.to_dict(), "train_config": asdict(self.train_cfg),
                "parameters": parameter_count(self.model), "device": str(self.device),
                "world_size": dist.get_world_size() if self.distributed else 1, "data": self.data_description(),
            }, indent=2) + "\n")
            log.info("TF-BRT %s: %d parameters on %s", self.args.config, parameter_count(self.model), self.device)
        steps = self.steps_per_epoch()
        record = {}
        while self.epoch < self.train_cfg.epochs:
            started = time.monotonic()
            self.model.train()
            rows = []
            progress = _Progress(steps, f"epoch {self.epoch + 1}/{self.train_cfg.epochs}", enabled=self.main)
            for _ in range(steps):
                rows.append(self._step())
                progress.update(rows[-1][3])
            progress.close()
            self.epoch += 1
            mean = np.mean(rows, axis=0)
            record = self._end_of_epoch(mean, time.monotonic() - started)
        if self.distributed:
            dist.destroy_process_group()
        return record

    def _end_of_epoch(self, mean: np.ndarray, seconds: float) -> dict:
        record = {}
        if self.main:
            val = evaluate_sequences(self.model, self.val_seqs, self.spec, self.device)
            record = {
                "epoch": self.epoch,
                "train": {"velocity": mean[0], "position": mean[1], "orientation": mean[2], "total": mean[3]},
                "weights": {"velocity": mean[4], "position": mean[5], "orientation": mean[6]},
                "val": {k: v for k, v in val.items() if k != "sequences"},
                "lr": self.optimizer.param_groups[0]["lr"],
                "seconds": round(seconds, 2),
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
            with open(self.out / "log.jsonl", "a") as f:
                f.write(json.dumps(record) + "\n")
            log.info(
                "epoch %d: train loss %.4f (v %.3f p %.3f o %.3f) | val ATE %.2f m RTE %.2f m AYE %.1f deg%s (%.0f s)",
                self.epoch, mean[3], mean[0], mean[1], mean[2], val["ate_m"], val["rte_m"], val["aye_deg"],
                " best" if improved else "", seconds,
            )
            self.scheduler.step(val["ate_m"])
        if self.distributed:
            lr = torch.tensor([self.optimizer.param_groups[0]["lr"]], device=self.device)
            dist.broadcast(lr, 0)
            for group in self.optimizer.param_groups:
                group["lr"] = float(lr)
        return record


class _Progress:
    """A one-line progress bar on stderr (only where stderr is a terminal, else a log line)."""

    def __init__(self, total: int, label: str, enabled: bool) -> None:
        self.total, self.label, self.enabled, self.done = total, label, enabled, 0
        self.tty = enabled and sys.stderr.isatty()
        self.started = time.monotonic()

    def update(self, loss: float) -> None:
        self.done += 1
        if self.tty:
            width = 30
            filled = int(width * self.done / self.total)
            rate = (time.monotonic() - self.started) / self.done
            sys.stderr.write(f"\r{self.label} [{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total} "
                             f"loss {loss:.4f} eta {rate * (self.total - self.done):.0f}s")
            sys.stderr.flush()

    def close(self) -> None:
        if self.tty:
            sys.stderr.write("\n")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="neurit-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="dataset root with train/ and val/")
    parser.add_argument("--config", choices=tuple(CONFIGS), default="paper")
    parser.add_argument("--out", type=Path, required=True, help="run directory")
    parser.add_argument("--epochs", type=int)
    parser.add_argument("--batch", type=int, help="streams per step (per process)")
    parser.add_argument("--windows-per-step", type=int, help="consecutive windows per stream per optimiser step")
    parser.add_argument("--lr", type=float)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--resume", action="store_true", help="continue from RUN_DIR/last.pt")
    parser.add_argument("--no-magnetometer", dest="magnetometer", action="store_false", help="6 channels, no field derivative")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s", stream=sys.stderr)
    if not args.resume and (args.out / "last.pt").exists():
        log.error("%s already holds a run; pass --resume to continue it or choose another --out", args.out)
        return 2
    try:
        Trainer(args).run()
    except DataError as exc:
        log.error("%s", exc)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
