"""The model on onnxruntime: one session, its recurrent state, ``step`` and ``reset``.

CPU mode runs the CPU provider with a small, fixed thread pool and no spinning (a 2-core
board shares its cores with the rest of the daemon). GPU mode asks for TensorRT, then
CUDA; where neither really runs, it fails with a clear message unless the caller allows
falling back to the CPU. onnxruntime's provider list is a compile-time list, so the
session's own providers, after a real run, are what count.
"""
from __future__ import annotations

import logging

import numpy as np
import onnxruntime as ort

from edge.bundle import Bundle, BundleError
from edge.features import FeatureSpec

log = logging.getLogger(__name__)

GPU_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider")


class GpuUnavailable(RuntimeError):
    pass


def session_options(threads: int) -> ort.SessionOptions:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return options


def providers_for(mode: str, trt_cache_dir: str | None = None) -> list:
    if mode == "cpu":
        return ["CPUExecutionProvider"]
    if mode != "gpu":
        raise ValueError(f"mode {mode!r}: expected cpu or gpu")
    trt = {"trt_fp16_enable": False}
    if trt_cache_dir:
        trt |= {"trt_engine_cache_enable": True, "trt_engine_cache_path": trt_cache_dir}
    return [("TensorrtExecutionProvider", trt), "CUDAExecutionProvider"]


class VelocityModel:
    """TF-BRT in an onnxruntime session: ``step(window) -> velocity`` with the state kept here."""

    def __init__(
        self,
        bundle: Bundle,
        mode: str = "cpu",
        threads: int = 1,
        allow_cpu_fallback: bool = False,
        trt_cache_dir: str | None = None,
        options: ort.SessionOptions | None = None,
    ) -> None:
        """``options`` replaces the daemon's low-latency session options (``session_options``)."""
        self.bundle = bundle
        providers = providers_for(mode, trt_cache_dir)
        if mode == "gpu":
            available = set(ort.get_available_providers())
            if not available & set(GPU_PROVIDERS) and not allow_cpu_fallback:
                raise GpuUnavailable(
                    f"GPU mode: this onnxruntime ({ort.__version__}) has neither TensorRT nor CUDA "
                    f"(it has {', '.join(sorted(available))}); install onnxruntime-gpu or run with --mode cpu"
                )
            providers = [p for p in providers if (p[0] if isinstance(p, tuple) else p) in available]
            if allow_cpu_fallback:
                providers.append("CPUExecutionProvider")
        try:
            self.session = ort.InferenceSession(str(bundle.model_path), options or session_options(threads), providers=providers)
        except Exception as exc:  # onnxruntime raises its own exception types for bad graphs
            if mode == "gpu" and not allow_cpu_fallback:
                raise GpuUnavailable(f"GPU mode: the GPU providers failed to start ({exc})") from exc
            raise BundleError(f"{bundle.model_path}: onnxruntime cannot load it ({exc})") from exc
        self._check_graph()
        self._outputs = [bundle.velocity_output] + [s.output for s in bundle.states]
        self.state = {}
        self.reset()
        # Prove the providers run, and that the graph computes something usable.
        if not np.isfinite(self.step(np.zeros((bundle.window, bundle.features.num_channels), dtype=np.float32))).all():
            raise BundleError(f"{bundle.model_path}: the first step on a zero window gave non-finite velocities")
        self.reset()
        self.providers = self.session.get_providers()
        if mode == "gpu" and not set(self.providers) & set(GPU_PROVIDERS):
            if not allow_cpu_fallback:
                raise GpuUnavailable("GPU mode: onnxruntime placed the model on the CPU; no GPU provider runs here")
            log.warning("GPU mode: falling back to the CPU provider, as the configuration allows")
        self.mode = "gpu" if set(self.providers) & set(GPU_PROVIDERS) else "cpu"

    @property
    def features(self) -> FeatureSpec:
        return self.bundle.features

    def _check_graph(self) -> None:
        """The graph must declare exactly the manifest's inputs and outputs."""
        b = self.bundle
        graph_inputs = {i.name: i for i in self.session.get_inputs()}
        graph_outputs = {o.name: o for o in self.session.get_outputs()}
        for declared, graph, kind in ((b.inputs, graph_inputs, "input"), (b.outputs, graph_outputs, "output")):
            if set(declared) != set(graph):
                raise BundleError(f"{b.model_path}: graph {kind}s {sorted(graph)} differ from the manifest's {sorted(declared)}")
            for name, shape in declared.items():
                actual = tuple(graph[name].shape)
                if actual != shape:
                    raise BundleError(f"{b.model_path}: {kind} {name!r} has shape {actual} in the graph, {shape} in the manifest")
                if graph[name].type != "tensor(float)":
                    raise BundleError(f"{b.model_path}: {kind} {name!r} is {graph[name].type}, expected float32")

    def reset(self) -> None:
        """Back to the initial (zero) state, as at the start of a stream."""
        self.state = {s.input: np.zeros(s.shape, dtype=np.float32) for s in self.bundle.states}

    def step(self, window: np.ndarray) -> np.ndarray:
        """Velocity (L, 2) in m/s for one normalised feature window (L, C); advances the state."""
        feed = {self.bundle.imu_input: np.ascontiguousarray(window, dtype=np.float32).reshape(self.bundle.inputs[self.bundle.imu_input])}
        feed.update(self.state)
        velocity, *next_state = self.session.run(self._outputs, feed)
        for pair, value in zip(self.bundle.states, next_state):
            self.state[pair.input] = value
        return velocity[0]
