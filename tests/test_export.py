"""Export to ONNX with explicit state, and the bundle contract the runtime enforces."""
from __future__ import annotations

import json
import shutil

import numpy as np
import onnx
import pytest
import torch

from edge.inference.bundle import BundleError, load_bundle, write_manifest
from edge.tracking.features import sample_features
from edge.inference.runtime import GpuUnavailable, VelocityModel
from edge.tracking.windowing import window_starts
from export.onnx_export import ExportError, export_bundle, load_checkpoint
from firmware_io.recording import list_sequences, read_recording, wire_samples


def test_bundle_is_self_contained_and_described(tiny_bundle):
    files = sorted(p.name for p in tiny_bundle.iterdir())
    assert files == ["manifest.json", "model.onnx", "state.onnx", "state_keys.onnx", "velocity.onnx"]
    assert sorted(load_bundle(tiny_bundle).files) == files
    manifest = json.loads((tiny_bundle / "manifest.json").read_text())
    assert manifest["verification"]["stages_fp32_max_abs_diff"] < 1e-4
    keys = {"shape": [1, 2, 16, 16], "dtype": "float32"}  # tiny: 2 heads of 16 over a 16-row state
    assert manifest["stages"]["state_keys"]["outputs"] == {"state_keys": keys, "state_values": keys}
    assert set(manifest["stages"]["velocity"]["inputs"]) == {"imu", "state_keys", "state_values"}
    assert set(manifest["stages"]["velocity"]["outputs"]) == {"velocity", "token_keys", "token_values"}
    assert manifest["stages"]["state"]["outputs"] == {"next_state": {"shape": [1, 16, 32], "dtype": "float32"},
                                                      "next_state_keys": keys, "next_state_values": keys}
    assert manifest["inputs"]["imu"]["shape"] == [1, 200, 9]
    assert manifest["outputs"]["velocity"]["shape"] == [1, 200, 2]
    assert manifest["state"] == [{"input": "state", "output": "next_state", "shape": [1, 16, 32], "initial": "zeros"}]
    assert manifest["verification"]["windows"] >= 30
    assert manifest["verification"]["fp32_max_abs_diff"] < 1e-4
    assert {"val", "test-seen", "test-unseen"} <= manifest["metrics"].keys()
    assert manifest["training"]["data"]["seed"] == 5 and manifest["training"]["command"]
    assert len(manifest["features"]["normalisation"]["mean"]) == 9
    model = onnx.load(str(tiny_bundle / "model.onnx"))
    assert not any(t.data_location == onnx.TensorProto.EXTERNAL for t in model.graph.initializer)
    meta = {p.key: p.value for p in model.metadata_props}
    assert json.loads(meta["neurit.features"]) == manifest["features"]
    # loads on onnxruntime 1.18 and newer: IR <= 10, opset <= 21
    assert model.ir_version <= 10 and max(o.version for o in model.opset_import if o.domain in ("", "ai.onnx")) <= 21


@pytest.mark.parametrize("staged", [True, False])
def test_streaming_parity_of_the_export(tiny_bundle, tiny_run, tiny_dataset, staged):
    """The runtime, state fed back, against PyTorch over 40 consecutive windows: through the
    stages (the state stage on the runtime's worker thread) and through the whole graph."""
    model, spec, _ = load_checkpoint(tiny_run / "best.pt")
    runtime = VelocityModel(load_bundle(tiny_bundle), staged=staged)
    assert (runtime.staged is not None) == staged
    seq = list_sequences(tiny_dataset, "train")[0]
    features, _ = sample_features(wire_samples(read_recording(seq)), spec)
    starts = window_starts(len(features), 200)[:40]
    state = model.initial_state(1)
    worst = 0.0
    with torch.no_grad():
        for s in starts:
            window = features[s : s + 200]
            expected, state = model.step(torch.from_numpy(window[None]), state)
            worst = max(worst, float(np.abs(runtime.step(window) - expected[0].numpy()).max()))
    assert len(starts) == 40 and worst < 1e-4


def test_runtime_state_and_reset(tiny_bundle):
    runtime = VelocityModel(load_bundle(tiny_bundle))
    window = np.random.default_rng(0).standard_normal((200, 9)).astype(np.float32)
    first = runtime.step(window)
    second = runtime.step(window)
    assert np.abs(second - first).max() > 1e-5  # the state carried over changes the output
    runtime.reset()
    np.testing.assert_array_equal(runtime.step(window), first)  # a reset is a fresh start
    fresh = VelocityModel(load_bundle(tiny_bundle))
    np.testing.assert_array_equal(fresh.step(window), first)


