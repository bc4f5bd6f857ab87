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


def _shape(value, where: str) -> tuple[int, ...]:
    if not isinstance(value, list) or not all(isinstance(v, int) and v > 0 for v in value):
        raise BundleError(f"manifest {where}: shape must be a list of positive integers, got {value!r}")
    return tuple(value)


def load_bundle(path: Path | str) -> Bundle:
    path = Path(path)
    manifest_path = path / MANIFEST_FILE
    if not path.is_dir():
        raise BundleError(f"bundle {path} is not a directory")
    if not manifest_path.is_file():
        raise BundleError(f"bundle {path} has no {MANIFEST_FILE}")
    if not (path / MODEL_FILE).is_file():
        raise BundleError(f"bundle {path} has no {MODEL_FILE}")
    try:
        manifest = json.loads(manifest_path.read_text())
    except json.JSONDecodeError as exc:
        raise BundleError(f"{manifest_path}: not valid JSON ({exc})") from None
    if manifest.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"{manifest_path}: format {manifest.get('format')!r}, this runtime reads {BUNDLE_FORMAT!r}")
    for key in ("model", "features", "inputs", "outputs", "state", "imu_input", "velocity_output"):
        if key not in manifest:
            raise BundleError(f"{manifest_path}: missing key {key!r}")
    actual = sha256_file(path / MODEL_FILE)
    if manifest["model"].get("sha256") != actual:
        raise BundleError(
            f"bundle {path}: {MODEL_FILE} has sha256 {actual[:16]}..., the manifest says "
            f"{str(manifest['model'].get('sha256'))[:16]}...: the model file was changed or replaced"
        )
    try:
        features = FeatureSpec.from_dict(manifest["features"])
    except (KeyError, TypeError, ValueError) as exc:
        raise BundleError(f"{manifest_path}: features: {exc}") from None
    inputs = {name: _shape(spec["shape"], f"inputs.{name}") for name, spec in manifest["inputs"].items()}
    outputs = {name: _shape(spec["shape"], f"outputs.{name}") for name, spec in manifest["outputs"].items()}
    imu, vel = manifest["imu_input"], manifest["velocity_output"]
    if inputs.get(imu) != (1, features.window, features.num_channels):
        raise BundleError(
            f"{manifest_path}: input {imu!r} has shape {inputs.get(imu)}, but the features say "
            f"(1, {features.window}, {features.num_channels})"
        )
    if outputs.get(vel) != (1, features.window, 2):
        raise BundleError(f"{manifest_path}: output {vel!r} has shape {outputs.get(vel)}, expected (1, {features.window}, 2)")
    states = []
    for pair in manifest["state"]:
        shape = _shape(pair["shape"], "state")
        if inputs.get(pair["input"]) != shape or outputs.get(pair["output"]) != shape:
            raise BundleError(f"{manifest_path}: state {pair['input']!r} -> {pair['output']!r} does not match its input/output shapes")
        states.append(StatePair(pair["input"], pair["output"], shape))
    if set(inputs) != {imu} | {s.input for s in states}:
        raise BundleError(f"{manifest_path}: inputs {sorted(inputs)} are not the IMU window plus the state inputs")
    return Bundle(path, manifest, features, inputs, outputs, tuple(states))
