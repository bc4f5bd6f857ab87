"""The model bundle: ``model.onnx`` plus ``manifest.json``, the runtime's only contract.

The manifest states what the model expects and what it is: the model file's sha256,
window, rate, feature channels and normalisation, the names and shapes of every input
and output including the recurrent state pairs, the model configuration, the training
data and seed, and the validation and test metrics. ``load_bundle`` refuses a bundle
whose files, checksum or declarations do not hold together; ``VelocityModel`` then
checks the ONNX graph itself against the manifest.

The manifest's ``probe`` holds a few consecutive feature windows of a real recording and
the velocity the bundle's own graph computed for them from the initial state when it was
sealed; every model opened on the bundle is stepped over them first (``prove``), so a
graph swapped in under the manifest, its checksums recomputed, is refused before it tracks.

A bundle scored on a dataset also carries a covariance model for its poses (manifest
``covariance``, ``edge.tracking.uncertainty``), fitted on its validation split, with its
calibration; ``Bundle.covariance`` is None for a bundle without one.

A stateful bundle may also carry the step as three stages (manifest ``stages``), each its
own ONNX file with its own sha256, computing together what ``model.onnx`` computes:

- ``state_keys``: the state inputs -> tensors derived from the state (TF-BRT: its keys and
  values), carried from step to step; run once when a stream starts;
- ``velocity``: the IMU window and the carried tensors -> the velocity and a handoff;
- ``state``: the state inputs, the carried tensors and the handoff -> the next state and the
  next step's carried tensors, each carried ``X`` given as ``next_X``.

A runtime publishes the velocity before it runs the state stage. Bundles staged in the
earlier two-stage form (no ``state_keys``; the velocity stage took the state) run
``model.onnx`` whole.
"""
from __future__ import annotations

import base64
import binascii
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# hashlib loads OpenSSL's libcrypto, megabytes of the daemon's resident memory, for the
# checksums read once at start. CPython's own SHA-256 is enough here; its
# module is private, so hashlib stays the fallback (the stdlib's random does the same).
try:
    from _sha2 import sha256  # Python 3.12 and later
except ImportError:
    try:
        from _sha256 import sha256  # Python 3.10 and 3.11
    except ImportError:
        from hashlib import sha256

from edge.tracking.features import FeatureSpec
from edge.tracking.uncertainty import CovarianceError, CovarianceModel

BUNDLE_FORMAT = "neurit-bundle/1"
MODEL_FILE = "model.onnx"
MANIFEST_FILE = "manifest.json"
STAGE_NAMES = ("state_keys", "velocity", "state")
NEXT = "next_"  # a carried tensor X comes out of the state stage as next_X
# How far a model's velocity over the probe may be from the sealed one: fp16 and int8
# differ by millimetres per second, another network by tenths of a metre per second.
PROOF_RMS_MPS = 0.05
PROBE_ENCODING = "float32-le-base64"

log = logging.getLogger(__name__)


class BundleError(ValueError):
    """A bundle that must not be run; the message says what does not match."""


@dataclass(frozen=True)
class StatePair:
    input: str
    output: str
    shape: tuple[int, ...]


@dataclass(frozen=True)
class Stage:
    """One graph of a staged step: its file, and the shapes of its inputs and outputs."""

    name: str
    path: Path
    inputs: dict[str, tuple[int, ...]]
    outputs: dict[str, tuple[int, ...]]


@dataclass(frozen=True)
class Probe:
    """Windows from the initial state and the velocity the sealed graph gave for them."""

    windows: np.ndarray  # (K, L, C) float32, consecutive
    velocity: np.ndarray  # (K, L, 2) m/s

    def to_dict(self) -> dict:
        """Little-endian float32, base64: exact, and a tenth of the size of the numbers in JSON."""
        return {"encoding": PROBE_ENCODING, "windows_shape": list(self.windows.shape),
                "windows": base64.b64encode(self.windows.astype("<f4").tobytes()).decode(),
                "velocity": base64.b64encode(self.velocity.astype("<f4").tobytes()).decode()}


@dataclass(frozen=True)
class StagedStep:
    """The step as three graphs, with the names that pass between them."""

    state_keys: Stage
    velocity: Stage
    state: Stage
    carried: tuple[str, ...]  # state_keys' outputs: the velocity and state stages' inputs
    handoff: tuple[str, ...]  # the velocity stage's outputs besides the velocity

    @property
    def stages(self) -> tuple[Stage, Stage, Stage]:
        return self.state_keys, self.velocity, self.state