def test_int8_export_loads_and_runs(tiny_run, tiny_dataset, tmp_path):
    manifest = export_bundle(tiny_run / "best.pt", tmp_path / "int8", int8=True, data=tiny_dataset, test_metrics=False)
    assert manifest["model"]["precision"] == "int8-dynamic"
    assert "int8_max_abs_diff_vs_fp32" in manifest["verification"]
    assert "stages_int8_max_abs_diff_vs_fp32" in manifest["verification"]
    quantised = onnx.load(str(tmp_path / "int8" / "velocity.onnx"))
    weights = [t for t in quantised.graph.initializer if t.name.endswith("_quantized")]
    assert weights and all(t.data_type == onnx.TensorProto.UINT8 for t in weights)
    runtime = VelocityModel(load_bundle(tmp_path / "int8"))
    out = runtime.step(np.zeros((200, 9), dtype=np.float32))
    assert out.shape == (200, 2) and np.isfinite(out).all()


def test_ir_version_only_lowers(tiny_run, tiny_dataset, tmp_path):
    manifest = export_bundle(tiny_run / "best.pt", tmp_path / "ir8", ir_version=8, data=tiny_dataset, test_metrics=False)
    assert manifest["model"]["ir_version"] == 8
    with pytest.raises(ExportError, match="only lowers"):
        export_bundle(tiny_run / "best.pt", tmp_path / "ir99", ir_version=99, data=tiny_dataset, test_metrics=False)


def test_export_refuses_a_non_empty_output(tiny_run, tiny_bundle):
    with pytest.raises(ExportError, match="not empty"):
        export_bundle(tiny_run / "best.pt", tiny_bundle)


def tampered(tiny_bundle, tmp_path, edit, seal=True):
    """A copy of the bundle edited by ``edit``; sealed again unless ``seal`` is false, so
    that the checks behind the manifest checksum are reached."""
    copy = tmp_path / "bundle"
    shutil.copytree(tiny_bundle, copy)
    manifest = json.loads((copy / "manifest.json").read_text())
    edit(copy, manifest)
    if seal:
        write_manifest(copy, manifest)
    else:
        (copy / "manifest.json").write_text(json.dumps(manifest))
    return copy


def test_an_edited_manifest_is_refused(tiny_bundle, tmp_path):
    def lower_std(copy, manifest):
        manifest["features"]["normalisation"]["std"][0] /= 2

    with pytest.raises(BundleError, match="checksum does not match"):
        load_bundle(tampered(tiny_bundle, tmp_path, lower_std, seal=False))


def flip_a_byte(name: str):
    """An edit for ``tampered``: one byte of the bundle's file ``name`` flipped."""
    def edit(copy, manifest):
        data = bytearray((copy / name).read_bytes())
        data[-10] ^= 0xFF
        (copy / name).write_bytes(bytes(data))
    return edit


def test_a_changed_model_file_is_refused(tiny_bundle, tmp_path):
    with pytest.raises(BundleError, match="sha256"):
        load_bundle(tampered(tiny_bundle, tmp_path, flip_a_byte("model.onnx")))


def test_manifest_shapes_that_disagree_are_refused(tiny_bundle, tmp_path):
    def channels(copy, manifest):
        manifest["inputs"]["imu"]["shape"] = [1, 200, 6]

    with pytest.raises(BundleError, match="input 'imu' has shape"):
        load_bundle(tampered(tiny_bundle, tmp_path / "a", channels))

    def state(copy, manifest):
        manifest["inputs"]["state"]["shape"] = manifest["outputs"]["next_state"]["shape"] = [1, 8, 32]
        manifest["state"][0]["shape"] = [1, 8, 32]

    with pytest.raises(BundleError, match="state_keys stage must take the state inputs"):  # the stages still say 16
        load_bundle(tampered(tiny_bundle, tmp_path / "b", state))

    def state_without_stages(copy, manifest):
        state(copy, manifest)
        del manifest["stages"]

    bundle = load_bundle(tampered(tiny_bundle, tmp_path / "c", state_without_stages))  # consistent in itself...
    with pytest.raises(BundleError, match="in the graph"):  # ...but not with the graph
        VelocityModel(bundle)


