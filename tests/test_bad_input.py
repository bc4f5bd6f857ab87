"""A corpus of bad configs, bundles, recordings and imports: each is refused by the real
command with exit 2 and one line that names the problem, never a traceback."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from conftest import synthetic_recording
from edge.inference.bundle import load_bundle, write_manifest
from firmware_io.recording import write_recording

pytestmark = pytest.mark.e2e


def refused(args: list[str], cwd: Path, message: str) -> None:
    result = subprocess.run([sys.executable, "-m", *args], capture_output=True, text=True, timeout=120, cwd=cwd)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2, result.stderr
    assert "Traceback" not in result.stderr
    errors = [line for line in lines if "ERROR" in line]
    assert len(errors) == 1 and message in errors[0], result.stderr


CONFIGS = [
    ("[pipeline]\nfill_max_s = inf\n", "pipeline.fill_max_s must be a finite number"),
    ("[pipeline]\nfill_max_s = nan\n", "pipeline.fill_max_s must be a finite number"),
    ("[serial]\nbaud = 9223372036854775807\n", "serial.baud must be between"),
    ('[zenoh]\nlisten = ["nonsense"]\n', "zenoh.listen: 'nonsense' is not a Zenoh endpoint"),
    ('[zenoh]\nconnect = ["tcp/127.0.0.1:99999"]\n', "port from 1 to 65535"),
    ('[zenoh]\nconnect = ["tcp/127.0.0.1:0"]\n', "zenoh.connect: 'tcp/127.0.0.1:0': the address must be host:port with a port from 1"),
    ('[zenoh]\nlisten = ["tcp/127.0.0.1:65536"]\n', "zenoh.listen: 'tcp/127.0.0.1:65536': the address must be host:port with a port from 0"),
    ('[zenoh]\nlisten = ["carrier-pigeon/x:1"]\n', "unknown protocol"),
    ("[zenoh]\nstatus_interval_s = -1\n", "zenoh.status_interval_s must be between"),
    ("[zenoh]\nstatus_interval_s = nan\n", "zenoh.status_interval_s must be a finite number"),
    ("[model]\nthreads = 99999999999\n", "model.threads must be between"),
    ('[model]\nbackend = "tensorrt"\n', 'model.backend "tensorrt" runs in GPU mode'),
    ('[model]\nbackend = "openvino"\n', "model.backend must be one of onnxruntime, tensorrt"),
    ('[model]\nprecision = "fp16"\n', 'model.precision "fp16" is for GPU mode'),
    ('[model]\nmode = "gpu"\nbackend = "tensorrt"\n', "the tensorrt Python package is not installed here"),
    ('[zenoh]\nrobot_id = "a\\tb"\n', "zenoh.robot_id must be 1 to 64 characters"),
    ('[zenoh]\nrobot_id = "a\\nb"\n', "zenoh.robot_id must be"),
    ('[zenoh]\nrobot_id = "   "\n', "zenoh.robot_id must be"),
    ('[zenoh]\nrobot_id = "@robot"\n', "zenoh.robot_id must be"),
    (f'[zenoh]\nrobot_id = "{"r" * 20000}"\n', "zenoh.robot_id must be"),
    ('[records]\nlog_dir = "afile"\n', "records.log_dir: afile is not a directory"),
    ('[records]\nlog_dir = "afile/logs"\n', "records.log_dir: afile is not a directory"),
    ("[records]\nkeep = 0\n", "records.keep must be between"),
    ("[records]\nmax_mb = inf\n", "records.max_mb must be a finite number"),
    ('[records]\nlog_dir = "/proc/nope"\n', "records.log_dir: cannot write in /proc/nope"),  # root may, /proc does not
    ('[records]\nmcap = "/proc/x.mcap"\n', "records.mcap: cannot write in /proc"),
    (f"[pipeline]\nfill_max_s = {'[' * 5000}{']' * 5000}\n", "edge.toml nests 5000 levels deep, over the limit of 64"),
    ('[zenoh]\nconfig_file = "deep.json5"\n', "deep.json5 nests 100001 levels deep"),  # Zenoh's parser would crash
    ('[zenoh]\nconfig_file = "bad.json5"\n', "zenoh.config_file: bad.json5: line 3, column 23: expected"),
    ('[zenoh]\nconfig_file = "adir"\n', "zenoh.config_file: adir is a directory, not a Zenoh config file"),
    ('[zenoh]\nconfig_file = "missing.json5"\n', "zenoh.config_file: missing.json5 does not exist"),
]


@pytest.mark.parametrize("toml,message", CONFIGS, ids=[m for _, m in CONFIGS])
def test_a_bad_config_is_refused_by_check_and_run(tmp_path, tiny_bundle, serial_pty, toml, message):
    (tmp_path / "afile").write_text("not a directory")
    (tmp_path / "adir").mkdir()
    (tmp_path / "deep.json5").write_text("{a: " + "[" * 100000 + "]" * 100000 + "}")
    (tmp_path / "bad.json5").write_text('{\n mode: "peer",\n listen: {endpoints: ["tcp/127.0.0.1:0"]\n bad bad\n}\n')
    (tmp_path / "edge.toml").write_text(toml)
    for command in ("check", "run"):
        refused(["edge.cli", command, "--config", "edge.toml", "--bundle", str(tiny_bundle), "--port", serial_pty], tmp_path, message)
    assert not (tmp_path / "neurit-logs").exists()


def test_a_binary_config_is_refused(tmp_path, tiny_bundle, serial_pty):
    (tmp_path / "edge.toml").write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe")
    refused(["edge.cli", "check", "--config", "edge.toml", "--bundle", str(tiny_bundle), "--port", serial_pty], tmp_path,
            "not a text file")


@pytest.mark.parametrize("kind", ["regular file", "dev-null", "directory"])
def test_a_port_that_is_not_a_serial_device_is_refused(tmp_path, tiny_bundle, kind):
    port = {"regular file": tmp_path / "ttyFAKE", "dev-null": Path("/dev/null"), "directory": tmp_path}[kind]
    if kind == "regular file":
        port.write_text("")
    message = {"regular file": "is a regular file, not a serial device", "dev-null": "is not a serial device (not a terminal)",
               "directory": "is a directory, not a serial device"}[kind]
    refused(["edge.cli", "check", "--bundle", str(tiny_bundle), "--port", str(port)], tmp_path, message)


def broken_manifest(manifest: dict, case: str):
    if case == "model as a string":
        manifest["model"] = "model.onnx"
    elif case == "inputs as a list":
        manifest["inputs"] = [manifest["inputs"]["imu"]]
    elif case == "no shape":
        del manifest["inputs"]["imu"]["shape"]
    elif case == "no state output":
        del manifest["state"][0]["output"]
    elif case == "std of zero":
        manifest["features"]["normalisation"]["std"][2] = 0.0
    elif case == "std of NaN":
        manifest["features"]["normalisation"]["std"][2] = float("nan")
    elif case == "std of 1e-300":
        manifest["features"]["normalisation"]["std"][0] = 1e-300
    elif case == "a window of 10**12":
        manifest["window"] = 10**12
    elif case == "a rate of NaN":
        manifest["rate_hz"] = float("nan")
    elif case == "other channels":
        manifest["channels"] = list(reversed(manifest["channels"]))
    elif case == "a random initial state":
        manifest["state"][0]["initial"] = "random"
    elif case == "magnetometer as an object":  # found by benchmarks/input_fuzz.py, as the next two
        manifest["features"]["magnetometer"] = {"k": True}
    elif case == "a window as text":
        manifest["features"]["window"] = "200"
    elif case == "an int8 input":
        manifest["inputs"]["imu"]["dtype"] = "int8"
    return manifest


BUNDLES = [
    ("binary", "not a text file"), ("a list", "must hold a JSON object, not a list"), ("deeply nested", "nested too deeply"),
    ("unsealed edit", "checksum does not match"), ("model as a string", "manifest model must be an object"),
    ("inputs as a list", "manifest inputs must be an object"), ("no shape", "inputs.imu: shape must be"),
    ("no state output", "state[0] must name its input and output"), ("std of zero", "std must be positive"),
    ("std of NaN", "not a finite number"), ("std of 1e-300", "std 1e-300 of channel acc_nav_x_mps2 is below 1e-06"),
    ("a window of 10**12", "window 1000000000000 is not features.window 200"),
    ("a rate of NaN", "rate_hz nan is not features.rate_hz 200.0"), ("other channels", "top-level channels disagree with features.channels"),
    ("a random initial state", "state[0].initial 'random': this runtime starts every state at zeros"),
    ("magnetometer as an object", "magnetometer \"{'k': True}\" is not of type bool"),
    ("a window as text", "window '200' is not of type int"), ("an int8 input", "dtype 'int8', this runtime feeds and reads float32"),
]


@pytest.mark.parametrize("case,message", BUNDLES, ids=[c for c, _ in BUNDLES])
def test_a_bad_bundle_is_refused(tmp_path, tiny_bundle, serial_pty, case, message):
    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    path = bundle / "manifest.json"
    manifest = json.loads(path.read_text())
    if case == "binary":
        path.write_bytes(b"\xff\xfe\x00" * 10)
    elif case == "a list":
        path.write_text("[1, 2, 3]")
    elif case == "deeply nested":
        path.write_text("[" * 100_000 + "]" * 100_000)
    elif case == "unsealed edit":
        manifest["window"] = 100
        path.write_text(json.dumps(manifest))
    else:
        write_manifest(bundle, broken_manifest(manifest, case))
    refused(["edge.cli", "check", "--bundle", str(bundle), "--port", serial_pty], tmp_path, message)


def recording_case(root: Path, case: str) -> Path:
    seq = root / case.replace(" ", "-")
    if case == "100 Hz":
        write_recording(seq, synthetic_recording(6.0, rate_hz=100))
        return seq
    if case == "no magnetometer":
        write_recording(seq, synthetic_recording(6.0, magnetometer=False))
        return seq
    write_recording(seq, synthetic_recording(6.0))
    if case == "times of 1e13":
        for name in ("rawdata.npy", "groundtruth.npy"):
            table = np.load(seq / name)
            table[:, 0] += 1e13
            np.save(seq / name, table)
    elif case == "string dtypes":
        np.save(seq / "rawdata.npy", np.load(seq / "rawdata.npy").astype(str))
    elif case == "a bad info.json":
        (seq / "info.json").write_bytes(b"\xff{")
    return seq


RECORDINGS = [("100 Hz", "the IMU streams at 100 Hz but the bundle expects 200 Hz"),
              ("no magnetometer", "the bundle reads the magnetometer but the stream carries none"),
              ("times of 1e13", "column 0 is seconds"), ("string dtypes", "values; a recording holds numbers"),
              ("a bad info.json", "info.json: not valid JSON")]


@pytest.mark.parametrize("case,message", RECORDINGS, ids=[c for c, _ in RECORDINGS])
def test_replay_of_a_bad_recording_is_refused(tmp_path, tiny_bundle, case, message):
    seq = recording_case(tmp_path, case)
    refused(["edge.cli", "replay", "--bundle", str(tiny_bundle), "--recording", str(seq), "--out", str(tmp_path / "out")],
            tmp_path, message)


IMPORTS = [("strings", "is not a number"), ("binary", "not a text CSV file"), ("rate", "--rate 1e+07 Hz")]


@pytest.mark.parametrize("case,message", IMPORTS, ids=[c for c, _ in IMPORTS])
def test_a_bad_import_is_refused(tmp_path, case, message):
    src = tmp_path / "imu.csv"
    if case == "binary":
        src.write_bytes(b"t_s,gyro_x_radps\n\x00\xff\xfe\x80\x81")
    else:
        src.write_text("t_s,gyro_x_radps,gyro_y_radps,gyro_z_radps,acc_x_mps2,acc_y_mps2,acc_z_mps2\n"
                       + ("0.0,a,b,c,d,e,f\n" if case == "strings" else "".join(f"{i / 200},0,0,0,0,0,9.8\n" for i in range(400))))
    rate = ["--rate", "1e7"] if case == "rate" else []
    refused(["dataset_import.importers", "--format", "generic", str(src), "--out", str(tmp_path / "seq"), *rate], tmp_path, message)


def reseal_with_scaled_weights(bundle: Path, factor: float) -> None:
    """Every graph of the bundle with its float weights scaled, the manifest's checksums
    recomputed: same inputs and outputs, another network."""
    import onnx
    from onnx import numpy_helper

    from edge.inference.bundle import sha256_file

    manifest = json.loads((bundle / "manifest.json").read_text())
    for path in bundle.glob("*.onnx"):
        graph = onnx.load(str(path))
        for tensor in graph.graph.initializer:
            array = numpy_helper.to_array(tensor)
            if array.dtype == np.float32 and array.size > 1:
                tensor.CopyFrom(numpy_helper.from_array(array * np.float32(factor), tensor.name))
        onnx.save(graph, str(path))
    manifest["model"]["sha256"] = sha256_file(bundle / "model.onnx")
    for stage in manifest.get("stages", {}).values():
        stage["sha256"] = sha256_file(bundle / stage["file"])
    write_manifest(bundle, manifest)


def test_a_graph_swapped_in_under_the_manifest_is_refused(tmp_path, tiny_bundle, serial_pty):
    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    assert json.loads((bundle / "manifest.json").read_text())["probe"]["windows_shape"][0] == 3
    reseal_with_scaled_weights(bundle, 1.5)
    for command in ("check", "run"):
        refused(["edge.cli", command, "--bundle", str(bundle), "--port", serial_pty], tmp_path,
                "the model does not compute what the sealed graph did over the manifest's probe")


def test_a_bundle_without_a_probe_warns_and_rescoring_gives_it_one(tmp_path, tiny_bundle, tiny_dataset, serial_pty):
    from export.onnx_export import rescore

    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    manifest = json.loads((bundle / "manifest.json").read_text())
    sealed = manifest.pop("probe")
    write_manifest(bundle, manifest)
    check = ["edge.cli", "check", "--bundle", str(bundle), "--port", serial_pty]
    result = subprocess.run([sys.executable, "-m", *check], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert result.returncode == 0 and "carries no probe" in result.stderr, result.stderr
    rescore(bundle, tiny_dataset)
    probe = load_bundle(bundle).probe
    np.testing.assert_allclose(probe.velocity, load_bundle(tiny_bundle).probe.velocity, atol=1e-5)  # the same graph and windows
    assert sealed["windows"] == json.loads((bundle / "manifest.json").read_text())["probe"]["windows"]
    result = subprocess.run([sys.executable, "-m", *check], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert result.returncode == 0 and "probe" not in result.stderr, result.stderr


@pytest.mark.parametrize("case,message", [
    ("encoding", "probe must be float32-le-base64 windows"), ("not base64", "must be base64 text"),
    ("short", "probe holds 10 window values"), ("NaN", "probe holds a value that is not a finite number")])
def test_a_bad_probe_is_refused(tmp_path, tiny_bundle, serial_pty, case, message):
    import base64

    bundle = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, bundle)
    manifest = json.loads((bundle / "manifest.json").read_text())
    probe = manifest["probe"]
    if case == "encoding":
        probe["encoding"] = "float64"
    elif case == "not base64":
        probe["velocity"] = "not base64!"
    elif case == "short":
        probe["windows"] = base64.b64encode(np.zeros(10, "<f4").tobytes()).decode()
    else:
        velocity = np.frombuffer(base64.b64decode(probe["velocity"]), "<f4").copy()
        velocity[5] = np.nan
        probe["velocity"] = base64.b64encode(velocity.tobytes()).decode()
    write_manifest(bundle, manifest)
    refused(["edge.cli", "check", "--bundle", str(bundle), "--port", serial_pty], tmp_path, message)


def test_an_ephemeral_listen_port_is_taken_everywhere_and_refused_to_connect_to(tmp_path, tiny_bundle, serial_pty):
    """Zenoh listens on a port the system picks for port 0: check, run and watch all take it;
    nothing can connect to port 0, so all refuse it there."""
    (tmp_path / "edge.toml").write_text('[zenoh]\nlisten = ["tcp/127.0.0.1:0"]\n')
    ok = subprocess.run([sys.executable, "-m", "edge.cli", "check", "--config", "edge.toml", "--bundle", str(tiny_bundle),
                         "--port", serial_pty], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert ok.returncode == 0, ok.stderr
    watched = subprocess.run([sys.executable, "-m", "edge.cli", "watch", "--listen", "tcp/127.0.0.1:0", "--no-multicast",
                              "--duration", "0.5"], capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert watched.returncode == 0, watched.stderr
    refused(["edge.cli", "watch", "--connect", "tcp/127.0.0.1:0", "--no-multicast", "--duration", "0.5"], tmp_path,
            "--connect: 'tcp/127.0.0.1:0': the address must be host:port with a port from 1 to 65535")
