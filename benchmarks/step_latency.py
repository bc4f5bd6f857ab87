"""The model step on one core: PyTorch eager, onnxruntime fp32 and int8, against the hardware's floor.

    python -m benchmarks.step_latency [--checkpoint RUN/best.pt] [--data DIR] [--windows 300] [--no-write]
    neurit-bench latency ...

Every case steps the same windows with its state fed back, one thread, and the cases take
turns window by window, so that a noisy machine slows them all alike. The cases, each a
change against the one before:

1. ``eager_before``: PyTorch eager, TF-BRT as shipped before issue 12 (64-dimensional
   heads in the conformer's self-attention too);
2. ``onnx_before``: the same network exported to one ONNX graph, the daemon's session;
3. ``onnx_heads16``: conformer heads of d_model / heads, as the research code;
4. ``onnx_staged``: the same graph as the bundle's stages (``edge.inference.bundle``); time to
   velocity is the velocity stage, the whole step with the state stage, which also derives
   the next state's keys and values;
5. ``onnx_flushed``: the same stages in the runtime's sessions, which flush denormals to
   zero (the causal mask's exp underflows into them); the cases before it run on threads
   that honour denormals, as the runtime did before (PyTorch on one, onnxruntime on
   another: eager steps between them sped the honoured sessions up by ~0.4 ms), and each
   case records which it had;
6. ``int8_quint8`` and ``int8_qint8``: the staged graphs with dynamic int8 matrix products,
   unsigned and signed weights (``--int8`` exports the first), denormals flushed;
7. ``int8_static``: the staged graphs with static int8 (quantise and dequantise pairs,
   per-channel signed weights, unsigned activations, their ranges calibrated on windows
   other than the timed ones: the validation split's first recording, else noise);
plus ``eager_heads16``, PyTorch eager of the network being shipped. With ``--research
CHECKOUT``, ``research_export``: the paper's research TF-BRT exported from that checkout
(``benchmarks.research_export``) and stepped in plain onnxruntime with the same session
options, its step against ours (``onnx_flushed``) the ratio issue 32 sets a goal for. With ``--previous
BUNDLE`` two more cases are stepped as the daemon steps a model, on a model-step thread
(time to velocity: until that thread hands the velocity back): ``runtime``, ``--bundle``
(default ``models/default``) in this runtime, and ``previous_bundle``, an earlier export
as the runtime of its day ran it (a bundle of the earlier two-stage form: the velocity
stage took the state, and the state stage ran on a thread of its own), to show what a
re-export and the runtime around it bought.

The trained network is ``--checkpoint``'s (the ``before`` cases then have its shape
with fresh weights); without one every case has fresh weights. The windows are
``--data``'s first unseen test recording (normalised as ``--checkpoint``'s features, else
as ``--bundle``'s), else Gaussian noise: how many scores the causal mask pushes into
denormals depends on the weights and the data. Every int8 case also reports how far its
velocities move from the fp32 stages' over the timed windows, and so do the same three int8
forms of ``--bundle``'s own (trained) stages over its windows. Each case reports its FLOPs
per window (MatMul, Gemm, Conv and Einsum in the graph), the floor those FLOPs set at this
core's fp32 GEMM throughput (a 1024-cube MatMul in onnxruntime, stepped in turn with the
cases, at its median as they are compared at theirs; the best step against the floor at the
GEMM's best too), and the share of that throughput it reaches. With
``--data`` and ``--checkpoint`` the fp32 and int8 bundles are also scored on the
dataset's validation and test splits, so an int8 bundle's ATE change is reported beside
its speed. The pipeline around the model has its own measure: ``neurit-edge profile``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import numpy as np
import onnx
import onnxruntime as ort
import torch
from onnx import helper, numpy_helper
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_dynamic, quantize_static
from onnxruntime.quantization.shape_inference import quant_pre_process

from benchmarks.report import write_result
from benchmarks.research_export import checkout_commit, export_research
from edge.service.process import memory_mb
from edge.offline.profile import percentiles_ms
from edge.inference.bundle import MANIFEST_FILE, STAGE_NAMES, load_bundle
from edge.tracking.features import FeatureSpec
from edge.inference.runtime import VelocityModel, session_options
from export.model import CONFIGS, TFBRT, TFBRTConfig
from export.onnx_export import StagedGraphs, export_bundle, export_onnx, load_checkpoint, quantise_int8, recording_windows, score_bundle, stream_stages
from firmware_io.logs import setup_logging

log = logging.getLogger(__name__)

GOALS = {
    "cpu_ms_per_window": 11.0,
    "vs_research": 0.62,  # the paper's research TF-BRT exported (--research): issue 32
    "vs_before": 0.66,  # issue 12's stand-in for 0.62 x the research export, which ran 1.07 x our shipped model
    "vs_floor": 1.15,
    "to_velocity_share": 0.6,
    "p99_over_p50": 1.3,
}
CALIBRATION_WINDOWS = 60  # the static int8 case's ranges


class GemmStepper:
    """The floor's measure, stepped with the cases: a ``size``-cube fp32 MatMul in onnxruntime
    on one thread, so that the GEMM throughput the FLOPs are set against is this run's, under
    the same load as the steps (a throughput taken once beforehand swings with the host)."""

    def __init__(self, size: int = 1024) -> None:
        a = helper.make_tensor_value_info("a", onnx.TensorProto.FLOAT, [size, size])
        b = numpy_helper.from_array(np.random.default_rng(0).standard_normal((size, size)).astype(np.float32), "b")
        graph = helper.make_graph([helper.make_node("MatMul", ["a", "b"], ["c"])], "gemm", [a],
                                  [helper.make_tensor_value_info("c", onnx.TensorProto.FLOAT, [size, size])], [b])
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
        model.ir_version = 8
        self.session = ort.InferenceSession(model.SerializeToString(), session_options(1), providers=["CPUExecutionProvider"])
        self.x = np.random.default_rng(1).standard_normal((size, size)).astype(np.float32)
        self.flops = 2.0 * size**3

    def velocity(self, window: np.ndarray) -> None:
        self.session.run(None, {"a": self.x})

    def rest(self) -> None:
        pass


def _timed(fn: Callable) -> float:
    started = time.perf_counter()
    fn()
    return time.perf_counter() - started


def graph_flops(path: Path) -> float:
    """Multiply-adds x 2 of the graph's MatMul, Gemm and Conv nodes (and their int8 forms),
    from the shapes of one real run: the exported graphs reshape through computed shapes
    that static shape inference leaves unknown."""
    model = onnx.load(str(path))
    weights = {t.name: list(t.dims) for t in model.graph.initializer}
    counted = [n for n in model.graph.node if n.op_type in ("MatMul", "Gemm", "Conv", "MatMulInteger", "DynamicQuantizeMatMul", "Einsum")]
    probes = {name for n in counted for name in (n.input[0], n.input[1], n.output[0]) if name and name not in weights}
    known = {o.name for o in model.graph.output}
    model.graph.output.extend(helper.make_empty_tensor_value_info(name) for name in sorted(probes - known))
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    feed = {i.name: np.zeros(i.shape, dtype=np.float32) for i in session.get_inputs()}
    names = [o.name for o in session.get_outputs()]
    shapes = dict(zip(names, (list(v.shape) for v in session.run(names, feed)))) | weights
    flops = 0.0
    for node in counted:
        if node.op_type == "Einsum":  # the research export's products: every index's extent, multiplied
            flops += einsum_flops(next(a.s.decode() for a in node.attribute if a.name == "equation"),
                                  [shapes[name] for name in node.input])
            continue
        b, out = shapes[node.input[1]], shapes[node.output[0]]
        if node.op_type == "Conv":
            flops += 2.0 * float(np.prod(out)) * float(np.prod(b[1:]))
            continue
        transposed = node.op_type == "Gemm" and any(attr.name == "transB" and attr.i for attr in node.attribute)
        k = b[-1] if transposed else (b[-2] if len(b) > 1 else b[0])
        flops += 2.0 * float(np.prod(out)) * k
    return flops


def einsum_flops(equation: str, shapes: list[list[int]]) -> float:
    """2 x the multiply-adds of an explicit Einsum (``"bhid,bhjd->bhij"``): the product of
    every index's extent. Broadcast (``...``) indices are left out (none in the graphs here)."""
    extent: dict[str, int] = {}
    for operand, shape in zip(equation.replace(" ", "").split("->")[0].split(","), shapes):
        letters = operand.replace("...", "")
        for letter, size in zip(letters, shape[len(shape) - len(letters):]):
            extent[letter] = max(extent.get(letter, 1), size)
    return 2.0 * float(np.prod(list(extent.values())))


