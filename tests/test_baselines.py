"""The paper's baselines and TF-BRT's ablations: they step, export through the bundle path
and match PyTorch; the classical filters behave as their physics says; budgeted training."""
from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from benchmarks.classical import ConstrainedEKF, StrapdownNDI
from edge.inference.bundle import load_bundle
from edge.offline.evaluation import track
from edge.inference.runtime import VelocityModel
from export.architectures import MODEL_CONFIGS, build_network, config_from_dict, is_stateful
from export.model import parameter_count
from export.onnx_export import export_bundle, export_onnx, stream_onnx, stream_torch
from firmware_io.recording import GroundTruth, Recording

BASELINES = ("ionet", "ronin-lstm", "ronin-resnet", "llio", "units", "rfnet")


@pytest.mark.parametrize("name", BASELINES + ("paper-self-attention",))
def test_stateless_networks_export_and_match_pytorch(name, tmp_path):
    torch.manual_seed(0)
    cfg = MODEL_CONFIGS[name].with_channels(6)
    net = build_network(cfg).eval()
    assert not is_stateful(net) and config_from_dict(cfg.architecture, cfg.to_dict()) == cfg
    windows = np.random.default_rng(0).standard_normal((4, cfg.window, 6)).astype(np.float32)
    path = tmp_path / "model.onnx"
    export_onnx(net, path, ir_version=None)
    reference = stream_torch(net, windows)
    assert reference.shape == (4, cfg.window, 2)
    np.testing.assert_allclose(stream_onnx(path, windows, None), reference, atol=1e-4)


def test_baselines_have_the_sizes_the_paper_and_their_code_give():
    params = {name: parameter_count(build_network(MODEL_CONFIGS[name].with_channels(6))) for name in BASELINES}
    assert abs(params["ronin-lstm"] / 0.22e6 - 1) < 0.05  # the paper's Table "Model Complexity": RoNIN 0.22 M
    assert 4e6 < params["ronin-resnet"] < 5e6  # RoNIN's ResNet-18 with its fully connected head
    assert params["units"] < 165.9e6 / 100  # scaled down from the paper's 165.9 M, at least a hundredfold


def test_window_networks_hold_one_velocity_over_the_window():
    for name in ("ionet", "ronin-resnet", "llio", "units", "rfnet"):
        net = build_network(MODEL_CONFIGS[name].with_channels(6)).eval()
        with torch.no_grad():
            v, state = net.step(torch.randn(2, 200, 6), None)
        assert state is None and torch.equal(v, v[:, :1].expand_as(v)), name


def test_ablations_change_what_they_say():
    torch.manual_seed(0)
    full = build_network(MODEL_CONFIGS["tiny"])
    time_only = build_network(type(full.cfg)(**{**full.cfg.to_dict(), "frequency": False}))
    time_only.load_state_dict(full.state_dict())
    x = torch.randn(1, 200, 9)
    p = time_only.input
    with torch.no_grad():
        assert (full.input(x) - p(x)).abs().max() > 1e-3  # the DCT branch is gone...
        torch.testing.assert_close(p(x), p.merge(0.5 * p.time(x) + 0.5 * p.freq(x)))  # ...and reads the window itself
    assert build_network(MODEL_CONFIGS["paper-self-attention"]).initial_state(1) is None


def straight_line(seconds: float = 20.0, rate_hz: float = 200.0, still_s: float = 4.0, accel_s: float = 2.0,
                  accel_mps2: float = 0.5) -> Recording:
    """Level, heading +x: still for ``still_s``, accelerating along x for ``accel_s``, then cruising."""
    n = int(seconds * rate_hz)
    t = np.arange(n) / rate_hz
    moving = np.clip(t - still_s, 0.0, None)
    a = np.where((t >= still_s) & (t < still_s + accel_s), accel_mps2, 0.0)
    x = 0.5 * accel_mps2 * np.minimum(moving, accel_s) ** 2 + accel_mps2 * accel_s * np.clip(moving - accel_s, 0.0, None)
    acc = np.column_stack([a, np.zeros(n), np.full(n, 9.80665)])
    quat = np.tile([1.0, 0, 0, 0], (n, 1))
    mag = np.tile([20.0, 0.0, -40.0], (n, 1))
    pos = np.column_stack([x, np.zeros(n), np.zeros(n)])
    return Recording(t, np.zeros((n, 3)), acc, mag, quat, GroundTruth(t, pos, quat), {"rate_hz": rate_hz})


def test_strapdown_integrates_acceleration_twice():
    rec = straight_line()
    trajectory = track(StrapdownNDI(), rec)
    assert trajectory.vel_mps[-1, 0] == pytest.approx(1.0, rel=0.01)
    assert abs(trajectory.pos_m[-1, 0] - rec.groundtruth.pos_m[-1, 0]) < 0.1 and abs(trajectory.pos_m[-1, 1]) < 1e-6


def test_ekf_holds_still_and_keeps_a_wheeled_robot_from_sliding_sideways():
    rec = straight_line()
    # sensor noise, and the shaking of a moving robot
    rng = np.random.default_rng(0)
    noise = rng.normal(0, 0.01, rec.acc_mps2.shape) + (rec.t_s >= 4.0)[:, None] * rng.normal(0, 0.3, rec.acc_mps2.shape)
    noisy = Recording(rec.t_s, rec.gyro_radps, rec.acc_mps2 + noise, rec.mag_uT, rec.quat_wxyz, rec.groundtruth, rec.info)
    trajectory = track(ConstrainedEKF(), noisy)
    still = trajectory.t_s < 3.5
    assert np.abs(trajectory.vel_mps[still]).max() < 0.02  # zero-velocity updates
    assert np.abs(trajectory.vel_mps[:, 1]).max() < 0.05  # the non-holonomic constraint
    # Speeding up shows along x; the attitude filter, which reads the accelerometer as gravity,
    # takes part of a sustained acceleration for tilt (the weakness of this classical design).
    at_6s = trajectory.vel_mps[np.searchsorted(trajectory.t_s, 6.0)]
    assert 0.4 < at_6s[0] < 1.05 and abs(at_6s[1]) < 0.05


@pytest.mark.slow
def test_a_budgeted_run_validates_ten_times_and_exports_a_stateless_bundle(tiny_dataset, tmp_path):
    from export.train import main as train_main

    out = tmp_path / "run"
    assert train_main(["--data", str(tiny_dataset), "--config", "rfnet", "--out", str(out), "--budget-min", "0.1",
                       "--no-magnetometer", "--threads", "1", "--batch", "16"]) == 0
    records = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    assert [r["round"] for r in records] == list(range(1, 11))
    assert 6.0 <= records[-1]["train_seconds"] < 9.0  # CPU seconds, validation not counted
    progress = json.loads((out / "progress.json").read_text())
    assert progress["budget_seconds"] == pytest.approx(6.0) and progress["steps"] == records[-1]["steps"]
    manifest = export_bundle(out / "best.pt", tmp_path / "bundle", data=tiny_dataset, test_metrics=False)
    assert manifest["state"] == [] and manifest["architecture"] == "rfnet" and manifest["features"]["magnetometer"] is False
    model = VelocityModel(load_bundle(tmp_path / "bundle"))
    assert model.step(np.zeros((200, 6), dtype=np.float32)).shape == (200, 2)
