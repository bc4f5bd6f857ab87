"""The learned baselines of the NeurIT paper's Table "Evaluation on NeurIT Dataset", with
the step contract TF-BRT has, so each trains, exports and runs on the board the same way.

Every network reads one window X (B, L, C) of navigation-frame features (6 channels: the
paper feeds its baselines accelerometer and gyroscope only) and returns a velocity for
every sample (B, L, 2); none carries a state from window to window (``initial_state`` is
None), as in their original code. Networks that regress one motion per window repeat it
over the window's samples, so the integrated trajectory moves by exactly the regressed
displacement.

Where the original paper or code fixes a detail it is followed and cited below; where the
original is a classifier (UniTS, RF-Net) or its code is not public (IONet, LLIO), the
network follows the paper's description, at the size given in each config.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from export.model import NetworkConfig, stream_windows


class WindowNetwork(nn.Module):
    """A stateless network: ``step`` ignores and returns no state."""

    def initial_state(self, batch: int, device=None) -> None:
        return None

    def window_velocity(self, x: torch.Tensor) -> torch.Tensor:
        """(B, L, C) -> (B, L, 2)."""
        raise NotImplementedError

    def step(self, x: torch.Tensor, state: None = None) -> tuple[torch.Tensor, None]:
        return self.window_velocity(x), None

    def forward(self, windows: torch.Tensor, state: None = None, detach_every: int = 0):
        return stream_windows(self, windows, state, detach_every)


def repeat_over_window(velocity: torch.Tensor, window: int) -> torch.Tensor:
    """One velocity per window (B, 2) held over its samples (B, L, 2)."""
    return velocity.unsqueeze(1).repeat(1, window, 1)


# -- IONet -------------------------------------------------------------------------------


@dataclass(frozen=True)
class IONetConfig(NetworkConfig):
    architecture: ClassVar[str] = "ionet"
    window: int = 200
    channels: int = 6
    hidden: int = 96
    layers: int = 2


class IONet(WindowNetwork):
    """IONet (Chen et al., AAAI 2018, Sec. "Neural network model"): a 2-layer bidirectional
    LSTM of 96 units per direction reads the window; a fully connected layer on the last
    hidden states of both directions regresses the window's motion.

    IONet regresses a polar displacement (length, heading change) so that its output does
    not depend on the device's heading, and integrates the heading changes from a known
    start. The inputs here are already in the heading-agnostic navigation frame, so the
    same network regresses the window's displacement in that frame (as a velocity) and
    needs no starting heading; the loss is the displacement error, as IONet's.
    """

    def __init__(self, cfg: IONetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.lstm = nn.LSTM(cfg.channels, cfg.hidden, cfg.layers, batch_first=True, bidirectional=True)
        self.fc = nn.Linear(2 * cfg.hidden, 2)

    def window_velocity(self, x: torch.Tensor) -> torch.Tensor:
        _, (h, _) = self.lstm(x)  # h: (layers * 2, B, hidden)
        return repeat_over_window(self.fc(torch.cat([h[-2], h[-1]], dim=-1)), self.cfg.window)


# -- RoNIN LSTM --------------------------------------------------------------------------


@dataclass(frozen=True)
class RoninLSTMConfig(NetworkConfig):
    architecture: ClassVar[str] = "ronin-lstm"
    window: int = 200
    channels: int = 6
    hidden: int = 100
    layers: int = 3


class RoninLSTM(WindowNetwork):
    """RoNIN's LSTM (Yan et al., ICRA 2020; code ``source/model_temporal.py``,
    ``BilinearLSTMSeqNetwork``, the "lstm_bi" model the NeurIT paper lists as RoNIN
    (Bi-LSTM)): a bilinear layer mixes the channels (C, C -> 4C), a 3-layer LSTM of 100
    units reads the input and the mix, and two linear layers (-> 10 -> 2) read the LSTM's
    output beside them: a velocity for every sample. The hidden state starts at zero for
    every window, as in the original code; the loss is the velocity error."""

    def __init__(self, cfg: RoninLSTMConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.channels
        self.bilinear = nn.Bilinear(c, c, 4 * c)
        self.lstm = nn.LSTM(5 * c, cfg.hidden, cfg.layers, batch_first=True)
        self.out = nn.Sequential(nn.Linear(cfg.hidden + 5 * c, 10), nn.Linear(10, 2))

    def window_velocity(self, x: torch.Tensor) -> torch.Tensor:
        # x^T W_k x + b_k as one matmul over the outer product: ONNX has no bilinear operator
        outer = (x.unsqueeze(-1) * x.unsqueeze(-2)).flatten(-2)  # (B, L, C*C)
        mix = torch.matmul(outer, self.bilinear.weight.flatten(1).T) + self.bilinear.bias
        mixed = torch.cat([x, mix], dim=-1)  # (B, L, 5C)
        h, _ = self.lstm(mixed)
        return self.out(torch.cat([mixed, h], dim=-1))


# -- RoNIN ResNet ------------------------------------------------------------------------


@dataclass(frozen=True)
class RoninResNetConfig(NetworkConfig):
    architecture: ClassVar[str] = "ronin-resnet"
    window: int = 200
    channels: int = 6
    base: int = 64
    blocks: tuple[int, ...] = (2, 2, 2, 2)
    transition: int = 128
    fc_dim: int = 512
    dropout: float = 0.5


class BasicBlock1D(nn.Module):
    """conv3 -> BN -> ReLU -> conv3 -> BN, plus the (projected) input, -> ReLU."""

    def __init__(self, inputs: int, outputs: int, stride: int) -> None:
        super().__init__()
        self.conv1 = nn.Conv1d(inputs, outputs, 3, stride, padding=1, bias=False)
        self.bn1 = nn.BatchNorm1d(outputs)
        self.conv2 = nn.Conv1d(outputs, outputs, 3, padding=1, bias=False)
        self.bn2 = nn.BatchNorm1d(outputs)
        self.shortcut = nn.Identity() if stride == 1 and inputs == outputs else nn.Sequential(
            nn.Conv1d(inputs, outputs, 1, stride, bias=False), nn.BatchNorm1d(outputs))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(y + self.shortcut(x))


class RoninResNet(WindowNetwork):
    """RoNIN's ResNet-18 (code ``source/ronin_resnet.py``, ``get_model('resnet18')``): a
    stride-2 convolution of kernel 7 and a max-pool, four groups of two basic blocks
    (64, 128, 256, 512 channels, strides 1, 2, 2, 2), a 1x1 transition to 128 channels, and
    fully connected layers (512, 512, dropout 0.5) to one velocity per 200-sample window;
    the loss is the velocity error (RoNIN's MSE on the window's velocity)."""

    def __init__(self, cfg: RoninResNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.stem = nn.Sequential(nn.Conv1d(cfg.channels, cfg.base, 7, 2, padding=3, bias=False), nn.BatchNorm1d(cfg.base),
                                  nn.ReLU(), nn.MaxPool1d(3, 2, padding=1))
        layers, width = [], cfg.base
        for i, count in enumerate(cfg.blocks):
            out = cfg.base * 2**i
            for j in range(count):
                layers.append(BasicBlock1D(width, out, 2 if i > 0 and j == 0 else 1))
                width = out
        self.groups = nn.Sequential(*layers)
        self.transition = nn.Sequential(nn.Conv1d(width, cfg.transition, 1, bias=False), nn.BatchNorm1d(cfg.transition))
        length = self._length_after(cfg.window)
        self.head = nn.Sequential(nn.Linear(cfg.transition * length, cfg.fc_dim), nn.ReLU(), nn.Dropout(cfg.dropout),
                                  nn.Linear(cfg.fc_dim, cfg.fc_dim), nn.ReLU(), nn.Dropout(cfg.dropout), nn.Linear(cfg.fc_dim, 2))

    def _length_after(self, window: int) -> int:
        with torch.no_grad():
            return int(self.groups(self.stem(torch.zeros(1, self.cfg.channels, window))).shape[-1])

    def window_velocity(self, x: torch.Tensor) -> torch.Tensor:
        y = self.transition(self.groups(self.stem(x.transpose(1, 2))))  # (B, 128, 7)
        return repeat_over_window(self.head(y.flatten(1)), self.cfg.window)


# -- LLIO --------------------------------------------------------------------------------


@dataclass(frozen=True)
class LLIOConfig(NetworkConfig):
    architecture: ClassVar[str] = "llio"
    window: int = 200
    channels: int = 6
    patch: int = 10
    dim: int = 128
    blocks: int = 4
    expansion: int = 4


class Affine(nn.Module):
    """ResMLP's per-channel affine transform, alpha * x + beta, in place of a norm."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.alpha = nn.Parameter(torch.ones(dim))
        self.beta = nn.Parameter(torch.zeros(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.alpha * x + self.beta


class ResidualMLPBlock(nn.Module):
    """x + mix_tokens(Aff(x)); then x + MLP(Aff(x)) across channels (Touvron et al., 2021)."""

    def __init__(self, tokens: int, dim: int, expansion: int) -> None:
        super().__init__()
        self.norm_tokens, self.norm_channels = Affine(dim), Affine(dim)
        self.mix_tokens = nn.Linear(tokens, tokens)
        self.mlp = nn.Sequential(nn.Linear(dim, expansion * dim), nn.GELU(), nn.Linear(expansion * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, N, dim)
        x = x + self.mix_tokens(self.norm_tokens(x).transpose(1, 2)).transpose(1, 2)
        return x + self.mlp(self.norm_channels(x))


class LLIO(WindowNetwork):
    """LLIO (Wang et al., IEEE IoT Journal 2022): multilayer perceptrons in a residual
    arrangement regress the window's displacement. LLIO's code is not public; following its
    description this is a ResMLP over the window cut into 10-sample patches (20 tokens of
    128), four residual blocks, mean over tokens, and a linear layer to the window's
    velocity; the loss is the displacement error (LLIO also regresses a covariance for its
    filter, which has no consumer here)."""

    def __init__(self, cfg: LLIOConfig) -> None:
        super().__init__()
        if cfg.window % cfg.patch:
            raise ValueError(f"window {cfg.window} is not a whole number of {cfg.patch}-sample patches")
        self.cfg = cfg
        tokens = cfg.window // cfg.patch
        self.embed = nn.Linear(cfg.patch * cfg.channels, cfg.dim)
        self.blocks = nn.Sequential(*[ResidualMLPBlock(tokens, cfg.dim, cfg.expansion) for _ in range(cfg.blocks)])
        self.norm = Affine(cfg.dim)
        self.head = nn.Linear(cfg.dim, 2)

    def window_velocity(self, x: torch.Tensor) -> torch.Tensor:
        patches = x.reshape(x.shape[0], self.cfg.window // self.cfg.patch, self.cfg.patch * self.cfg.channels)
        y = self.norm(self.blocks(self.embed(patches))).mean(dim=1)
        return repeat_over_window(self.head(y), self.cfg.window)


# -- UniTS -------------------------------------------------------------------------------


@dataclass(frozen=True)
class UniTSConfig(NetworkConfig):
    architecture: ClassVar[str] = "units"
    window: int = 200
    channels: int = 6
    stft_windows: tuple[int, ...] = (16, 32, 64)
    hidden: int = 64
    fc_dim: int = 256


def fourier_kernels(channels: int, length: int) -> torch.Tensor:
    """Hann-windowed cosine and sine kernels of every frequency bin, per input channel:
    (channels * 2 * bins, 1, length), for a grouped convolution computing an STFT."""
    n = torch.arange(length, dtype=torch.float64)
    k = torch.arange(length // 2 + 1, dtype=torch.float64)[:, None]
    hann = 0.5 - 0.5 * torch.cos(2 * math.pi * n / length)
    basis = torch.cat([torch.cos(2 * math.pi * k * n / length), -torch.sin(2 * math.pi * k * n / length)]) * hann
    return basis.float().repeat(channels, 1).unsqueeze(1)


class LearnableSTFT(nn.Module):
    """UniTS's STFT layer: a strided convolution per channel whose kernels start as the
    windowed Fourier basis and are then trained; real and imaginary parts, then a 1x1
    convolution and two 3-tap convolutions over the frames."""

    def __init__(self, channels: int, length: int, hidden: int) -> None:
        super().__init__()
        bins = length // 2 + 1
        self.stft = nn.Conv1d(channels, channels * 2 * bins, length, stride=length // 2, groups=channels, bias=False)
        self.stft.weight.data.copy_(fourier_kernels(channels, length))
        self.net = nn.Sequential(
            nn.Conv1d(channels * 2 * bins, hidden, 1), nn.BatchNorm1d(hidden), nn.ReLU(),
            nn.Conv1d(hidden, hidden, 3, padding=1), nn.BatchNorm1d(hidden), nn.ReLU(),
            nn.Conv1d(hidden, hidden, 3, padding=1), nn.BatchNorm1d(hidden), nn.ReLU(),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, C, L) -> (B, 2 * hidden)
        y = self.net(self.stft(x))
        return torch.cat([y.mean(dim=-1), y.amax(dim=-1)], dim=-1)


class UniTS(WindowNetwork):
    """UniTS (Li et al., SenSys 2021): STFT layers at several window lengths, initialised
    from the Fourier basis and trained, beside a time-domain convolution branch; the scales'
    features are fused by learned weights and a fully connected head turns them into the
    window's velocity (UniTS classifies; here it regresses, with the velocity loss).

    The NeurIT paper's UniTS has 165.9 M parameters (its Table "Model Complexity"), which
    no CPU trains in a benchmark's budget; this one has three STFT scales (16, 32, 64
    samples) and 64 channels, about 0.2 M parameters (``neurit-bench`` reports the count).
    """

    def __init__(self, cfg: UniTSConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.scales = nn.ModuleList(LearnableSTFT(cfg.channels, n, cfg.hidden) for n in cfg.stft_windows)
        self.time = nn.Sequential(
            nn.Conv1d(cfg.channels, cfg.hidden, 5, stride=2, padding=2), nn.BatchNorm1d(cfg.hidden), nn.ReLU(),
            nn.Conv1d(cfg.hidden, cfg.hidden, 5, stride=2, padding=2), nn.BatchNorm1d(cfg.hidden), nn.ReLU(),
        )
        self.fusion = nn.Parameter(torch.zeros(len(cfg.stft_windows) + 1))
        self.head = nn.Sequential(nn.Linear(2 * cfg.hidden, cfg.fc_dim), nn.ReLU(), nn.Linear(cfg.fc_dim, 2))

    def window_velocity(self, x: torch.Tensor) -> torch.Tensor:
        x = x.transpose(1, 2)  # (B, C, L)
        t = self.time(x)
        branches = [scale(x) for scale in self.scales] + [torch.cat([t.mean(dim=-1), t.amax(dim=-1)], dim=-1)]
        weights = torch.softmax(self.fusion, dim=0).view(-1, 1, 1)  # (scales + 1, 1, 1)
        fused = torch.sum(weights * torch.stack(branches), dim=0)
        return repeat_over_window(self.head(fused), self.cfg.window)


# -- RF-Net ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RFNetConfig(NetworkConfig):
    architecture: ClassVar[str] = "rfnet"
    window: int = 200
    channels: int = 6
    hidden: int = 64
    fc_dim: int = 128


def dft_magnitude_matrices(length: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Real and imaginary DFT matrices (bins, length): a constant matmul exports to ONNX."""
    n = torch.arange(length, dtype=torch.float64)
    k = torch.arange(length // 2 + 1, dtype=torch.float64)[:, None]
    return torch.cos(2 * math.pi * k * n / length).float(), (-torch.sin(2 * math.pi * k * n / length)).float()


class RFNet(WindowNetwork):
    """RF-Net's dual-path base network (Ding et al., SenSys 2020): a time-domain path over
    the raw window and a frequency-domain path over its spectrum (log magnitude of the
    DFT), each a convolution stack, fused by attention over the two paths; a fully
    connected head gives the window's velocity. RF-Net's meta-learning for one-shot
    activity classes has no counterpart in regression and is left out; the loss is the
    velocity error. About 0.1 M parameters."""

    def __init__(self, cfg: RFNetConfig) -> None:
        super().__init__()
        self.cfg = cfg
        real, imag = dft_magnitude_matrices(cfg.window)
        self.register_buffer("dft_real", real, persistent=False)
        self.register_buffer("dft_imag", imag, persistent=False)

        def path() -> nn.Sequential:
            h = cfg.hidden
            return nn.Sequential(
                nn.Conv1d(cfg.channels, h, 5, stride=2, padding=2), nn.BatchNorm1d(h), nn.ReLU(),
                nn.Conv1d(h, h, 5, stride=2, padding=2), nn.BatchNorm1d(h), nn.ReLU(),
                nn.Conv1d(h, h, 3, padding=1), nn.BatchNorm1d(h), nn.ReLU(),
            )

        self.time, self.frequency = path(), path()
        self.score = nn.Linear(cfg.hidden, 1)
        self.head = nn.Sequential(nn.Linear(cfg.hidden, cfg.fc_dim), nn.ReLU(), nn.Linear(cfg.fc_dim, 2))

    def window_velocity(self, x: torch.Tensor) -> torch.Tensor:
        spectrum = torch.sqrt(torch.matmul(self.dft_real, x) ** 2 + torch.matmul(self.dft_imag, x) ** 2 + 1e-8)  # (B, bins, C)
        paths = torch.stack([self.time(x.transpose(1, 2)).mean(dim=-1),
                             self.frequency(torch.log1p(spectrum).transpose(1, 2)).mean(dim=-1)], dim=1)  # (B, 2, hidden)
        attention = torch.softmax(self.score(paths), dim=1)  # (B, 2, 1)
        return repeat_over_window(self.head((attention * paths).sum(dim=1)), self.cfg.window)