class OnnxStepper:
    """One graph, or the stages run one after the other, with the state fed back."""

    def __init__(self, paths: dict[str, Path], state_shape: tuple[int, ...], flush_denormals: bool = True) -> None:
        options = session_options(1, flush_denormals)
        if "model" in paths:
            self.session = ort.InferenceSession(str(paths["model"]), options, providers=["CPUExecutionProvider"])
            self.state = np.zeros(state_shape, dtype=np.float32)
            self.staged = None
        else:
            self.staged = StagedGraphs(paths, state_shape, options)

    def velocity(self, window: np.ndarray) -> None:
        if self.staged is None:
            _, self.state = self.session.run(["velocity", "next_state"], {"imu": window[None], "state": self.state})
        else:
            self.staged.velocity(window)

    def rest(self) -> None:
        if self.staged is not None:
            self.staged.advance()


class DaemonStepper:
    """A model stepped as the daemon steps it: on a model-step thread of its own."""

    def __init__(self, make_model: Callable[[ThreadPoolExecutor], object], per_window_graphs: list[Path]) -> None:
        self.worker = ThreadPoolExecutor(1, thread_name_prefix="model-step")
        self.model = make_model(self.worker)
        self.per_window_graphs = per_window_graphs

    @classmethod
    def of_bundle(cls, bundle_dir: Path) -> "DaemonStepper":
        """This runtime on a bundle, its state stage on the model-step thread (``edge.service.daemon``)."""
        bundle = load_bundle(bundle_dir)
        graphs = [bundle.staged.velocity.path, bundle.staged.state.path] if bundle.staged else [bundle.model_path]
        return cls(lambda worker: VelocityModel(bundle, state_worker=worker), graphs)

    @classmethod
    def of_previous(cls, bundle_dir: Path) -> "DaemonStepper":
        """A bundle of the earlier two-stage form as that runtime ran it; a bundle of today's
        form as this runtime does."""
        stages = json.loads((bundle_dir / MANIFEST_FILE).read_text()).get("stages", {})
        if sorted(stages) != ["state", "velocity"]:
            return cls.of_bundle(bundle_dir)
        paths = [bundle_dir / stages[name]["file"] for name in ("velocity", "state")]
        return cls(lambda worker: TwoStageModel(*paths), paths)

    def velocity(self, window: np.ndarray) -> None:
        self.worker.submit(self.model.step, window).result()

    def rest(self) -> None:
        self.model.wait_state()


