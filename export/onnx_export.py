"""``neurit-export``: a training checkpoint to a self-contained, verified model bundle.

    neurit-export CHECKPOINT --out BUNDLE_DIR [--int8] [--ir-version N] [--data DIR]
    neurit-export --rescore BUNDLE_DIR --data DIR [--covariance-from SPLIT_DIR ...]
    neurit-export --add-probe BUNDLE_DIR --data DIR

Writes ``model.onnx`` (one file, weights inside, metadata in the model) with inputs
``imu`` (1, L, C) and ``state`` and outputs ``velocity`` (1, L, 2) and ``next_state``
(a network without a state has ``imu`` and ``velocity`` only), and ``manifest.json``.
TF-BRT also gets the same step as three stages (``edge.inference.bundle``): ``state_keys.onnx``
(state -> its keys and values), ``velocity.onnx`` (the window and the state's keys and
values -> velocity and the tokens' keys and values) and ``state.onnx`` (-> the next state
and its keys and values), so the runtime publishes the pose before it computes the next
state. Every export is verified: at least 30
consecutive windows of a real recording stream through PyTorch and onnxruntime with the
state fed back each time, through the whole graph and through the stages; the largest
absolute difference goes into the manifest and fp32 must stay under 1e-4. With
``--int8`` (dynamic quantisation with unsigned 8-bit weights, which moved velocities
least) the change against fp32 is recorded instead. With the dataset at hand, the
bundle is scored on its validation and test splits through the runtime and the one
evaluation path (``edge.offline.evaluation``), and the metrics recorded, with the covariance model
fitted on the validation split and its calibration on every split (``export.covariance``);
``--rescore`` does only that, for a bundle made before the evaluation changed
(``model.onnx`` is untouched; a bundle sealed before probes gets one from its graph).
The manifest's ``probe`` (``edge.inference.bundle``) holds the first three verification
windows and what the bundle's own graph computes for them, which every start checks;
``--add-probe`` seals one into a bundle made before probes, from its own graph.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import logging
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from edge.inference.bundle import (BUNDLE_FORMAT, MANIFEST_FILE, MODEL_FILE, NEXT, STAGE_NAMES, Bundle, BundleError, Probe, load_bundle, sha256_file,
                                  write_manifest)
from edge.offline.evaluation import evaluate_dataset
from edge.tracking.features import FeatureSpec, sample_features
from edge.inference.runtime import VelocityModel, session_options
from edge.tracking.windowing import window_starts
from export.architectures import build_network, config_from_dict
from export.covariance import covariance_report, fit_covariance
from export.model import STATE_KEYS_NAMES, TOKEN_KEYS_NAMES, StateKeysStage, StateStage, StepModule, VelocityStage, parameter_count
from firmware_io.recording import SPLITS, list_sequences, read_recording, read_split, wire_samples
from firmware_io.logs import exit_status, setup_logging

log = logging.getLogger("neurit-export")

EVALUATED_SPLITS = ("val", "test-seen", "test-unseen")
FP32_TOLERANCE = 1e-4
MIN_VERIFY_WINDOWS = 30
PROBE_WINDOWS = 3  # from the initial state: the state's update is proven too
OPSET = 17


class ExportError(RuntimeError):
    pass


def load_checkpoint(path: Path) -> tuple[nn.Module, FeatureSpec, dict]:
    ckpt = torch.load(path, map_location="cpu", weights_only=False)
    model = build_network(config_from_dict(ckpt.get("architecture", "tfbrt"), ckpt["model_config"]))
    model.load_state_dict(ckpt["model"])
    model.eval()
    return model, FeatureSpec.from_dict(ckpt["feature_spec"]), ckpt


# What ``neurit-train --init`` reads, and the provenance behind it; no optimiser, scheduler
# or random state (the Adam moments alone are twice the weights).
FINE_TUNING_KEYS = ("model", "architecture", "model_config", "config_name", "train_config", "feature_spec", "epoch", "steps",
                    "train_seconds", "best_val_ate_m", "data", "init", "command")


def write_fine_tuning_checkpoint(checkpoint: Path, out: Path) -> Path:
    """The checkpoint's weights and what they were trained as, to ship beside a bundle for ``--init``."""
    ckpt = torch.load(checkpoint, map_location="cpu", weights_only=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.save({key: ckpt[key] for key in FINE_TUNING_KEYS if key in ckpt}, out)
    return out


def has_stages(model: nn.Module) -> bool:
    return hasattr(model, "velocity_stage") and model.initial_state(1) is not None


def export_onnx(model: nn.Module, path: Path, ir_version: int | None, exporter: str = "torchscript", stage: str | None = None) -> None:
    """Write the step graph, or one ``stage`` of it. The TorchScript exporter gives opset
    17 / IR 8, which older board images load; the dynamo exporter (opset 18, IR 10) is
    there for torch releases that drop the former. Either way the caller verifies the
    result numerically."""
    cfg = model.cfg
    imu = torch.zeros(1, cfg.window, cfg.channels)
    state = model.initial_state(1)
    # The exporter restores the wrapper's training flag afterwards, recursively: a fresh
    # wrapper would switch dropout back on in the model. Keep it in eval mode throughout.
    if stage is None:
        graph = StepModule(model).eval()
        if state is None:
            inputs, names = (imu,), {"input_names": ["imu"], "output_names": ["velocity"]}
        else:
            inputs, names = (imu, state), {"input_names": ["imu", "state"], "output_names": ["velocity", "next_state"]}
    elif stage == "state_keys":
        graph = StateKeysStage(model).eval()
        inputs, names = (state,), {"input_names": ["state"], "output_names": list(STATE_KEYS_NAMES)}
    elif stage == "velocity":
        graph = VelocityStage(model).eval()
        with torch.no_grad():
            state_kv = model.recurrent.state_keys(state)
        inputs, names = (imu, *state_kv), {"input_names": ["imu", *STATE_KEYS_NAMES], "output_names": ["velocity", *TOKEN_KEYS_NAMES]}
    elif stage == "state":
        graph = StateStage(model).eval()
        with torch.no_grad():
            state_kv = model.recurrent.state_keys(state)
            _, token_kv = model.velocity_stage(imu, state_kv)
        inputs = (state, *state_kv, *token_kv)
        names = {"input_names": ["state", *STATE_KEYS_NAMES, *TOKEN_KEYS_NAMES],
                 "output_names": ["next_state", *(NEXT + name for name in STATE_KEYS_NAMES)]}
    else:
        raise ExportError(f"stage {stage!r}: expected one of {', '.join(STAGE_NAMES)}")
    with torch.no_grad():
        if exporter == "torchscript":
            torch.onnx.export(graph, inputs, str(path), opset_version=OPSET, dynamo=False, **names)
        elif exporter == "dynamo":
            torch.onnx.export(graph, inputs, str(path), dynamo=True, external_data=False, **names)
        else:
            raise ExportError(f"exporter {exporter!r}: expected torchscript or dynamo")
    model.eval()
    proto = onnx.load(str(path))
    if ir_version is not None:
        if ir_version > proto.ir_version:
            raise ExportError(f"--ir-version {ir_version} is above the exported IR {proto.ir_version}; it only lowers")
        proto.ir_version = ir_version
    onnx.checker.check_model(proto)
    onnx.save(proto, str(path))


def set_metadata(path: Path, metadata: dict[str, str]) -> None:
    proto = onnx.load(str(path))
    del proto.metadata_props[:]
    for key, value in metadata.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = key, value
    onnx.save(proto, str(path))


def quantise_int8(src: Path, dst: Path) -> None:
    """Dynamic quantisation of the matrix products with unsigned 8-bit weights: on CPUs
    without VNNI signed weights (QInt8) moved the velocities several times more than
    unsigned ones (``benchmarks.step_latency`` compares them, and static int8, on every run)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    quantize_dynamic(str(src), str(dst), weight_type=QuantType.QUInt8)


def recording_windows(recording_dir: Path, spec: FeatureSpec) -> np.ndarray:
    """A real recording's consecutive normalised windows (W, L, C), as the daemon forms them."""
    features, _ = sample_features(wire_samples(read_recording(recording_dir)), spec)
    return np.stack([features[s : s + spec.window] for s in window_starts(len(features), spec.window)])


def verification_windows(recording_dir: Path, spec: FeatureSpec, count: int) -> np.ndarray:
    """The first ``count`` of ``recording_windows``."""
    windows = recording_windows(recording_dir, spec)
    if len(windows) < count:
        raise ExportError(f"{recording_dir} holds {len(windows)} windows; verification needs {count}")
    return windows[:count]


def stream_torch(model: nn.Module, windows: np.ndarray) -> np.ndarray:
    state = model.initial_state(1)
    out = []
    with torch.no_grad():
        for w in windows:
            v, state = model.step(torch.from_numpy(w[None]), state)
            out.append(v[0].numpy())
    return np.stack(out)


def cpu_session(path: Path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), session_options(1), providers=["CPUExecutionProvider"])