@dataclass(frozen=True)
class Bundle:
    path: Path
    manifest: dict
    features: FeatureSpec
    inputs: dict[str, tuple[int, ...]]
    outputs: dict[str, tuple[int, ...]]
    states: tuple[StatePair, ...]
    staged: StagedStep | None = None
    covariance: CovarianceModel | None = None
    probe: Probe | None = None

    @property
    def files(self) -> tuple[str, ...]:
        """Every file of the bundle, the manifest first: what a release ships."""
        return (MANIFEST_FILE, MODEL_FILE) + (tuple(stage.path.name for stage in self.staged.stages) if self.staged else ())

    @property
    def model_path(self) -> Path:
        return self.path / MODEL_FILE

    @property
    def window(self) -> int:
        return self.features.window

    @property
    def rate_hz(self) -> float:
        return self.features.rate_hz

    @property
    def imu_input(self) -> str:
        return self.manifest["imu_input"]

    @property
    def velocity_output(self) -> str:
        return self.manifest["velocity_output"]


def sha256_hex(data: bytes) -> str:
    return sha256(data).hexdigest()


def sha256_file(path: Path) -> str:
    digest = sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def manifest_checksum(manifest: dict) -> str:
    """sha256 of the manifest's canonical JSON without its own checksum: an edited or
    damaged manifest no longer matches."""
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return sha256_hex(json.dumps(body, sort_keys=True, separators=(",", ":")).encode())


def write_manifest(bundle_dir: Path, manifest: dict) -> None:
    """Seal and write ``manifest.json`` (atomically: a half-written manifest never exists)."""
    manifest["manifest_sha256"] = manifest_checksum(manifest)
    staging = Path(bundle_dir) / (MANIFEST_FILE + ".tmp")
    staging.write_text(json.dumps(manifest, indent=2) + "\n")
    staging.replace(Path(bundle_dir) / MANIFEST_FILE)


def _table(value, where: str) -> dict:
    if not isinstance(value, dict):
        raise BundleError(f"manifest {where} must be an object, got {type(value).__name__}")
    return value


def _shape(value, where: str) -> tuple[int, ...]:
    if not isinstance(value, list) or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value):
        raise BundleError(f"manifest {where}: shape must be a list of positive integers, got {value!r}"[:200])
    return tuple(value)


def _shapes(value, where: str) -> dict[str, tuple[int, ...]]:
    """Each tensor's shape; its ``dtype``, where declared, must be the float32 the runtime feeds and reads."""
    shapes = {}
    for name, spec in _table(value, where).items():
        spec = _table(spec, f"{where}.{name}")
        if spec.get("dtype", "float32") != "float32":
            raise BundleError(f"manifest {where}.{name}: dtype {str(spec['dtype'])[:40]!r}, this runtime feeds and reads float32")
        shapes[str(name)] = _shape(spec.get("shape"), f"{where}.{name}")
    return shapes