def test_stages_that_do_not_fit_together_are_refused(tiny_bundle, tmp_path):
    with pytest.raises(BundleError, match="state.onnx has sha256"):
        load_bundle(tampered(tiny_bundle, tmp_path / "a", flip_a_byte("state.onnx")))

    def lose_handoff(copy, manifest):
        del manifest["stages"]["state"]["inputs"]["token_keys"]

    with pytest.raises(BundleError, match="handoff"):
        load_bundle(tampered(tiny_bundle, tmp_path / "b", lose_handoff))

    def lose_carried(copy, manifest):
        del manifest["stages"]["state"]["outputs"]["next_state_values"]

    with pytest.raises(BundleError, match="give the next state and next_state_keys, next_state_values"):
        load_bundle(tampered(tiny_bundle, tmp_path / "e", lose_carried))

    def escape(copy, manifest):
        manifest["stages"]["state"]["file"] = "../state.onnx"

    with pytest.raises(BundleError, match="plain .onnx file name"):
        load_bundle(tampered(tiny_bundle, tmp_path / "c", escape))

    def swap(copy, manifest):  # each file checks out, but the graphs are not what the stages declare
        manifest["stages"]["velocity"]["file"], manifest["stages"]["state"]["file"] = "state.onnx", "velocity.onnx"
        manifest["stages"]["velocity"]["sha256"], manifest["stages"]["state"]["sha256"] = (
            manifest["stages"]["state"]["sha256"], manifest["stages"]["velocity"]["sha256"])

    with pytest.raises(BundleError, match="differ from the manifest"):
        VelocityModel(load_bundle(tampered(tiny_bundle, tmp_path / "d", swap)))


def test_a_bundle_staged_in_the_earlier_two_stage_form_runs_whole(tiny_bundle, tmp_path, caplog):
    """Bundles exported before the state keys stage existed still run: model.onnx, whole."""
    def two_stages(copy, manifest):
        del manifest["stages"]["state_keys"]
        (copy / "state_keys.onnx").unlink()

    bundle = load_bundle(tampered(tiny_bundle, tmp_path / "a", two_stages))
    assert bundle.staged is None and "earlier two-stage form" in caplog.text
    assert bundle.files == ("manifest.json", "model.onnx")
    runtime = VelocityModel(bundle)
    staged = VelocityModel(load_bundle(tiny_bundle))
    window = np.random.default_rng(0).normal(size=(200, 9)).astype(np.float32)
    for _ in range(3):
        np.testing.assert_allclose(runtime.step(window), staged.step(window), atol=1e-5)


def test_a_bundle_without_a_model_or_with_another_format_is_refused(tiny_bundle, tmp_path):
    with pytest.raises(BundleError, match="no model.onnx"):
        load_bundle(tampered(tiny_bundle, tmp_path / "a", lambda copy, m: (copy / "model.onnx").unlink()))

    def future(copy, manifest):
        manifest["format"] = "neurit-bundle/9"

    with pytest.raises(BundleError, match="neurit-bundle/9"):
        load_bundle(tampered(tiny_bundle, tmp_path / "b", future))


def test_gpu_mode_without_a_gpu_fails_clearly_unless_fallback_is_allowed(tiny_bundle):
    with pytest.raises(GpuUnavailable, match="neither TensorRT nor CUDA"):
        VelocityModel(load_bundle(tiny_bundle), mode="gpu")
    fallback = VelocityModel(load_bundle(tiny_bundle), mode="gpu", allow_cpu_fallback=True)
    assert fallback.mode == "cpu" and fallback.providers == ["CPUExecutionProvider"]


def test_the_shipped_6axis_checkpoint_is_the_network_of_the_shipped_6axis_bundle():
    """README step 2 fine-tunes from models/default-6axis.pt: it must be the network that
    models/default-6axis runs, with the same features, and carry no optimiser state."""
    from pathlib import Path

    from export.onnx_export import stream_onnx, stream_torch

    models = Path(__file__).resolve().parents[1] / "models"
    bundle = load_bundle(models / "default-6axis")
    model, spec, ckpt = load_checkpoint(models / "default-6axis.pt")
    assert len(bundle.manifest["channels"]) == 6 and not spec.magnetometer
    assert spec.to_dict() == bundle.manifest["features"] and "optimizer" not in ckpt
    windows = np.random.default_rng(0).standard_normal((3, spec.window, 6)).astype(np.float32)
    state_shape = tuple(bundle.manifest["state"][0]["shape"])
    np.testing.assert_allclose(stream_onnx(bundle.path / "model.onnx", windows, state_shape), stream_torch(model, windows), atol=1e-4)