class TwoStageModel:
    """The earlier two-stage step (5dc0d93 and before): the velocity stage takes the window
    and the state and hands over the state's norm, keys and values and the tokens'; the
    state stage runs on a thread of its own."""

    def __init__(self, velocity_path: Path, state_path: Path) -> None:
        self.velocity_stage, self.state_stage = (ort.InferenceSession(str(p), session_options(1), providers=["CPUExecutionProvider"])
                                                 for p in (velocity_path, state_path))
        self.handoff = [o.name for o in self.velocity_stage.get_outputs()][1:]
        self.state = np.zeros(next(i.shape for i in self.velocity_stage.get_inputs() if i.name == "state"), dtype=np.float32)
        self.worker = ThreadPoolExecutor(1, thread_name_prefix="state-stage")
        self.pending = None

    def step(self, window: np.ndarray) -> np.ndarray:
        self.wait_state()
        velocity, *handoff = self.velocity_stage.run(None, {"imu": window[None], "state": self.state})
        self.pending = self.worker.submit(self._advance, dict(zip(self.handoff, handoff)))
        return velocity[0]

    def _advance(self, handoff: dict[str, np.ndarray]) -> None:
        (self.state,) = self.state_stage.run(["next_state"], {"state": self.state} | handoff)

    def wait_state(self) -> None:
        if self.pending is not None:
            self.pending.result()
            self.pending = None


class EagerStepper:
    def __init__(self, model: TFBRT) -> None:
        self.model = model
        self.state = model.initial_state(1)

    def velocity(self, window: np.ndarray) -> None:
        with torch.no_grad():
            _, self.state = self.model.step(torch.from_numpy(window[None]), self.state)

    def rest(self) -> None:
        pass


def timed_step(stepper, window: np.ndarray) -> tuple[float, float, float]:
    """Seconds to the velocity, for the whole step, and of CPU."""
    cpu, started = time.process_time(), time.perf_counter()
    stepper.velocity(window)
    out = time.perf_counter()
    stepper.rest()
    return out - started, time.perf_counter() - started, time.process_time() - cpu


