"""The backend seam: open_model picks the implementation, TensorRT engines are keyed by what they were built for."""
from __future__ import annotations

import importlib.util
import subprocess
import sys
import textwrap
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from edge.inference.backends import open_model
from edge.inference.bundle import load_bundle
from edge.inference.runtime import GpuUnavailable, VelocityModel
from edge.inference.tensorrt_backend import engine_key

HAS_TENSORRT = importlib.util.find_spec("tensorrt") is not None


def test_onnxruntime_is_the_default_backend(tiny_bundle):
    model = open_model(load_bundle(tiny_bundle))
    assert isinstance(model, VelocityModel) and model.mode == "cpu" and model.providers == ["CPUExecutionProvider"]
    window = np.zeros((200, 9), dtype=np.float32)
    assert model.step(window).shape == (200, 2)
    model.wait_state()


def test_the_model_counts_the_cpu_of_both_stages(tiny_bundle):
    model = open_model(load_bundle(tiny_bundle))
    window = np.zeros((200, 9), dtype=np.float32)
    before_s, velocity_before_s = model.cpu_s, model._velocity_cpu_s
    for _ in range(20):
        model.step(window)
    model.wait_state()
    assert model._velocity_cpu_s > velocity_before_s and model._state_cpu_s > 0  # each stage on its own thread
    assert model.cpu_s > before_s


def test_the_state_stage_runs_on_the_worker_that_steps_when_given_one(tiny_bundle):
    """The daemon steps on one worker and gives it to the model: both stages run there, and
    the state carried between windows is the same as with the model's own state thread."""
    worker = ThreadPoolExecutor(1, thread_name_prefix="steps-here")
    shared, own = open_model(load_bundle(tiny_bundle), state_worker=worker), open_model(load_bundle(tiny_bundle))
    ran_on = set()
    advance = shared._advance
    shared._advance = lambda handoff: (ran_on.add(threading.current_thread().name), advance(handoff))
    windows = np.random.default_rng(1).normal(size=(4, 200, 9)).astype(np.float32)
    for window in windows:
        np.testing.assert_allclose(worker.submit(shared.step, window).result(), own.step(window), atol=1e-6)
    shared.wait_state()
    assert len(ran_on) == 1 and ran_on.pop().startswith("steps-here")

    def twice(first, second):  # the second step waits for a state stage queued behind this task
        return shared.step(first), shared.step(second)

    shared.reset()
    own.reset()
    got = worker.submit(twice, windows[0], windows[1]).result(timeout=30)
    np.testing.assert_allclose(got[1], (own.step(windows[0]), own.step(windows[1]))[1], atol=1e-6)
    worker.shutdown()


# 1e-20 x 1e-20 = 1e-40 is denormal in fp32: honoured, a Mul of those two normal inputs
# gives numpy's product; flushed, 0. A product is one instruction on every x86 kernel,
# unlike a Softmax's exp, whose AVX2 approximation already returns 0 there on some CPUs.
MUL_TO_A_DENORMAL = textwrap.dedent("""
    import sys, threading
    import numpy as np, onnxruntime as ort
    from onnx import TensorProto, helper
    if sys.argv[1] == "runtime":
        from edge.inference.backends import open_model
        from edge.inference.bundle import load_bundle
        open_model(load_bundle(sys.argv[2]))
    graph = helper.make_graph([helper.make_node("Mul", ["a", "b"], ["y"])], "mul",
                              [helper.make_tensor_value_info(n, TensorProto.FLOAT, [1, 2]) for n in ("a", "b")],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 2])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], ir_version=8)
    session = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    a = np.array([[1e-20, 2e-20]], dtype=np.float32)
    feeds = {"a": a, "b": a}
    out = {}
    out["main"] = session.run(None, feeds)[0][0].tolist()
    worker = threading.Thread(target=lambda: out.__setitem__("worker", session.run(None, feeds)[0][0].tolist()))
    worker.start(); worker.join()
    print(*(a * a)[0].tolist(), *out["main"], *out["worker"])
""")


def test_the_runtime_flushes_denormals_on_its_threads(tiny_bundle):
    """The causal mask's exp underflows into fp32's denormal range, which x86 computes
    several times slower: the runtime's sessions flush it to zero, in the thread that
    opened the model and in threads started after (the state stage's, the Tracker's)."""
    def products(how: str) -> tuple[list[float], list[float]]:
        """numpy's denormal products, and onnxruntime's in the main thread and a thread after it."""
        done = subprocess.run([sys.executable, "-c", MUL_TO_A_DENORMAL, how, str(tiny_bundle)],
                              capture_output=True, text=True, timeout=120)
        assert done.returncode == 0, done.stderr
        values = [float(v) for v in done.stdout.split()]
        return values[:2], values[2:]

    expected, plain = products("plain")
    assert all(0.0 < v < 1.2e-38 for v in expected)  # numpy honours denormals: the products are denormal
    if plain != expected + expected:
        pytest.skip(f"this onnxruntime flushes denormals without being asked ({plain} against numpy's {expected}): "
                    "the runtime's setting cannot be told apart here")
    assert products("runtime")[1] == [0.0] * 4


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
