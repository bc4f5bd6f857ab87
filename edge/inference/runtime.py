"""The model on onnxruntime: one session, its recurrent state, ``step`` and ``reset``.

CPU mode runs the CPU provider with a small, fixed thread pool, no spinning (a 2-core
board shares its cores with the rest of the daemon) and no memory arena. GPU mode asks for TensorRT, then
CUDA; where neither really runs, it fails with a clear message unless the caller allows
falling back to the CPU. onnxruntime's provider list is a compile-time list, so the
session's own providers, after a real run, are what count.

A bundle with stages runs them as three sessions: ``reset`` runs the state keys stage
on the zero state; ``step`` returns the velocity as soon as the velocity stage has run, and
the state stage, which also derives the next state's keys and values, runs on a worker
thread (onnxruntime releases the GIL; the daemon's own model-step thread, which it gives)
while the caller integrates and publishes; the next ``step`` or ``reset`` waits for it. The whole step costs the same CPU, but the pose goes
out sooner.
"""
from __future__ import annotations

import logging
import threading
import time
from concurrent.futures import Executor, ThreadPoolExecutor
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np
import onnxruntime as ort

from edge.inference.bundle import NEXT, Bundle, BundleError, Stage
from edge.tracking.features import FeatureSpec

log = logging.getLogger(__name__)

GPU_PROVIDERS = ("TensorrtExecutionProvider", "CUDAExecutionProvider")


class GpuUnavailable(RuntimeError):
    pass


def session_options(threads: int, flush_denormals: bool = True) -> ort.SessionOptions:
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    # No arena and no pre-planned memory pattern: intermediates go back to the allocator
    # after each run, so the daemon's resident memory does not keep the largest step's peak.
    options.enable_cpu_mem_arena = False
    options.enable_mem_pattern = False
    # The causal mask's exp lands in fp32's denormal range, where x86 arithmetic is several
    # times slower. Flushed to zero, as GPUs do; onnxruntime applies it to the thread that creates the process's first session
    # and to threads started after it (ours all are).
    if flush_denormals:
        options.add_session_config_entry("session.set_denormal_as_zero", "1")
    return options


def providers_for(mode: str, trt_cache_dir: str | None = None, fp16: bool = False) -> list:
    if mode == "cpu":
        return ["CPUExecutionProvider"]
    if mode != "gpu":
        raise ValueError(f"mode {mode!r}: expected cpu or gpu")
    trt = {"trt_fp16_enable": fp16}
    if trt_cache_dir:
        trt |= {"trt_engine_cache_enable": True, "trt_engine_cache_path": trt_cache_dir}
    return [("TensorrtExecutionProvider", trt), "CUDAExecutionProvider"]


class PendingStage:
    """A state stage that runs once, on whichever thread asks first: its worker, or a
    ``wait_state`` that gets there before it. A caller stepping twice on the very worker
    that was given for the state stage (``state_worker``) would otherwise wait for a task
    queued behind its own. An error is raised to whoever runs it, and again to the next."""

    def __init__(self, stage: Callable[[], None]) -> None:
        self._stage: Callable[[], None] | None = stage
        self._lock = threading.Lock()

    def run(self) -> None:
        with self._lock:
            if self._stage is not None:
                self._stage()
                self._stage = None