def stream_onnx(path: Path, windows: np.ndarray, state_shape: tuple[int, ...] | None) -> np.ndarray:
    """The graph stepped window by window, the state fed back (when it has one)."""
    session = cpu_session(path)
    state = np.zeros(state_shape, dtype=np.float32) if state_shape else None
    out = []
    for w in windows:
        feed = {"imu": w[None].astype(np.float32)}
        if state is None:
            (v,) = session.run(["velocity"], feed)
        else:
            v, state = session.run(["velocity", "next_state"], feed | {"state": state})
        out.append(v[0])
    return np.stack(out)


class StagedGraphs:
    """A TF-BRT export's three stage graphs stepped on the caller's thread, as the runtime
    steps them: the state's keys once, then per window ``velocity`` and ``advance``, the next
    state and its keys fed back. Verification streams through it; the latency benchmark
    times its two halves."""

    def __init__(self, paths: dict[str, Path], state_shape: tuple[int, ...], options: ort.SessionOptions | None = None) -> None:
        keys, self.velocity_stage, self.state_stage = (
            ort.InferenceSession(str(paths[name]), options or session_options(1), providers=["CPUExecutionProvider"]) for name in STAGE_NAMES)
        self.state = np.zeros(state_shape, dtype=np.float32)
        self.state_kv = dict(zip(STATE_KEYS_NAMES, keys.run(list(STATE_KEYS_NAMES), {"state": self.state})))
        self.token_kv: dict[str, np.ndarray] = {}

    def velocity(self, window: np.ndarray) -> np.ndarray:
        """Velocity (L, 2) of one window (L, C); ``advance`` must follow before the next."""
        v, *token_kv = self.velocity_stage.run(["velocity", *TOKEN_KEYS_NAMES], {"imu": window[None].astype(np.float32)} | self.state_kv)
        self.token_kv = dict(zip(TOKEN_KEYS_NAMES, token_kv))
        return v[0]

    def advance(self) -> None:
        self.state, *next_kv = self.state_stage.run(["next_state", *(NEXT + name for name in STATE_KEYS_NAMES)],
                                                    {"state": self.state} | self.state_kv | self.token_kv)
        self.state_kv = dict(zip(STATE_KEYS_NAMES, next_kv))


