"""TF-BRT in PyTorch: shapes, parameters, the recurrent state, and training."""
from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from export.losses import CoVWeighting, orientation_loss, position_loss, velocity_loss, window_positions
from export.model import CONFIGS, TFBRT, Rotary, dct_matrix, parameter_count


def test_dct_matrix_is_orthonormal_dct_ii():
    c = dct_matrix(200).double()
    torch.testing.assert_close(c @ c.T, torch.eye(200, dtype=torch.float64), atol=1e-5, rtol=0)
    x = torch.randn(200, dtype=torch.float64)
    n = torch.arange(200, dtype=torch.float64)
    k = 7
    expected = np.sqrt(2 / 200) * torch.sum(x * torch.cos(np.pi * (n + 0.5) * k / 200))
    torch.testing.assert_close((c @ x)[k], expected, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name,params", [("paper", 1_443_530), ("small", 283_406), ("tiny", 43_400)])
def test_shapes_and_parameter_counts(name, params):
    cfg = CONFIGS[name]
    model = TFBRT(cfg)
    assert parameter_count(model) == params
    x = torch.randn(2, 3, cfg.window, cfg.channels)
    vel, state = model(x, model.initial_state(2))
    assert vel.shape == (2, 3, cfg.window, 2)
    assert state.shape == (2, cfg.state_len, cfg.d_model)


def test_paper_configuration_is_the_papers():
    cfg = CONFIGS["paper"]
    assert (cfg.d_model, cfg.heads, cfg.head_dim, cfg.state_len, cfg.conv_kernel, cfg.window, cfg.channels) == (128, 8, 64, 200, 21, 200, 9)
    # The conformer's self-attention has heads of d_model / heads, as in the research code;
    # that leaves 1.44 M of the paper's ~1.78 M parameters (the rest is in no equation the
    # paper gives).
    assert cfg.attention_head_dim == cfg.d_model // cfg.heads
    assert abs(parameter_count(TFBRT(cfg)) / 1.78e6 - 1) < 0.2


def test_state_changes_the_output_and_zero_state_is_a_fresh_start():
    torch.manual_seed(0)
    model = TFBRT(CONFIGS["tiny"]).eval()
    x = torch.randn(1, 200, 9)
    with torch.no_grad():
        fresh, next_state = model.step(x, model.initial_state(1))
        again, _ = model.step(x, torch.zeros_like(next_state))
        carried, _ = model.step(x, next_state)
    torch.testing.assert_close(fresh, again)
    assert (carried - fresh).abs().max() > 1e-4
    assert next_state.abs().max() > 0


def test_forward_carries_the_state_like_repeated_steps():
    torch.manual_seed(1)
    model = TFBRT(CONFIGS["tiny"]).eval()
    x = torch.randn(1, 4, 200, 9)
    with torch.no_grad():
        vel, final = model(x, model.initial_state(1))
        state = model.initial_state(1)
        for k in range(4):
            v, state = model.step(x[:, k], state)
            torch.testing.assert_close(vel[:, k], v)
    torch.testing.assert_close(final, state)


def test_rotary_in_halves_order_gives_the_scores_of_adjacent_pairs():
    """Queries and keys from weights reordered by ``halves`` and turned by ``rotate`` score
    exactly as RoPE over the trained layout: adjacent pairs (2i, 2i + 1) as complex numbers
    turned by p * theta_i."""
    torch.manual_seed(2)
    n, hd = 50, 16
    rope = Rotary(length=n, head_dim=hd)
    x = torch.randn(1, 1, n, 24, dtype=torch.float64)
    w_q, w_k = torch.randn(3, 24, hd, dtype=torch.float64), torch.randn(3, 24, hd, dtype=torch.float64)  # (H, d, hd)
    theta = 1.0 / 10000 ** (torch.arange(0, hd, 2, dtype=torch.float64) / hd)
    turn = torch.polar(torch.ones(n, hd // 2, dtype=torch.float64), torch.arange(n, dtype=torch.float64)[:, None] * theta)

    def reference(y: torch.Tensor) -> torch.Tensor:  # (..., n, hd) adjacent pairs -> turned, as real pairs
        return torch.view_as_real(torch.view_as_complex(y.unflatten(-1, (-1, 2)).contiguous()) * turn).flatten(-2)

    expected = reference(x @ w_q) @ reference(x @ w_k).transpose(-1, -2)
    rotated = rope.rotate(x @ rope.halves(w_q)) @ rope.rotate(x @ rope.halves(w_k)).transpose(-1, -2)
    torch.testing.assert_close(rotated, expected, rtol=1e-5, atol=1e-4)
    unordered = rope.rotate(x @ w_q) @ rope.rotate(x @ w_k).transpose(-1, -2)
    assert (unordered - expected).abs().max() > 1e-2  # the order matters


def test_the_stages_compute_the_step():
    """State keys, then the velocity stage and the state stage, give the step's velocity and
    next state, and the keys of that next state."""
    torch.manual_seed(3)
    model = TFBRT(CONFIGS["tiny"]).eval()
    x, state = torch.randn(1, 200, 9), torch.randn(1, 16, 32)
    with torch.no_grad():
        velocity, next_state = model.step(x, state)
        state_kv = model.recurrent.state_keys(state)
        staged_velocity, token_kv = model.velocity_stage(x, state_kv)
        staged_state, next_kv = model.state_stage(state, state_kv, token_kv)
        expected_kv = model.recurrent.state_keys(next_state)
    torch.testing.assert_close(staged_velocity, velocity)
    torch.testing.assert_close(staged_state, next_state)
    for got, expected in zip(next_kv, expected_kv):
        torch.testing.assert_close(got, expected)


def test_losses():
    vel_gt = torch.tensor([[[1.0, 0.0], [1.0, 0.0], [0.0, 0.0]]])
    dt = torch.full((1, 3), 0.5)
    pos_gt = torch.tensor([[[0.0, 0.0], [0.5, 0.0], [0.5, 0.0]]])
    assert velocity_loss(vel_gt, vel_gt) < 1e-5
    assert position_loss(vel_gt, pos_gt, dt) < 1e-5
    torch.testing.assert_close(window_positions(vel_gt, dt), pos_gt)
    opposite = -vel_gt
    assert orientation_loss(vel_gt, vel_gt) < 1e-2
    # two moving samples pointing backwards: |u - u_gt| = 2; the sample at rest does not count
    assert orientation_loss(opposite, vel_gt).item() == pytest.approx(2.0, rel=1e-2)
    assert torch.isfinite(orientation_loss(torch.zeros_like(vel_gt), vel_gt))


def test_cov_weighting_keeps_a_floor_and_favours_the_loss_that_moves():
    weighting = CoVWeighting(3, floor=0.2)
    rng = np.random.default_rng(0)
    for step in range(200):
        losses = torch.tensor([1.0 + 0.01 * rng.standard_normal(), 1.0 + 0.01 * rng.standard_normal(), 2.0 * 0.97**step])
        w = weighting.weights(losses)
    assert float(w.sum()) == pytest.approx(1.0)
    assert w[2] > w[0] and w[2] > w[1]
    assert float(w.min()) >= 0.2 - 1e-6


def test_a_tiny_run_learns(tiny_run):
    records = [json.loads(line) for line in (tiny_run / "log.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in records] == [1, 2, 3]
    assert records[-1]["train"]["velocity"] < records[0]["train"]["velocity"]
    assert (tiny_run / "best.pt").exists() and (tiny_run / "last.pt").exists()
    for key in ("ate_m", "rte_m", "pde", "aye"):
        assert np.isfinite(records[-1]["val"][key])


def test_resume_continues_the_run(tiny_run, tiny_dataset, tmp_path):
    import shutil

    from export.train import main as train_main

    run = tmp_path / "run"
    shutil.copytree(tiny_run, run)
    assert train_main(["--data", str(tiny_dataset), "--config", "tiny", "--out", str(run), "--epochs", "4"]) == 2  # exists
    assert train_main(["--data", str(tiny_dataset), "--config", "tiny", "--out", str(run), "--epochs", "4", "--resume"]) == 0
    epochs = [json.loads(line)["epoch"] for line in (run / "log.jsonl").read_text().splitlines()]
    assert epochs == [1, 2, 3, 4]


def test_precision_auto_takes_bf16_only_where_the_cpu_computes_it(monkeypatch):
    from export.data import DataError
    from export.train import resolve_precision

    cpu = torch.device("cpu")
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: {"avx512_bf16": True, "amx_bf16": False})
    assert resolve_precision("auto", cpu) == "bf16"
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: {"avx512_bf16": False, "amx_bf16": True})
    assert resolve_precision("auto", cpu) == "bf16"
    monkeypatch.setattr(torch.cpu, "get_capabilities", lambda: {"avx512_bf16": False, "amx_bf16": False, "avx512_f": True})
    assert resolve_precision("auto", cpu) == "fp32"
    assert resolve_precision("bf16", cpu) == "bf16" and resolve_precision("fp32", cpu) == "fp32"
    with pytest.raises(DataError, match="precision 'fp16': expected one of auto, bf16, fp32"):
        resolve_precision("fp16", cpu)


def test_a_bf16_run_keeps_fp32_weights_and_exports_within_parity(tiny_dataset, tmp_path):
    """Mixed precision on any CPU (emulated where not native): the weights, the checkpoint
    and the exported graph stay fp32, and the export's parity check against the network holds."""
    from export.onnx_export import export_bundle
    from export.train import main as train_main

    run = tmp_path / "run"
    assert train_main(["--data", str(tiny_dataset), "--config", "tiny", "--out", str(run), "--epochs", "2", "--seed", "1",
                       "--precision", "bf16"]) == 0
    assert json.loads((run / "run.json").read_text())["precision"] == "bf16"
    records = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["train"]["total"]) and np.isfinite(r["val"]["ate_m"]) for r in records)
    checkpoint = torch.load(run / "best.pt", weights_only=False)
    assert checkpoint["train_config"]["precision"] == "bf16"
    assert {t.dtype for t in checkpoint["model"].values() if t.is_floating_point()} == {torch.float32}
    manifest = export_bundle(run / "best.pt", tmp_path / "bundle", data=tiny_dataset, test_metrics=False)
    assert manifest["model"]["precision"] == "fp32"
    assert manifest["verification"]["fp32_max_abs_diff"] < manifest["verification"]["tolerance"]


def test_training_projects_the_heads_as_the_exported_graph_does():
    """The head projection's two forms (one product for autograd, head-major for the graph)."""
    from export.model import project_heads

    torch.manual_seed(0)
    x, weight = torch.randn(3, 50, 32), torch.randn(4, 32, 8)
    torch.testing.assert_close(project_heads(x, weight, training=True), project_heads(x, weight, training=False))
    assert project_heads(x, weight, training=True).shape == (3, 4, 50, 8)


def test_training_data_errors_are_clear(tmp_path):
    from export.train import main as train_main

    assert train_main(["--data", str(tmp_path), "--config", "tiny", "--out", str(tmp_path / "run")]) == 2


@pytest.mark.slow
def test_distributed_training_under_torchrun(tiny_dataset, tmp_path):
    out = tmp_path / "ddp"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m", "export.train",
           "--data", str(tiny_dataset), "--config", "tiny", "--out", str(out), "--epochs", "1"]
    result = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert result.returncode == 0, result.stderr[-2000:]
    run = json.loads((out / "run.json").read_text())
    assert run["world_size"] == 2
    assert (out / "best.pt").exists()