def flushes_denormals() -> bool:
    """Whether this thread's floating point flushes denormals to zero (1e-39 is one)."""
    return bool(np.float32(1e-39) * np.float32(2.0) == 0.0)


def interleaved(steppers: dict, windows: np.ndarray, warmup: int, threads: dict[str, ThreadPoolExecutor]) -> dict[str, dict]:
    """Per case: time to velocity, whole step and CPU per window, the cases taking turns;
    a case named in ``threads`` steps on that thread, the others on this one."""
    def on_its_thread(name: str, fn, *args):
        return threads[name].submit(fn, *args).result() if name in threads else fn(*args)

    times = {name: ([], [], []) for name in steppers}
    for i, window in enumerate(windows):
        for name, stepper in steppers.items():
            step = on_its_thread(name, timed_step, stepper, window)
            if i >= warmup:
                for series, seconds in zip(times[name], step):
                    series.append(seconds)
    return {name: {"to_velocity_ms": percentiles_ms(v), "model_ms": percentiles_ms(w), "cpu_ms_per_window": round(1000.0 * float(np.mean(c)), 3),
                   "denormals": "flushed" if on_its_thread(name, flushes_denormals) else "honoured"}
            for name, (v, w, c) in times.items()}


class FeedsReader(CalibrationDataReader):
    def __init__(self, feeds: list[dict[str, np.ndarray]]) -> None:
        self.feeds = iter(feeds)

    def get_next(self) -> dict[str, np.ndarray] | None:
        return next(self.feeds, None)


def stage_feeds(paths: dict[str, Path], windows: np.ndarray, state_shape: tuple[int, ...]) -> dict[str, list[dict]]:
    """Each stage's inputs as the fp32 stages meet them, streamed over ``windows``."""
    graphs = StagedGraphs(paths, state_shape)
    feeds: dict[str, list[dict]] = {name: [] for name in STAGE_NAMES}
    for window in windows:
        feeds["state_keys"].append({"state": graphs.state})
        feeds["velocity"].append({"imu": window[None].astype(np.float32)} | graphs.state_kv)
        graphs.velocity(window)
        feeds["state"].append({"state": graphs.state} | graphs.state_kv | graphs.token_kv)
        graphs.advance()
    return feeds


def quantise_static(src: Path, dst: Path, feeds: list[dict[str, np.ndarray]]) -> None:
    """Static int8 of the matrix products and convolutions, calibrated on ``feeds`` (min-max)."""
    prepared = dst.with_suffix(".prepared.onnx")
    # The exports reshape through computed shapes that symbolic inference cannot follow.
    quant_pre_process(str(src), str(prepared), skip_symbolic_shape=True)
    quantize_static(str(prepared), str(dst), FeedsReader(feeds), quant_format=QuantFormat.QDQ, per_channel=True,
                    weight_type=QuantType.QInt8, activation_type=QuantType.QUInt8, op_types_to_quantize=["MatMul", "Gemm", "Conv"],
                    extra_options={"MatMulConstBOnly": True})


def export_cases(trained: TFBRT, before: TFBRT, tmp: Path, calibration: np.ndarray) -> dict[str, dict[str, Path]]:
    paths = {"onnx_before": {"model": tmp / "before.onnx"}, "onnx_heads16": {"model": tmp / "heads16.onnx"},
             "onnx_staged": {name: tmp / f"{name}.onnx" for name in STAGE_NAMES}}
    export_onnx(before, paths["onnx_before"]["model"], None)
    export_onnx(trained, paths["onnx_heads16"]["model"], None)
    for stage, path in paths["onnx_staged"].items():
        export_onnx(trained, path, None, stage=stage)
    paths["onnx_flushed"] = dict(paths["onnx_staged"])
    state_shape = (1, trained.cfg.state_len, trained.cfg.d_model)
    return paths | int8_forms(paths["onnx_staged"], tmp, calibration, state_shape)


