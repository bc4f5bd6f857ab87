"""The model on TensorRT itself: engines built from the bundle's ONNX and cached.

onnxruntime's CUDA provider is reported 7-8 x slower than TensorRT on an Orin Nano
(onnxruntime issue 24085), so GPU mode can run the bundle on TensorRT directly. One
engine per graph (the three stages where the bundle has them, else ``model.onnx``), built
once and cached under ``cache_dir`` by the graph's sha256, the TensorRT version, the
GPU's compute capability and the precision. The state stays on the GPU between windows;
``step`` returns once the velocity is copied back, and the state engine runs on the same
CUDA stream while the caller publishes (the next ``step`` is queued behind it); the state
keys engine runs at each reset, for the zero state.

fp16 engines keep every normalisation layer in fp32 (LayerNorm's variance overflows
half precision on large activations) and the graphs carry no ``-finfo.max`` constants:
the causal mask is -1e4, finite in half precision. CUDA memory is reached through
``libcudart`` with ctypes, so a board needs nothing beyond JetPack's TensorRT.

Not run on a GPU in this repository's CI (there is none); ``neurit-edge profile --mode
gpu --backend tensorrt`` on a board is its check.
"""
from __future__ import annotations

import ctypes
import logging
import time
from pathlib import Path

import numpy as np

from edge.inference import PRECISIONS
from edge.inference.bundle import NEXT, Bundle, sha256_file, sha256_hex
from edge.tracking.features import FeatureSpec
from edge.inference.runtime import GpuUnavailable

log = logging.getLogger(__name__)

_H2D, _D2H = 1, 2
_ATTR_CC_MAJOR, _ATTR_CC_MINOR = 75, 76


class CudaRuntime:
    """The few libcudart calls an engine needs."""

    def __init__(self) -> None:
        for name in ("libcudart.so", "libcudart.so.12", "libcudart.so.11.0"):
            try:
                self.lib = ctypes.CDLL(name)
                break
            except OSError:
                continue
        else:
            raise GpuUnavailable("TensorRT backend: libcudart (the CUDA runtime) is not installed here")
        self.stream = ctypes.c_void_p()
        self._check(self.lib.cudaStreamCreate(ctypes.byref(self.stream)), "cudaStreamCreate")

    def _check(self, status: int, call: str) -> None:
        if status != 0:
            raise GpuUnavailable(f"TensorRT backend: {call} failed with CUDA error {status}")

    def compute_capability(self) -> str:
        major, minor, device = ctypes.c_int(), ctypes.c_int(), ctypes.c_int()
        self._check(self.lib.cudaGetDevice(ctypes.byref(device)), "cudaGetDevice")
        self._check(self.lib.cudaDeviceGetAttribute(ctypes.byref(major), _ATTR_CC_MAJOR, device), "cudaDeviceGetAttribute")
        self._check(self.lib.cudaDeviceGetAttribute(ctypes.byref(minor), _ATTR_CC_MINOR, device), "cudaDeviceGetAttribute")
        return f"sm{major.value}{minor.value}"

    def malloc(self, nbytes: int) -> int:
        pointer = ctypes.c_void_p()
        self._check(self.lib.cudaMalloc(ctypes.byref(pointer), ctypes.c_size_t(nbytes)), "cudaMalloc")
        return pointer.value

    def zero(self, pointer: int, nbytes: int) -> None:
        self._check(self.lib.cudaMemsetAsync(ctypes.c_void_p(pointer), 0, ctypes.c_size_t(nbytes), self.stream), "cudaMemsetAsync")

    def upload(self, pointer: int, array: np.ndarray) -> None:
        self._check(self.lib.cudaMemcpyAsync(ctypes.c_void_p(pointer), array.ctypes.data_as(ctypes.c_void_p),
                                             ctypes.c_size_t(array.nbytes), _H2D, self.stream), "cudaMemcpyAsync")

    def download(self, array: np.ndarray, pointer: int) -> None:
        self._check(self.lib.cudaMemcpyAsync(array.ctypes.data_as(ctypes.c_void_p), ctypes.c_void_p(pointer),
                                             ctypes.c_size_t(array.nbytes), _D2H, self.stream), "cudaMemcpyAsync")

    def synchronize(self) -> None:
        self._check(self.lib.cudaStreamSynchronize(self.stream), "cudaStreamSynchronize")

    def free(self, pointer: int) -> None:
        self.lib.cudaFree(ctypes.c_void_p(pointer))


def engine_key(onnx_path: Path, trt_version: str, compute_capability: str, precision: str) -> str:
    """What a cached engine must match: the graph, TensorRT, the GPU and the precision."""
    tag = f"{sha256_file(onnx_path)}-trt{trt_version}-{compute_capability}-{precision}"
    return f"{onnx_path.stem}-{sha256_hex(tag.encode())[:24]}.engine"


def build_engine(trt, onnx_path: Path, precision: str, logger) -> bytes:
    builder = trt.Builder(logger)
    network = builder.create_network(0)
    parser = trt.OnnxParser(network, logger)
    if not parser.parse(onnx_path.read_bytes()):
        errors = "; ".join(str(parser.get_error(i)) for i in range(parser.num_errors))
        raise GpuUnavailable(f"TensorRT cannot parse {onnx_path}: {errors}")
    config = builder.create_builder_config()
    config.set_memory_pool_limit(trt.MemoryPoolType.WORKSPACE, 256 << 20)
    if precision == "fp16":
        config.set_flag(trt.BuilderFlag.FP16)
        config.set_flag(trt.BuilderFlag.OBEY_PRECISION_CONSTRAINTS)
        for i in range(network.num_layers):
            layer = network.get_layer(i)
            if layer.type == trt.LayerType.NORMALIZATION:
                layer.precision = trt.float32
                layer.set_output_type(0, trt.float32)
    serialized = builder.build_serialized_network(network, config)
    if serialized is None:
        raise GpuUnavailable(f"TensorRT could not build an engine from {onnx_path}")
    return bytes(serialized)