class VelocityModel:
    """TF-BRT in onnxruntime: ``step(window) -> velocity`` with the state kept here."""

    def __init__(
        self,
        bundle: Bundle,
        mode: str = "cpu",
        threads: int = 1,
        allow_cpu_fallback: bool = False,
        trt_cache_dir: str | None = None,
        options: ort.SessionOptions | None = None,
        staged: bool = True,
        fp16: bool = False,
        state_worker: Executor | None = None,
    ) -> None:
        """``options`` replaces the daemon's low-latency session options (``session_options``);
        ``staged`` False runs the whole graph even where the bundle has stages.
        ``state_worker``: the single-thread executor that calls ``step``, for the state stage
        to run there after it, as the daemon does: on a thread of its own the stage's inputs
        are cold in the other core's cache. Without one it gets a thread of its own."""
        self.bundle = bundle
        self.mode = mode
        providers = providers_for(mode, trt_cache_dir, fp16)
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
        options = options or session_options(threads)
        self.staged = bundle.staged if staged else None
        if self.staged:
            keys_stage, velocity_stage, state_stage = self.staged.stages
            self.keys_session = self._open_checked(keys_stage, options, providers, allow_cpu_fallback)
            self.session = self._open_checked(velocity_stage, options, providers, allow_cpu_fallback)
            self.state_session = self._open_checked(state_stage, options, providers, allow_cpu_fallback)
            self._state_outputs = [s.output for s in bundle.states] + [NEXT + name for name in self.staged.carried]
            self._worker = state_worker or ThreadPoolExecutor(max_workers=1, thread_name_prefix="state-stage")
            self._outputs = [bundle.velocity_output, *self.staged.handoff]
        else:
            self.session = self._open(bundle.model_path, options, providers, allow_cpu_fallback)
            self._check_graph(self.session, bundle.inputs, bundle.outputs, bundle.model_path)
            self._outputs = [bundle.velocity_output] + [s.output for s in bundle.states]
        self._pending: PendingStage | None = None
        # CPU of the session runs, each stage's on the thread it ran on: what the model costs
        # the process, apart from the pipeline around it.
        self._velocity_cpu_s = self._state_cpu_s = 0.0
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

    def _open_checked(self, stage: Stage, options: ort.SessionOptions, providers: list, allow_cpu_fallback: bool) -> ort.InferenceSession:
        session = self._open(stage.path, options, providers, allow_cpu_fallback)
        self._check_graph(session, stage.inputs, stage.outputs, stage.path)
        return session

    def _open(self, path: Path, options: ort.SessionOptions, providers: list, allow_cpu_fallback: bool) -> ort.InferenceSession:
        try:
            return ort.InferenceSession(str(path), options, providers=providers)
        except Exception as exc:  # onnxruntime raises its own exception types for bad graphs
            if "bad_alloc" in str(exc):  # not the bundle: the process is out of memory
                raise MemoryError(f"onnxruntime loading {path.name}: std::bad_alloc") from exc
            if self.mode == "gpu" and not allow_cpu_fallback:
                raise GpuUnavailable(f"GPU mode: the GPU providers failed to start ({exc})") from exc
            raise BundleError(f"{path}: onnxruntime cannot load it ({exc})") from exc

    @property
    def features(self) -> FeatureSpec:
        return self.bundle.features

    @staticmethod
    def _check_graph(session: ort.InferenceSession, inputs: dict, outputs: dict, path: Path) -> None:
        """The graph must declare exactly the manifest's inputs and outputs."""
        graph_inputs = {i.name: i for i in session.get_inputs()}
        graph_outputs = {o.name: o for o in session.get_outputs()}
        for declared, graph, kind in ((inputs, graph_inputs, "input"), (outputs, graph_outputs, "output")):
            if set(declared) != set(graph):
                raise BundleError(f"{path}: graph {kind}s {sorted(graph)} differ from the manifest's {sorted(declared)}")
            for name, shape in declared.items():
                actual = tuple(graph[name].shape)
                if actual != shape:
                    raise BundleError(f"{path}: {kind} {name!r} has shape {actual} in the graph, {shape} in the manifest")
                if graph[name].type != "tensor(float)":
                    raise BundleError(f"{path}: {kind} {name!r} is {graph[name].type}, expected float32")

    @property
    def cpu_s(self) -> float:
        """CPU seconds spent in the model's steps so far, both stages."""
        return self._velocity_cpu_s + self._state_cpu_s

    def reset(self) -> None:
        """Back to the initial (zero) state, as at the start of a stream."""
        self.wait_state()
        self.state = {s.input: np.zeros(s.shape, dtype=np.float32) for s in self.bundle.states}
        if self.staged:
            self.carried = dict(zip(self.staged.carried, self.keys_session.run(list(self.staged.carried), self.state)))

    def wait_state(self) -> None:
        """Block until the state stage of the last step has run (a no-op without stages);
        if its worker has not started it yet, it runs here."""
        if self._pending is not None:
            pending, self._pending = self._pending, None
            pending.run()

    def step(self, window: np.ndarray) -> np.ndarray:
        """Velocity (L, 2) in m/s for one normalised feature window (L, C); advances the state."""
        self.wait_state()
        started = time.thread_time()
        feed = {self.bundle.imu_input: np.ascontiguousarray(window, dtype=np.float32).reshape(self.bundle.inputs[self.bundle.imu_input])}
        feed.update(self.carried if self.staged else self.state)
        velocity, *rest = self.session.run(self._outputs, feed)
        self._velocity_cpu_s += time.thread_time() - started
        if self.staged:
            self._pending = PendingStage(partial(self._advance, dict(zip(self.staged.handoff, rest))))
            self._worker.submit(self._pending.run)
        else:
            self._store_state(rest)
        return velocity[0]

    def _advance(self, handoff: dict[str, np.ndarray]) -> None:
        started = time.thread_time()
        outputs = self.state_session.run(self._state_outputs, self.state | self.carried | handoff)
        self._store_state(outputs[: len(self.bundle.states)])
        self.carried = dict(zip(self.staged.carried, outputs[len(self.bundle.states):]))
        self._state_cpu_s += time.thread_time() - started

    def _store_state(self, next_state: list[np.ndarray]) -> None:
        for pair, value in zip(self.bundle.states, next_state):
            self.state[pair.input] = value