def int8_forms(staged: dict[str, Path], out: Path, calibration: np.ndarray, state_shape: tuple[int, ...]) -> dict[str, dict[str, Path]]:
    """The fp32 stages quantised each way the benchmark compares, written under ``out``."""
    forms: dict[str, dict[str, Path]] = {name: {} for name in ("int8_quint8", "int8_qint8", "int8_static")}
    feeds = stage_feeds(staged, calibration, state_shape)
    logging.disable(logging.INFO)  # the quantiser logs a line per tensor it leaves alone
    for stage, path in staged.items():
        forms["int8_quint8"][stage] = out / f"{stage}.int8_quint8.onnx"
        quantise_int8(path, forms["int8_quint8"][stage])  # what --int8 ships
        forms["int8_qint8"][stage] = out / f"{stage}.int8_qint8.onnx"
        quantize_dynamic(str(path), str(forms["int8_qint8"][stage]), weight_type=QuantType.QInt8)
        forms["int8_static"][stage] = out / f"{stage}.int8_static.onnx"
        quantise_static(path, forms["int8_static"][stage], feeds[stage])
    logging.disable(logging.NOTSET)
    return forms


def velocity_change_mps(reference: dict[str, Path], forms: dict[str, dict[str, Path]], windows: np.ndarray,
                        state_shape: tuple[int, ...]) -> dict[str, dict]:
    """How far each form's velocities move from the ``reference`` stages', streamed over ``windows``."""
    expected = stream_stages(reference, windows, state_shape)
    changes = {}
    for name, paths in forms.items():
        change = np.abs(stream_stages(paths, windows, state_shape) - expected)
        changes[name] = {"max": round(float(change.max()), 4), "p99": round(float(np.percentile(change, 99)), 4)}
    return changes