def _read_manifest(manifest_path: Path) -> dict:
    try:
        manifest = json.loads(manifest_path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError:
        raise BundleError(f"{manifest_path}: not a text file (not UTF-8)") from None
    except json.JSONDecodeError as exc:
        raise BundleError(f"{manifest_path}: not valid JSON ({exc})") from None
    except RecursionError:
        raise BundleError(f"{manifest_path}: nested too deeply to be a manifest") from None
    if not isinstance(manifest, dict):
        raise BundleError(f"{manifest_path}: must hold a JSON object, not a {type(manifest).__name__}")
    return manifest


def load_bundle(path: Path | str) -> Bundle:
    path = Path(path)
    manifest_path = path / MANIFEST_FILE
    if not path.is_dir():
        raise BundleError(f"bundle {path} is not a directory")
    if not manifest_path.is_file():
        raise BundleError(f"bundle {path} has no {MANIFEST_FILE}")
    manifest = _read_manifest(manifest_path)
    if manifest.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{manifest_path}: format {str(manifest.get('format'))[:40]!r}, this runtime reads {BUNDLE_FORMAT!r}")
    for key in ("model", "features", "inputs", "outputs", "state", "imu_input", "velocity_output", "manifest_sha256"):
        if key not in manifest:
            raise BundleError(f"{manifest_path}: missing key {key!r}")
    if manifest["manifest_sha256"] != manifest_checksum(manifest):
        raise BundleError(f"{manifest_path}: its checksum does not match its contents: the manifest was edited or damaged")
    _check_file_sha256(path, MODEL_FILE, _table(manifest["model"], "model").get("sha256"))
    try:
        features = FeatureSpec.from_dict(_table(manifest["features"], "features"))
    except (KeyError, TypeError, ValueError) as exc:
        raise BundleError(f"{manifest_path}: features: {exc}") from None
    # the top-level copies an exporter writes for a reader's convenience must say what the features say
    for name, value in (("window", features.window), ("rate_hz", features.rate_hz)):
        if name in manifest and manifest[name] != value:
            raise BundleError(f"{manifest_path}: {name} {str(manifest[name])[:40]} is not features.{name} {value}")
    if "channels" in manifest and manifest["channels"] != list(features.channels):
        raise BundleError(f"{manifest_path}: top-level channels disagree with features.channels")
    inputs, outputs = _shapes(manifest["inputs"], "inputs"), _shapes(manifest["outputs"], "outputs")
    imu, vel = manifest["imu_input"], manifest["velocity_output"]
    if inputs.get(imu) != (1, features.window, features.num_channels):
        raise BundleError(
            f"{manifest_path}: input {imu!r} has shape {inputs.get(imu)}, but the features say "
            f"(1, {features.window}, {features.num_channels})"
        )
    if outputs.get(vel) != (1, features.window, 2):
        raise BundleError(f"{manifest_path}: output {vel!r} has shape {outputs.get(vel)}, expected (1, {features.window}, 2)")
    if not isinstance(manifest["state"], list):
        raise BundleError(f"{manifest_path}: state must be a list of input/output pairs")
    states = []
    for i, pair in enumerate(manifest["state"]):
        pair = _table(pair, f"state[{i}]")
        if not isinstance(pair.get("input"), str) or not isinstance(pair.get("output"), str):
            raise BundleError(f"{manifest_path}: state[{i}] must name its input and output")
        if pair.get("initial", "zeros") != "zeros":
            raise BundleError(f"{manifest_path}: state[{i}].initial {str(pair['initial'])[:40]!r}: this runtime starts every "
                              "state at zeros")
        shape = _shape(pair.get("shape"), f"state[{i}]")
        if inputs.get(pair["input"]) != shape or outputs.get(pair["output"]) != shape:
            raise BundleError(f"{manifest_path}: state {pair['input']!r} -> {pair['output']!r} does not match its input/output shapes")
        states.append(StatePair(pair["input"], pair["output"], shape))
    if set(inputs) != {imu} | {s.input for s in states}:
        raise BundleError(f"{manifest_path}: inputs {sorted(inputs)} are not the IMU window plus the state inputs")
    staged = _staged_step(path, manifest, inputs, outputs, states) if "stages" in manifest else None
    try:
        covariance = CovarianceModel.from_dict(manifest["covariance"]) if "covariance" in manifest else None
    except CovarianceError as exc:
        raise BundleError(f"{manifest_path}: {exc}") from None
    probe = _probe(manifest["probe"], features, manifest_path) if "probe" in manifest else None
    return Bundle(path, manifest, features, inputs, outputs, tuple(states), staged, covariance, probe)


def _probe(value, features: FeatureSpec, manifest_path: Path) -> Probe:
    table = _table(value, "probe")
    shape = _shape(table.get("windows_shape"), "probe.windows_shape")
    if table.get("encoding") != PROBE_ENCODING or len(shape) != 3 or shape[1:] != (features.window, features.num_channels):
        raise BundleError(f"{manifest_path}: probe must be {PROBE_ENCODING} windows of ({features.window}, "
                          f"{features.num_channels}), not {table.get('encoding')!r} of {shape}")
    try:
        windows = np.frombuffer(base64.b64decode(table["windows"], validate=True), dtype="<f4").astype(np.float32)
        velocity = np.frombuffer(base64.b64decode(table["velocity"], validate=True), dtype="<f4").astype(np.float32)
    except (KeyError, TypeError, ValueError, binascii.Error):
        raise BundleError(f"{manifest_path}: probe windows and velocity must be base64 text") from None
    if windows.size != np.prod(shape) or velocity.size != shape[0] * features.window * 2:
        raise BundleError(f"{manifest_path}: probe holds {windows.size} window values and {velocity.size} velocities for "
                          f"windows of shape {shape}")
    windows, velocity = windows.reshape(shape), velocity.reshape(shape[0], features.window, 2)
    if not (np.isfinite(windows).all() and np.isfinite(velocity).all()):
        raise BundleError(f"{manifest_path}: probe holds a value that is not a finite number")
    return Probe(windows, velocity)


def prove(model, bundle: Bundle) -> None:
    """Step ``model`` (any backend's, with ``step`` and ``reset``) over the bundle's probe from
    the initial state, and leave it reset: BundleError if it does not compute what the
    sealed graph did."""
    if bundle.probe is None:
        log.warning("%s carries no probe: its graph cannot be proven to be the one sealed; re-export it with "
                    "neurit-export to have it proven at every start", bundle.path)
        return
    model.reset()
    try:
        got = np.stack([model.step(window) for window in bundle.probe.windows])
    finally:
        model.reset()
    rms = float(np.sqrt(np.mean((got.astype(np.float64) - bundle.probe.velocity) ** 2)))
    if not rms <= PROOF_RMS_MPS:
        raise BundleError(f"{bundle.path}: the model does not compute what the sealed graph did over the manifest's probe "
                          f"(velocity differs by {rms:.3g} m/s RMS, over {PROOF_RMS_MPS}): a different graph under this manifest")


def _check_file_sha256(path: Path, name: object, declared: object) -> None:
    if not isinstance(name, str) or Path(name).name != name or not name.endswith(".onnx"):
        raise BundleError(f"bundle {path}: model file {str(name)[:60]!r} must be a plain .onnx file name")
    if not (path / name).is_file():
        raise BundleError(f"bundle {path} has no {name}")
    actual = sha256_file(path / name)
    if declared != actual:
        raise BundleError(
            f"bundle {path}: {name} has sha256 {actual[:16]}..., the manifest says "
            f"{str(declared)[:16]}...: the model file was changed or replaced"
        )


def _staged_step(path: Path, manifest: dict, inputs: dict, outputs: dict, states: list[StatePair]) -> StagedStep | None:
    """The staged step, checked to compute what the whole graph does from the same inputs."""
    where = f"{path / MANIFEST_FILE}: stages"
    table = _table(manifest["stages"], "stages")
    if sorted(table) == ["state", "velocity"]:
        log.warning("%s are in the earlier two-stage form: running %s whole (re-export the bundle to stage it)", where, MODEL_FILE)
        return None
    if sorted(table) != sorted(STAGE_NAMES) or not states:
        raise BundleError(f"{where} must be exactly {', '.join(STAGE_NAMES)}, of a model with a state")
    stages = {}
    for name in STAGE_NAMES:
        spec = _table(table[name], f"stages.{name}")
        _check_file_sha256(path, spec.get("file"), spec.get("sha256"))
        stages[name] = Stage(name, path / spec["file"], _shapes(spec.get("inputs"), f"stages.{name}.inputs"),
                             _shapes(spec.get("outputs"), f"stages.{name}.outputs"))
    keys, velocity, state = (stages[name] for name in STAGE_NAMES)
    imu, vel = manifest["imu_input"], manifest["velocity_output"]
    state_inputs = {s.input: inputs[s.input] for s in states}
    carried = keys.outputs
    handoff = {k: v for k, v in velocity.outputs.items() if k != vel}
    if keys.inputs != state_inputs or not carried or set(carried) & set(inputs):
        raise BundleError(f"{where}: the state_keys stage must take the state inputs and give new tensors to carry")
    if velocity.inputs != {imu: inputs[imu]} | carried or velocity.outputs.get(vel) != outputs[vel]:
        raise BundleError(f"{where}: the velocity stage must take {imu!r} and the carried tensors "
                          f"({', '.join(sorted(carried))}) and give {vel!r}")
    next_carried = {NEXT + name: shape for name, shape in carried.items()}
    if state.inputs != state_inputs | carried | handoff or state.outputs != {s.output: outputs[s.output] for s in states} | next_carried:
        raise BundleError(f"{where}: the state stage must take the state, the carried tensors and the velocity stage's handoff "
                          f"({', '.join(sorted(handoff))}) and give the next state and {', '.join(sorted(next_carried))}")
    return StagedStep(keys, velocity, state, tuple(carried), tuple(handoff))