def stream_stages(paths: dict[str, Path], windows: np.ndarray, state_shape: tuple[int, ...]) -> np.ndarray:
    """The three stages stepped window by window, as the runtime runs them."""
    graphs = StagedGraphs(paths, state_shape)
    out = []
    for w in windows:
        out.append(graphs.velocity(w))
        graphs.advance()
    return np.stack(out)


def graph_shapes(path: Path) -> tuple[dict, dict]:
    """The inputs' and outputs' shapes of an ONNX file, in the manifest's form."""
    graph = onnx.load(str(path)).graph

    def shapes(values) -> dict:
        return {v.name: {"shape": [d.dim_value for d in v.type.tensor_type.shape.dim], "dtype": "float32"} for v in values}

    return shapes(graph.input), shapes(graph.output)


def find_verify_recording(data: Path | None, ckpt: dict) -> Path:
    roots = [p for p in (data, Path(ckpt.get("data", {}).get("root", ""))) if p]
    for root in roots:
        for split in ("val", "test-seen", "train"):
            sequences = list_sequences(root, split)
            if sequences:
                return sequences[0]
    raise ExportError("no recording to verify the export against: pass --verify-recording SEQ_DIR or --data DIR")


def manifest_for(model: nn.Module, spec: FeatureSpec, ckpt: dict, checkpoint: Path) -> dict:
    cfg = model.cfg
    state = model.initial_state(1)
    state_shape = list(state.shape) if state is not None else None
    inputs = {"imu": {"shape": [1, cfg.window, cfg.channels], "dtype": "float32"}}
    outputs = {"velocity": {"shape": [1, cfg.window, 2], "dtype": "float32", "unit": "m/s, navigation frame"}}
    states = []
    if state_shape:
        inputs["state"] = {"shape": state_shape, "dtype": "float32"}
        outputs["next_state"] = {"shape": state_shape, "dtype": "float32"}
        states = [{"input": "state", "output": "next_state", "shape": state_shape, "initial": "zeros"}]
    return {
        "format": BUNDLE_FORMAT,
        "model": {"file": MODEL_FILE, "sha256": None, "bytes": None, "opset": None, "ir_version": None, "precision": "fp32"},
        "window": cfg.window,
        "rate_hz": spec.rate_hz,
        "channels": list(spec.channels),
        "features": spec.to_dict(),
        "imu_input": "imu",
        "velocity_output": "velocity",
        "inputs": inputs,
        "outputs": outputs,
        "state": states,
        "architecture": cfg.architecture,
        "model_config": cfg.to_dict(),
        "parameters": parameter_count(model),
        "training": {
            "command": ckpt.get("command"),
            "checkpoint": checkpoint.name,
            "config": ckpt.get("config_name"),
            "epoch": ckpt.get("epoch"),
            "train_seconds": ckpt.get("train_seconds"),
            "train_config": ckpt.get("train_config"),
            "data": ckpt.get("data"),
            "val_metrics": ckpt.get("val_metrics"),
        },
        "metrics": {"val": ckpt.get("val_metrics")},
        "exported": {
            "utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
            "torch": torch.__version__, "onnx": onnx.__version__, "onnxruntime": ort.__version__,
        },
    }


