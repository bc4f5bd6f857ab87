"""The paper's research TF-BRT exported to ONNX from a checkout, to step beside ours.

The authors' code (``NeurIT-Project/NeurIT``, GPL-3.0) is neither copied nor shipped here:
``export_research`` imports it from the checkout a user names (``--research PATH``), builds
the network as its ``tf-brt.py`` does for the NeurIT dataset, and exports one step (window
and state in, velocity and next state out) at opset 17 for plain onnxruntime, as a user of
that code would deploy it. Its ``torch_dct.dct`` goes through ``torch.fft``, which the ONNX
exporter cannot take; it is given the same orthonormal DCT-II as a matrix product
(``export.model.dct_matrix``), which is what ours does too.

The checkout's imports (einops, entmax, torch-dct, torchtyping, typeguard<3) must be
installed: ``pip install einops entmax torch-dct torchtyping 'typeguard<3'``.
"""
from __future__ import annotations

import importlib
import subprocess
import sys
import types
import warnings
from pathlib import Path

import torch

from export.model import dct_matrix

SOURCE = Path("tf-brt/source")
REQUIREMENTS = "pip install einops entmax torch-dct torchtyping 'typeguard<3'"
# tf-brt.py's network for the NeurIT dataset: 200-sample windows of 9 channels, one block.
PAPER_NETWORK = {"out_dim": 2, "input_dim": 9, "encoder_dim": 128, "state_dim": 128, "head_dim": 128, "state_length": 200,
                 "num_attention_heads": 8, "conv_kernel_size": 21, "num_encoder_layers": 1, "time_length": 200}


class ResearchCodeError(RuntimeError):
    """The checkout is not the research code, or what it imports is missing."""


class _Step(torch.nn.Module):
    """One window and the state in; the velocity and the next state out (the research
    network also returns its intermediate features, which a deployment drops)."""

    def __init__(self, network: torch.nn.Module) -> None:
        super().__init__()
        self.network = network

    def forward(self, imu: torch.Tensor, state: torch.Tensor):
        velocity, next_state, *_ = self.network(imu, state)
        return velocity, next_state


def research_network(checkout: Path) -> torch.nn.Module:
    """The research TF-BRT with fresh weights (speed does not depend on them), in eval mode."""
    source = Path(checkout) / SOURCE
    if not (source / "network_model.py").is_file():
        raise ResearchCodeError(f"{checkout}: no {SOURCE / 'network_model.py'}: not a checkout of NeurIT-Project/NeurIT")
    sys.path.insert(0, str(source))
    try:
        network_model = importlib.import_module("network_model")
    except ImportError as exc:
        raise ResearchCodeError(f"the research code needs {exc.name}: {REQUIREMENTS}") from exc
    finally:
        sys.path.remove(str(source))
    dct = dct_matrix(PAPER_NETWORK["time_length"])
    # its module's name for torch_dct, given the same transform along the last axis (orthonormal)
    network_model.dct = types.SimpleNamespace(dct=lambda x, norm=None: torch.matmul(x, dct.T))
    torch.manual_seed(0)
    return network_model.TFBlockTranformer(**PAPER_NETWORK).eval()


def checkout_commit(checkout: Path) -> str | None:
    """The checkout's commit, for the result to name what was stepped (None outside git)."""
    done = subprocess.run(["git", "-C", str(checkout), "rev-parse", "HEAD"], capture_output=True, text=True)
    return done.stdout.strip() if done.returncode == 0 else None


def export_research(checkout: Path, out: Path) -> Path:
    """``out``: the research step as ONNX (inputs ``imu``, ``state``; outputs ``velocity``, ``next_state``)."""
    network = research_network(checkout)
    n, d = PAPER_NETWORK["time_length"], PAPER_NETWORK["state_dim"]
    example = (torch.zeros(1, n, PAPER_NETWORK["input_dim"]), torch.zeros(1, PAPER_NETWORK["state_length"], d))
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # its tracer warnings are about the research code's Python branches
        torch.onnx.export(_Step(network), example, str(out), input_names=["imu", "state"], output_names=["velocity", "next_state"],
                          opset_version=17, dynamo=False)
    return out
