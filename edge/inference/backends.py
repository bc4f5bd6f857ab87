"""The model behind the pipeline, chosen by configuration: one Protocol, two backends.

- ``onnxruntime`` (``edge.inference.runtime.VelocityModel``): the CPU provider in CPU mode; in GPU
  mode its TensorRT provider, then CUDA.
- ``tensorrt`` (``edge.inference.tensorrt_backend.TensorRTModel``): TensorRT itself, GPU mode only.

The daemon, replay, ``profile`` and the benchmarks call ``open_model`` with the
configuration's backend, mode and precision; nothing else names a provider.
"""
from __future__ import annotations

import logging
from concurrent.futures import Executor
from typing import Protocol

from edge.inference import BACKENDS
from edge.inference.bundle import Bundle, prove
from edge.tracking.pipeline import StepModel
from edge.inference.runtime import GpuUnavailable, VelocityModel
from edge.inference.tensorrt_backend import TensorRTModel

log = logging.getLogger(__name__)


class Model(StepModel, Protocol):
    """A bundle's network ready to step: what it runs on, and the state it keeps."""

    bundle: Bundle
    mode: str  # what really runs: cpu or gpu
    providers: list[str]
    cpu_s: float  # CPU seconds spent in steps so far, every thread of the model's

    def wait_state(self) -> None:
        """Block until the last step's state update is done."""


def open_model(bundle: Bundle, backend: str = "onnxruntime", mode: str = "cpu", threads: int = 1, precision: str = "fp32",
               allow_cpu_fallback: bool = False, trt_cache_dir: str | None = None, state_worker: Executor | None = None) -> Model:
    """The bundle's model on ``backend``, proven over the bundle's probe (``prove``).
    ``state_worker``: the single-thread executor the caller steps the model on, where a
    staged bundle's state stage then runs too (TensorRT queues it on its CUDA stream)."""
    model = _open(bundle, backend, mode, threads, precision, allow_cpu_fallback, trt_cache_dir, state_worker)
    prove(model, bundle)
    return model


def _open(bundle: Bundle, backend: str, mode: str, threads: int, precision: str, allow_cpu_fallback: bool,
          trt_cache_dir: str | None, state_worker: Executor | None) -> Model:
    if backend not in BACKENDS:
        raise ValueError(f"backend {backend!r}: expected one of {', '.join(BACKENDS)}")
    if backend == "onnxruntime":
        return VelocityModel(bundle, mode=mode, threads=threads, allow_cpu_fallback=allow_cpu_fallback,
                             trt_cache_dir=trt_cache_dir, fp16=precision == "fp16", state_worker=state_worker)
    if mode != "gpu":
        raise ValueError("the tensorrt backend runs in GPU mode only")
    try:
        return TensorRTModel(bundle, precision, trt_cache_dir)
    except GpuUnavailable as exc:
        if not allow_cpu_fallback:
            raise
        log.warning("%s; falling back to onnxruntime on the CPU, as the configuration allows", exc)
        return VelocityModel(bundle, mode="cpu", threads=threads, state_worker=state_worker)