def export_bundle(checkpoint: Path, out: Path, int8: bool = False, ir_version: int | None = None, data: Path | None = None,
                  verify_recording: Path | None = None, verify_windows: int = MIN_VERIFY_WINDOWS, test_metrics: bool = True,
                  exporter: str = "torchscript") -> dict:
    if out.exists() and any(out.iterdir()):
        raise ExportError(f"{out} is not empty; refusing to overwrite a bundle")
    if verify_windows < MIN_VERIFY_WINDOWS:
        raise ExportError(f"verification needs at least {MIN_VERIFY_WINDOWS} windows")
    model, spec, ckpt = load_checkpoint(checkpoint)
    manifest = manifest_for(model, spec, ckpt, checkpoint)
    recording = verify_recording or find_verify_recording(data, ckpt)
    windows = verification_windows(recording, spec, verify_windows)
    state_shape = tuple(manifest["state"][0]["shape"]) if manifest["state"] else None
    with tempfile.TemporaryDirectory() as tmp:
        fp32 = Path(tmp) / "fp32.onnx"
        export_onnx(model, fp32, ir_version, exporter)
        reference = stream_torch(model, windows)
        fp32_out = stream_onnx(fp32, windows, state_shape)
        diff = float(np.max(np.abs(fp32_out - reference)))
        verification = {"recording": str(recording), "windows": int(len(windows)), "fp32_max_abs_diff": diff, "tolerance": FP32_TOLERANCE}
        if not diff < FP32_TOLERANCE:
            raise ExportError(f"ONNX and PyTorch differ by {diff:.2e} over {len(windows)} streamed windows (limit {FP32_TOLERANCE:g})")
        finals = {MODEL_FILE: fp32}
        stages = {}
        if has_stages(model):
            stages = {name: Path(tmp) / f"{name}.fp32.onnx" for name in STAGE_NAMES}
            for name, path in stages.items():
                export_onnx(model, path, ir_version, exporter, stage=name)
            staged_diff = float(np.max(np.abs(stream_stages(stages, windows, state_shape) - reference)))
            verification["stages_fp32_max_abs_diff"] = staged_diff
            if not staged_diff < FP32_TOLERANCE:
                raise ExportError(f"the ONNX stages and PyTorch differ by {staged_diff:.2e} over {len(windows)} streamed windows")
            finals |= {f"{name}.onnx": path for name, path in stages.items()}
        if int8:
            finals = {file: quantised(path) for file, path in finals.items()}
            int8_out = stream_onnx(finals[MODEL_FILE], windows, state_shape)
            verification["int8_max_abs_diff_vs_fp32"] = float(np.max(np.abs(int8_out - fp32_out)))
            verification["int8_rms_diff_vs_fp32_mps"] = float(np.sqrt(np.mean((int8_out - fp32_out) ** 2)))
            if stages:
                staged = stream_stages({name: finals[f"{name}.onnx"] for name in STAGE_NAMES}, windows, state_shape)
                verification["stages_int8_max_abs_diff_vs_fp32"] = float(np.max(np.abs(staged - fp32_out)))
            manifest["model"]["precision"] = "int8-dynamic"
        manifest["verification"] = verification
        probe = windows[:PROBE_WINDOWS]
        manifest["probe"] = Probe(probe, stream_onnx(finals[MODEL_FILE], probe, state_shape)).to_dict()
        proto = onnx.load(str(finals[MODEL_FILE]))
        manifest["model"]["ir_version"] = proto.ir_version
        manifest["model"]["opset"] = max(o.version for o in proto.opset_import if o.domain in ("", "ai.onnx"))
        for path in finals.values():
            set_metadata(path, {
                "neurit.format": BUNDLE_FORMAT,
                "neurit.features": json.dumps(spec.to_dict()),
                "neurit.state": json.dumps(manifest["state"]),
                "neurit.window": str(spec.window),
                "neurit.rate_hz": str(spec.rate_hz),
            })
        staging = Path(tempfile.mkdtemp(dir=out.parent if out.parent.exists() else None, prefix=".bundle-"))
        try:
            for file, path in finals.items():
                shutil.copy(path, staging / file)
            manifest["model"]["sha256"] = sha256_file(staging / MODEL_FILE)
            manifest["model"]["bytes"] = (staging / MODEL_FILE).stat().st_size
            if stages:
                manifest["stages"] = {name: stage_entry(staging / f"{name}.onnx") for name in STAGE_NAMES}
            write_manifest(staging, manifest)
            if test_metrics:
                manifest.update(score_bundle(staging, data or Path(ckpt.get("data", {}).get("root", ""))))
                write_manifest(staging, manifest)
            load_bundle(staging)
            if out.exists():
                out.rmdir()
            out.parent.mkdir(parents=True, exist_ok=True)
            staging.rename(out)
        finally:
            if staging.exists():
                shutil.rmtree(staging)
    log.info("bundle %s: %s, max |onnx - torch| = %.2e over %d windows", out, manifest["model"]["precision"], diff, len(windows))
    return manifest


