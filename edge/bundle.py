"""The model bundle: ``model.onnx`` plus ``manifest.json``, the runtime's only contract.

The manifest states what the model expects and what it is: the model file's sha256,
window, rate, feature channels and normalisation, the names and shapes of every input
and output including the recurrent state pairs, the model configuration, the training
data and seed, and the validation and test metrics. ``load_bundle`` refuses a bundle
whose files, checksum or declarations do not hold together; ``VelocityModel`` then
checks the ONNX graph itself against the manifest.
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

from edge.features import FeatureSpec

BUNDLE_FORMAT = "neurit-bundle/1"
MODEL_FILE = "model.onnx"
MANIFEST_FILE = "manifest.json"


class BundleError(ValueError):
    """A bundle that must not be run; the message says what does not match."""


@dataclass(frozen=True)
class StatePair:
    input: str
    output: str
    shape: tuple[int, ...]


@dataclass(frozen=True)
class Bundle:
    path: Path
    manifest: dict
    features: FeatureSpec
    inputs: dict[str, tuple[int, ...]]
    outputs: dict[str, tuple[int, ...]]
    states: tuple[StatePair, ...]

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


def sha256_file(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def manifest_checksum(manifest: dict) -> str:
    """sha256 of the manifest's canonical JSON without its own checksum: an edited or
    damaged manifest no longer matches."""
    body = {k: v for k, v in manifest.items() if k != "manifest_sha256"}
    return hashlib.sha256(json.dumps(body, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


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
    return {str(name): _shape(_table(spec, f"{where}.{name}").get("shape"), f"{where}.{name}") for name, spec in _table(value, where).items()}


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
    if not (path / MODEL_FILE).is_file():
        raise BundleError(f"bundle {path} has no {MODEL_FILE}")
    manifest = _read_manifest(manifest_path)
    if manifest.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{manifest_path}: format {str(manifest.get('format'))[:40]!r}, this runtime reads {BUNDLE_FORMAT!r}")
    for key in ("model", "features", "inputs", "outputs", "state", "imu_input", "velocity_output", "manifest_sha256"):
        if key not in manifest:
            raise BundleError(f"{manifest_path}: missing key {key!r}")
    if manifest["manifest_sha256"] != manifest_checksum(manifest):
        raise BundleError(f"{manifest_path}: its checksum does not match its contents: the manifest was edited or damaged")
    actual = sha256_file(path / MODEL_FILE)
    declared = _table(manifest["model"], "model").get("sha256")
    if declared != actual:
        raise BundleError(
            f"bundle {path}: {MODEL_FILE} has sha256 {actual[:16]}..., the manifest says "
            f"{str(declared)[:16]}...: the model file was changed or replaced"
        )
    try:
        features = FeatureSpec.from_dict(_table(manifest["features"], "features"))
    except (KeyError, TypeError, ValueError) as exc:
        raise BundleError(f"{manifest_path}: features: {exc}") from None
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
        shape = _shape(pair.get("shape"), f"state[{i}]")
        if inputs.get(pair["input"]) != shape or outputs.get(pair["output"]) != shape:
            raise BundleError(f"{manifest_path}: state {pair['input']!r} -> {pair['output']!r} does not match its input/output shapes")
        states.append(StatePair(pair["input"], pair["output"], shape))
    if set(inputs) != {imu} | {s.input for s in states}:
        raise BundleError(f"{manifest_path}: inputs {sorted(inputs)} are not the IMU window plus the state inputs")
    return Bundle(path, manifest, features, inputs, outputs, tuple(states))