class Engine:
    """One deserialised engine with its execution context and the shapes of its tensors."""

    def __init__(self, trt, runtime, data: bytes, path: Path) -> None:
        self.engine = runtime.deserialize_cuda_engine(data)
        if self.engine is None:
            raise GpuUnavailable(f"TensorRT could not load the engine for {path}")
        self.context = self.engine.create_execution_context()
        self.shapes = {}
        self.inputs = set()
        for i in range(self.engine.num_io_tensors):
            name = self.engine.get_tensor_name(i)
            self.shapes[name] = tuple(self.engine.get_tensor_shape(name))
            if self.engine.get_tensor_mode(name) == trt.TensorIOMode.INPUT:
                self.inputs.add(name)

    def enqueue(self, addresses: dict[str, int], cuda: CudaRuntime) -> None:
        for name in self.shapes:
            self.context.set_tensor_address(name, addresses[name])
        if not self.context.execute_async_v3(cuda.stream.value or 0):
            raise RuntimeError("TensorRT: the engine failed to run")


class TensorRTModel:
    """TF-BRT on TensorRT: ``step(window) -> velocity`` with the state kept on the GPU."""

    def __init__(self, bundle: Bundle, precision: str = "fp32", cache_dir: str | None = None) -> None:
        if precision not in PRECISIONS:
            raise ValueError(f"precision {precision!r}: expected one of {', '.join(PRECISIONS)}")
        try:
            import tensorrt as trt
        except ImportError:
            raise GpuUnavailable("TensorRT backend: the tensorrt Python package is not installed here "
                                 "(JetPack ships it; elsewhere pip install tensorrt), or use backend = \"onnxruntime\"") from None
        self.bundle, self.mode, self.precision = bundle, "gpu", precision
        self.providers = [f"TensorRT {trt.__version__} ({precision})"]
        self.cuda = CudaRuntime()
        logger = trt.Logger(trt.Logger.WARNING)
        runtime = trt.Runtime(logger)
        cache = Path(cache_dir or Path.home() / ".cache" / "neurit" / "tensorrt")
        cache.mkdir(parents=True, exist_ok=True)
        capability = self.cuda.compute_capability()
        graphs = [s.path for s in bundle.staged.stages] if bundle.staged else [bundle.model_path]
        self.engines = []
        for path in graphs:
            cached = cache / engine_key(path, trt.__version__, capability, precision)
            if not cached.is_file():
                log.info("TensorRT: building the %s engine for %s (once; cached as %s)", precision, path.name, cached)
                staging = cached.with_suffix(".tmp")
                staging.write_bytes(build_engine(trt, path, precision, logger))
                staging.replace(cached)
            self.engines.append(Engine(trt, runtime, cached.read_bytes(), path))
        self.buffers: dict[str, int] = {}
        for engine in self.engines:
            for name, shape in engine.shapes.items():
                if name not in self.buffers:
                    self.buffers[name] = self.cuda.malloc(4 * int(np.prod(shape)))
        self.velocity = np.zeros(bundle.outputs[bundle.velocity_output], dtype=np.float32)
        self.cpu_s = 0.0  # CPU seconds spent in steps so far
        self.reset()
        if not np.isfinite(self.step(np.zeros((bundle.window, bundle.features.num_channels), dtype=np.float32))).all():
            raise GpuUnavailable(f"TensorRT ({precision}): the first step on a zero window gave non-finite velocities")
        self.reset()

    @property
    def features(self) -> FeatureSpec:
        return self.bundle.features

    def _nbytes(self, name: str) -> int:
        shape = next(e.shapes[name] for e in self.engines if name in e.shapes)
        return 4 * int(np.prod(shape))

    def reset(self) -> None:
        self.cuda.synchronize()
        for pair in self.bundle.states:
            self.cuda.zero(self.buffers[pair.input], self._nbytes(pair.input))
        if self.bundle.staged:
            self.engines[0].enqueue(self.buffers, self.cuda)
        self.cuda.synchronize()

    def wait_state(self) -> None:
        self.cuda.synchronize()

    def step(self, window: np.ndarray) -> np.ndarray:
        """Velocity (L, 2) in m/s for one normalised feature window (L, C); advances the state."""
        started = time.thread_time()
        b = self.bundle
        self.cuda.upload(self.buffers[b.imu_input], np.ascontiguousarray(window, dtype=np.float32))
        velocity_engine, *rest = self.engines[1:] if b.staged else self.engines
        velocity_engine.enqueue(self.buffers, self.cuda)
        self.cuda.download(self.velocity, self.buffers[b.velocity_output])
        self.cuda.synchronize()
        for engine in rest:
            engine.enqueue(self.buffers, self.cuda)
        # The next state (and what is carried with it) becomes the state: swap the buffers,
        # queued behind the engines.
        pairs = [(pair.input, pair.output) for pair in b.states] + [(name, NEXT + name) for name in (b.staged.carried if b.staged else ())]
        for now, following in pairs:
            self.buffers[now], self.buffers[following] = self.buffers[following], self.buffers[now]
        self.cpu_s += time.thread_time() - started
        return self.velocity[0].copy()

    def close(self) -> None:
        self.cuda.synchronize()
        for pointer in self.buffers.values():
            self.cuda.free(pointer)
        self.buffers = {}