def int8_accuracy(checkpoint: Path, data: Path, tmp: Path) -> dict:
    """fp32 and int8 bundles of the checkpoint scored on the dataset: the ATE int8 costs."""
    scores = {}
    for name, int8 in (("fp32", False), ("int8_quint8", True)):
        export_bundle(checkpoint, tmp / name, int8=int8, data=data, test_metrics=False)
        metrics = score_bundle(tmp / name, data)["metrics"]
        scores[name] = {split: round(m["mean"]["ate_m"], 4) for split, m in metrics.items()}
    scores["ate_change_m"] = {split: round(scores["int8_quint8"][split] - scores["fp32"][split], 4) for split in scores["fp32"]}
    return scores


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(parser)
    args = parser.parse_args(argv)
    setup_logging()
    return run(args)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", type=Path, help="a trained TF-BRT (default: fresh weights of the paper preset)")
    parser.add_argument("--data", type=Path, help="windows from this dataset; with --checkpoint the fp32 and int8 bundles are also scored on it")
    parser.add_argument("--previous", type=Path, metavar="BUNDLE",
                        help="also step this earlier bundle and --bundle as the daemon steps them")
    parser.add_argument("--bundle", type=Path, default=Path("models/default"), help="the bundle the runtime case steps (with --previous); without --checkpoint its features normalise --data's windows")
    parser.add_argument("--research", type=Path, metavar="CHECKOUT",
                        help="also step the paper's research TF-BRT exported from this checkout of NeurIT-Project/NeurIT "
                             "(benchmarks.research_export: its imports must be installed)")
    parser.add_argument("--windows", type=int, default=300, help="timed windows per case")
    parser.add_argument("--warmup", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-write", action="store_true", help="print only; leave benchmarks/results alone")


def benchmark_windows(args: argparse.Namespace, spec: FeatureSpec, split: str = "test-unseen", count: int | None = None,
                      seed: int = 0) -> tuple[np.ndarray, str]:
    """``count`` windows (the timed ones and their warm-up by default) of ``split``'s first recording, else noise."""
    count = count or args.warmup + args.windows
    if args.data:
        recording = sorted((args.data / split).iterdir())[0]
        recorded = recording_windows(recording, spec)[:count]  # repeated when shorter
        return np.resize(recorded, (count, *recorded.shape[1:])).astype(np.float32), str(recording)
    return np.random.default_rng(args.seed + seed).normal(0, 1, (count, spec.window, spec.num_channels)).astype(np.float32), "Gaussian noise"


def bundle_int8_changes(args: argparse.Namespace, out: Path) -> dict[str, dict] | None:
    """The int8 forms' velocity change on ``--bundle``'s own trained stages and windows (None
    for a bundle without stages)."""
    bundle = load_bundle(args.bundle)
    if bundle.staged is None:
        return None
    out.mkdir()
    staged = {stage.name: stage.path for stage in bundle.staged.stages}
    state_shape = tuple(bundle.states[0].shape)
    windows, _ = benchmark_windows(args, bundle.features)
    calibration, _ = benchmark_windows(args, bundle.features, split="val", count=CALIBRATION_WINDOWS, seed=1)
    return velocity_change_mps(staged, int8_forms(staged, out, calibration, state_shape), windows[args.warmup:], state_shape)


def run(args: argparse.Namespace) -> int:
    torch.set_num_threads(1)
    torch.manual_seed(args.seed)
    # Started before the first session, whose options flush denormals in the threads
    # that exist from then on: these keep the hardware's default.
    eager_thread, onnx_thread = (ThreadPoolExecutor(1, thread_name_prefix="denormals-honoured") for _ in range(2))
    for thread in (eager_thread, onnx_thread):
        thread.submit(lambda: None).result()
    if args.checkpoint:
        trained, spec, _ = load_checkpoint(args.checkpoint)
    else:
        trained, spec = TFBRT(CONFIGS["paper"]).eval(), load_bundle(args.bundle).features
    cfg: TFBRTConfig = trained.cfg
    before = TFBRT(dataclasses.replace(cfg, attention_head_dim=None)).eval()
    windows, windows_from = benchmark_windows(args, spec)
    calibration, calibrated_on = benchmark_windows(args, spec, split="val", count=CALIBRATION_WINDOWS, seed=1)
    with tempfile.TemporaryDirectory(prefix="neurit-latency-") as tmp:
        paths = export_cases(trained, before, Path(tmp), calibration)
        if args.research:
            paths["research_export"] = {"model": export_research(args.research, Path(tmp) / "research.onnx")}
        state_shape = (1, cfg.state_len, cfg.d_model)
        threads = {"eager_before": eager_thread, "eager_heads16": eager_thread,
                   "onnx_before": onnx_thread, "onnx_heads16": onnx_thread, "onnx_staged": onnx_thread}
        steppers = {"eager_before": EagerStepper(before), "eager_heads16": EagerStepper(trained)}
        steppers |= {name: OnnxStepper(p, state_shape, flush_denormals=name not in threads) for name, p in paths.items()}
        # Per window: the state keys stage runs once per stream, not per window.
        flops = {name: sum(graph_flops(p) for stage, p in case.items() if stage != "state_keys") for name, case in paths.items()}
        flops |= {"eager_before": flops["onnx_before"], "eager_heads16": flops["onnx_heads16"]}
        if args.previous:
            steppers |= {"runtime": DaemonStepper.of_bundle(args.bundle), "previous_bundle": DaemonStepper.of_previous(args.previous)}
            flops |= {name: sum(graph_flops(p) for p in steppers[name].per_window_graphs) for name in ("runtime", "previous_bundle")}
        gemm = GemmStepper()
        cases = interleaved(steppers | {"gemm": gemm}, windows, args.warmup, threads)
        int8_change = velocity_change_mps(paths["onnx_staged"], {n: p for n, p in paths.items() if n.startswith("int8_")},
                                          windows[args.warmup:], state_shape)
        bundle_int8_change = bundle_int8_changes(args, Path(tmp) / "bundle")
        accuracy = int8_accuracy(args.checkpoint, args.data, Path(tmp)) if args.checkpoint and args.data else None
    gemm_ms = cases.pop("gemm")["model_ms"]
    # at its median, as the cases are compared at theirs; and at its best, against theirs
    peak, best = (gemm.flops / (gemm_ms[at] / 1000.0) / 1e9 for at in ("p50", "min"))
    log.info("fp32 GEMM in onnxruntime, one thread, stepped with the cases: %.1f GFLOP/s at its median, %.1f at its best", peak, best)
    chain = ["eager_before", "onnx_before", "onnx_heads16", "onnx_staged", "onnx_flushed", "int8_quint8"]
    for name, case in cases.items():
        floor_ms = flops[name] / (peak * 1e9) * 1000.0
        case |= {"gflop_per_window": round(flops[name] / 1e9, 4), "floor_ms": round(floor_ms, 3),
                 "share_of_gemm_peak": round(floor_ms / case["model_ms"]["p50"], 3),
                 "vs_floor": round(case["model_ms"]["p50"] / floor_ms, 3),
                 "best_vs_floor_at_best": round(case["model_ms"]["min"] / (flops[name] / (best * 1e9) * 1000.0), 3),
                 "p99_over_p50": round(case["model_ms"]["p99"] / case["model_ms"]["p50"], 3),
                 "to_velocity_share": round(case["to_velocity_ms"]["p50"] / case["model_ms"]["p50"], 3)}
    pairs = list(zip(chain, chain[1:])) + ([("previous_bundle", "runtime")] if "previous_bundle" in cases else [])
    bought = {f"{b} vs {a}": round(cases[b]["model_ms"]["p50"] / cases[a]["model_ms"]["p50"], 3) for a, b in pairs}
    shipped = cases["onnx_flushed"]
    research = {}
    if "research_export" in cases:
        ratio = shipped["model_ms"]["p50"] / cases["research_export"]["model_ms"]["p50"]
        best_ratio = shipped["model_ms"]["min"] / cases["research_export"]["model_ms"]["min"]
        research = {"onnx_flushed / research_export <= 0.62": [round(ratio, 3), ratio <= GOALS["vs_research"]],
                    "onnx_flushed / research_export at their best <= 0.62": [round(best_ratio, 3), best_ratio <= GOALS["vs_research"]]}
        bought["onnx_flushed vs research_export"] = round(ratio, 3)
        bought["onnx_flushed vs research_export, CPU"] = round(shipped["cpu_ms_per_window"] / cases["research_export"]["cpu_ms_per_window"], 3)
    goals = research | {
        "cpu_ms_per_window <= 11": [shipped["cpu_ms_per_window"], shipped["cpu_ms_per_window"] <= GOALS["cpu_ms_per_window"]],
        "onnx_flushed / onnx_before <= 0.66": [round(shipped["model_ms"]["p50"] / cases["onnx_before"]["model_ms"]["p50"], 3),
                                              shipped["model_ms"]["p50"] / cases["onnx_before"]["model_ms"]["p50"] <= GOALS["vs_before"]],
        # best against best: a median against the GEMM's median swings with the host's load
        "best / floor at the GEMM's best <= 1.15": [shipped["best_vs_floor_at_best"], shipped["best_vs_floor_at_best"] <= GOALS["vs_floor"]],
        "to_velocity / whole <= 0.6": [shipped["to_velocity_share"], shipped["to_velocity_share"] <= GOALS["to_velocity_share"]],
        "p99 / p50 <= 1.3": [shipped["p99_over_p50"], shipped["p99_over_p50"] <= GOALS["p99_over_p50"]],
    }
    result = {
        "checkpoint": str(args.checkpoint) if args.checkpoint else None,
        "weights": "trained" if args.checkpoint else "fresh (speed does not depend on them)",
        "model_config": cfg.to_dict(),
        "onnxruntime": ort.__version__, "torch": torch.__version__,
        "threads": 1, "timed_windows": args.windows, "windows_from": windows_from,
        "gemm_gflops_per_s": round(peak, 2),
        "gemm_gflops_per_s_best": round(best, 2),
        "cases": cases, "each_change_p50_ratio": bought, "goals": goals,
        "int8_velocity_change_mps": int8_change, "int8_static_calibrated_on": f"{CALIBRATION_WINDOWS} windows of {calibrated_on}",
        "bundle_int8_velocity_change_mps": bundle_int8_change,
        "int8_accuracy": accuracy,
        "research": {"checkout": str(args.research), "commit": checkout_commit(args.research)} if args.research else None,
        **memory_mb(),
    }
    for name, case in cases.items():
        log.info("%-14s p50 %6.2f ms (to velocity %6.2f)  p99 %6.2f  CPU %6.2f ms  %.3f GFLOP  %4.0f%% of GEMM peak  denormals %s", name,
                 case["model_ms"]["p50"], case["to_velocity_ms"]["p50"], case["model_ms"]["p99"], case["cpu_ms_per_window"],
                 case["gflop_per_window"], 100 * case["share_of_gemm_peak"], case["denormals"])
    for goal, (value, met) in goals.items():
        log.info("goal %-36s %8.3f  %s", goal, value, "met" if met else "NOT met")
    for what, changes in (("", int8_change), (f"{args.bundle} ", bundle_int8_change or {})):
        for name, change in changes.items():
            log.info("%s%-14s velocity change against fp32: max %.4f m/s, p99 %.4f", what, name, change["max"], change["p99"])
    if accuracy:
        log.info("int8 ATE change: %s", accuracy["ate_change_m"])
    if not args.no_write:
        log.info("wrote %s", write_result("step_latency", result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