def quantised(path: Path) -> Path:
    target = path.with_name(path.stem + ".int8.onnx")
    quantise_int8(path, target)
    return target


def stage_entry(path: Path) -> dict:
    inputs, outputs = graph_shapes(path)
    return {"file": path.name, "sha256": sha256_file(path), "bytes": path.stat().st_size, "inputs": inputs, "outputs": outputs}


def score_bundle(bundle_dir: Path, data: Path, covariance_from: list[Path] | None = None) -> dict:
    """Mean and per-sequence metrics of the bundle on each split of ``data`` it was not
    trained on, through the runtime and ``edge.offline.evaluation``: the numbers the README shows.
    Also the covariance model, fitted on the split directories ``covariance_from`` (default:
    ``data``'s validation split; recordings the model never trained on), and its calibration
    there and on every split of ``data``. Keys ``metrics`` and, where fitted, ``covariance``;
    empty without data."""
    if not data or not data.is_dir():
        return {}
    model, results = None, {}
    for split in EVALUATED_SPLITS:
        recordings = read_split(data, split)
        if not recordings:
            continue
        model = model or VelocityModel(load_bundle(bundle_dir))
        results[split] = evaluate_dataset(model, recordings)
        log.info("%s: ATE %.2f m, RTE %.2f m over %d sequences", split, results[split].mean["ate_m"],
                 results[split].mean["rte_m"], len(recordings))
    if not results:
        return {}
    report = {"metrics": {split: result.to_dict() for split, result in results.items()}}
    if covariance_from:
        fitted = []
        for split_dir in covariance_from:
            if split_dir.name not in SPLITS:
                raise ExportError(f"--covariance-from {split_dir}: not a split directory (DATASET/{'|'.join(SPLITS)})")
            recordings = read_split(split_dir.parent, split_dir.name)
            if not recordings:
                raise ExportError(f"--covariance-from {split_dir}: no recordings there")
            fitted += evaluate_dataset(model, recordings).sequences
        where, tests = [str(p) for p in covariance_from], {split: r.sequences for split, r in results.items()}
    elif "val" in results:
        fitted, where = results["val"].sequences, ["val"]
        tests = {split: r.sequences for split, r in results.items() if split != "val"}
    if covariance_from or "val" in results:
        report["covariance"] = covariance_report(fit_covariance(fitted), where, fitted, tests)
        for split, shares in report["covariance"]["calibration"].items():
            log.info("%s: covariance calibration: %.0f %% within 1 sigma, %.0f %% within 2 sigma (goal 68, 95)", split,
                     100 * shares["position"]["within_1_sigma"], 100 * shares["position"]["within_2_sigma"])
    return report


def graph_probe(bundle: Bundle, data: Path) -> dict:
    """The probe of a bundle sealed before probes: the first windows of ``data``'s first
    validation (or test, or training) recording and what the bundle's own graph gives."""
    windows = verification_windows(find_verify_recording(data, {}), bundle.features, PROBE_WINDOWS)
    model = VelocityModel(bundle)
    return Probe(windows, np.stack([model.step(w) for w in windows])).to_dict()


