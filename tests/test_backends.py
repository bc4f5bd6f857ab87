"""The backend seam: open_model picks the implementation, TensorRT engines are keyed by what they were built for."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from edge.backends import open_model
from edge.bundle import load_bundle
from edge.runtime import GpuUnavailable, VelocityModel
from edge.tensorrt_backend import engine_key

HAS_TENSORRT = importlib.util.find_spec("tensorrt") is not None


def test_onnxruntime_is_the_default_backend(tiny_bundle):
    model = open_model(load_bundle(tiny_bundle))
    assert isinstance(model, VelocityModel) and model.mode == "cpu" and model.providers == ["CPUExecutionProvider"]
    window = np.zeros((200, 9), dtype=np.float32)
    assert model.step(window).shape == (200, 2)
    model.wait_state()


def test_a_backend_that_cannot_run_is_refused_or_falls_back_when_allowed(tiny_bundle):
    bundle = load_bundle(tiny_bundle)
    with pytest.raises(ValueError, match="expected one of onnxruntime, tensorrt"):
        open_model(bundle, backend="openvino")
    with pytest.raises(ValueError, match="GPU mode only"):
        open_model(bundle, backend="tensorrt", mode="cpu")
    if HAS_TENSORRT:
        pytest.skip("this machine has TensorRT: the refusal below is for machines without it")
    with pytest.raises(GpuUnavailable, match="tensorrt Python package is not installed"):
        open_model(bundle, backend="tensorrt", mode="gpu")
    fallback = open_model(bundle, backend="tensorrt", mode="gpu", allow_cpu_fallback=True)
    assert isinstance(fallback, VelocityModel) and fallback.mode == "cpu"


def test_a_cached_engine_is_keyed_by_graph_tensorrt_gpu_and_precision(tiny_bundle, tmp_path):
    graph = tiny_bundle / "velocity.onnx"
    key = engine_key(graph, "10.3.0", "sm87", "fp16")
    assert key.startswith("velocity-") and key.endswith(".engine")
    assert engine_key(graph, "10.3.0", "sm87", "fp16") == key
    changed = tmp_path / "velocity.onnx"
    changed.write_bytes(graph.read_bytes() + b"\0")
    assert len({key, engine_key(graph, "10.4.0", "sm87", "fp16"), engine_key(graph, "10.3.0", "sm72", "fp16"),
                engine_key(graph, "10.3.0", "sm87", "fp32"), engine_key(changed, "10.3.0", "sm87", "fp16")}) == 5