def add_probe(bundle_dir: Path, data: Path) -> None:
    """Seal a probe into a bundle that has none, nothing else changed."""
    bundle = load_bundle(bundle_dir)
    if bundle.probe is not None:
        raise ExportError(f"{bundle_dir} already carries a probe")
    manifest = json.loads((bundle_dir / MANIFEST_FILE).read_text())
    manifest["probe"] = graph_probe(bundle, data)
    write_manifest(bundle_dir, manifest)
    load_bundle(bundle_dir)
    log.info("%s: probe of %d windows sealed", bundle_dir, PROBE_WINDOWS)


def rescore(bundle_dir: Path, data: Path, covariance_from: list[Path] | None = None) -> dict:
    """Replace a bundle's manifest metrics and covariance with a fresh evaluation; the model
    is not touched. A bundle sealed before probes existed gets one, from its own graph."""
    bundle = load_bundle(bundle_dir)
    report = score_bundle(bundle_dir, data, covariance_from)
    if not report:
        raise ExportError(f"{data} holds none of the splits {', '.join(EVALUATED_SPLITS)}")
    manifest_path = bundle_dir / MANIFEST_FILE
    manifest = json.loads(manifest_path.read_text())
    manifest.update(report)
    if bundle.probe is None:
        manifest["probe"] = graph_probe(bundle, data)
    manifest["metrics_scored"] = {"utc": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"), "data": str(data)}
    write_manifest(bundle_dir, manifest)
    return report


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="neurit-export", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, nargs="?")
    parser.add_argument("--out", type=Path)
    parser.add_argument("--rescore", type=Path, metavar="BUNDLE_DIR", help="only score an existing bundle on --data")
    parser.add_argument("--add-probe", type=Path, metavar="BUNDLE_DIR",
                        help="only seal a probe (windows of --data and what the bundle's graph gives) into a bundle without one")
    parser.add_argument("--int8", action="store_true", help="dynamic int8 quantisation of the weights")
    parser.add_argument("--ir-version", type=int, help="lower the ONNX IR version for older onnxruntime builds")
    parser.add_argument("--data", type=Path, help="dataset root (default: the one the checkpoint was trained on)")
    parser.add_argument("--verify-recording", type=Path, help="sequence directory to verify the export with")
    parser.add_argument("--verify-windows", type=int, default=MIN_VERIFY_WINDOWS)
    parser.add_argument("--no-test-metrics", action="store_true", help="skip scoring the bundle on the dataset's splits")
    parser.add_argument("--covariance-from", type=Path, action="append", metavar="SPLIT_DIR",
                        help="fit the pose covariance on this split directory of recordings the model never trained on "
                             "(repeatable; default: the dataset's val split)")
    parser.add_argument("--exporter", choices=("torchscript", "dynamo"), default="torchscript")
    parser.add_argument("--fine-tuning-checkpoint", type=Path, metavar="PATH",
                        help="also write the checkpoint's weights, without optimiser state, for neurit-train --init")
    args = parser.parse_args(argv)
    setup_logging()
    if args.add_probe:
        if args.checkpoint or args.out or args.rescore or not args.data:
            parser.error("--add-probe BUNDLE_DIR takes --data DIR and nothing else")
        return exit_status(lambda: add_probe(args.add_probe, args.data), {ExportError: 2, BundleError: 2}, log)
    if args.rescore:
        if args.checkpoint or args.out or not args.data:
            parser.error("--rescore BUNDLE_DIR takes --data DIR and no checkpoint or --out")
        return exit_status(lambda: rescore(args.rescore, args.data, args.covariance_from), {ExportError: 2, BundleError: 2}, log)
    if not args.checkpoint or not args.out:
        parser.error("a CHECKPOINT and --out BUNDLE_DIR are required")
    if not args.checkpoint.is_file():
        log.error("checkpoint %s does not exist", args.checkpoint)
        return 2

    def export() -> None:
        export_bundle(args.checkpoint, args.out, args.int8, args.ir_version, args.data, args.verify_recording,
                      args.verify_windows, not args.no_test_metrics, args.exporter)
        if args.fine_tuning_checkpoint is not None:
            log.info("wrote %s", write_fine_tuning_checkpoint(args.checkpoint, args.fine_tuning_checkpoint))

    return exit_status(export, {ExportError: 2}, log)


if __name__ == "__main__":
    sys.exit(main())
