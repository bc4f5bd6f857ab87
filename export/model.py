"""TF-BRT: the time-frequency block-recurrent transformer of the NeurIT paper.

One window X (B, L, D) of IMU features and the recurrent state S (B, Ls, d) go in; the
per-sample velocity V (B, L, 2) and the next state come out:

    M     = Linear(0.5 f_t(X) + 0.5 f_f(DCT X))          time-frequency input projection
    E     = LayerNorm(M)
    E', S' = BlockRecurrentLayer(E, S)                    tokens and state attend each other
    E''   = E' + ConvModule(E') ; + MHSA(.) ; + FFN(.)    conformer-style, pre-norm residuals
    V     = OutputMLP(LayerNorm(E''))

Everything is plain tensor algebra (no ``nn.MultiheadAttention``, no ``torch.fft``), so it
exports to ONNX with the state as an explicit input and output.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from functools import partial
from typing import ClassVar

import torch
import torch.nn.functional as F
from torch import nn

# Keys and values (B, H, n, hd) of the state or of the tokens: what both directions share.
KeysValues = tuple[torch.Tensor, torch.Tensor]
# The causal mask's value: its exp underflows to exactly 0 in fp32, as -inf does, and it
# is finite in half precision (an fp16 engine's constants must be; fp32's -finfo.max is not).
MASKED = -1e4
# The staged step's tensors between its graphs: the state's keys and values go from one
# step's state stage (as next_state_keys, next_state_values) to the next step's velocity
# and state stages; the tokens' from the velocity stage to the state stage.
STATE_KEYS_NAMES = ("state_keys", "state_values")
TOKEN_KEYS_NAMES = ("token_keys", "token_values")


class NetworkConfig:
    """What every network configuration has: a window, a channel count, and a dict form
    for checkpoints and manifests. Subclasses are frozen dataclasses naming their
    ``architecture``."""

    architecture: ClassVar[str]

    def with_channels(self, channels: int):
        return replace(self, channels=channels)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict):
        defaults = cls()
        return cls(**{k: tuple(v) if isinstance(getattr(defaults, k, None), tuple) else v for k, v in d.items()})


@dataclass(frozen=True)
class TFBRTConfig(NetworkConfig):
    """The paper's TF-BRT; ``frequency`` and ``recurrent`` off are its ablations: two
    time-domain input branches instead of time and DCT, and plain self-attention (no
    state) instead of the block-recurrent layer. ``head_dim`` sizes the block-recurrent
    layer's heads (8 of 64, as the paper); ``attention_head_dim`` the conformer
    self-attention's, d_model / heads as in the research code (None: ``head_dim``, what
    bundles exported before it existed were trained with)."""

    architecture: ClassVar[str] = "tfbrt"
    window: int = 200
    channels: int = 9
    d_model: int = 128
    heads: int = 8
    head_dim: int = 64
    state_len: int = 200
    input_hidden: int = 64
    conv_kernel: int = 21
    ff_hidden: int = 512
    dropout: float = 0.1
    out_hidden: tuple[int, int] = (32, 16)
    attention_head_dim: int | None = None
    frequency: bool = True
    recurrent: bool = True


CONFIGS = {
    "paper": TFBRTConfig(attention_head_dim=16),
    "paper-time-only": TFBRTConfig(attention_head_dim=16, frequency=False),
    "paper-self-attention": TFBRTConfig(attention_head_dim=16, recurrent=False),
    "small": TFBRTConfig(d_model=64, heads=4, head_dim=32, state_len=64, input_hidden=32, conv_kernel=15, ff_hidden=256),
    "tiny": TFBRTConfig(d_model=32, heads=2, head_dim=16, state_len=16, input_hidden=16, conv_kernel=9, ff_hidden=64, out_hidden=(16, 8)),
}


def dct_matrix(n: int) -> torch.Tensor:
    """Orthonormal DCT-II as an (n, n) matrix: DCT(x) = C @ x along time."""
    k = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(n, dtype=torch.float64)[None, :]
    c = torch.cos(math.pi * (i + 0.5) * k / n) * math.sqrt(2.0 / n)
    c[0] /= math.sqrt(2.0)
    return c.float()


class TimeFrequencyProjection(nn.Module):
    """M = W (0.5 f_t(X) + 0.5 f_f(DCT X)) + b; without ``frequency``, f_f reads X too."""

    def __init__(self, cfg: TFBRTConfig) -> None:
        super().__init__()

        def mlp() -> nn.Sequential:
            return nn.Sequential(nn.Linear(cfg.channels, cfg.input_hidden), nn.ReLU(), nn.Linear(cfg.input_hidden, cfg.d_model), nn.ReLU())

        self.time, self.freq = mlp(), mlp()
        self.merge = nn.Linear(cfg.d_model, cfg.d_model)
        self.frequency = cfg.frequency
        self.register_buffer("dct", dct_matrix(cfg.window), persistent=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, L, D)
        second = torch.matmul(self.dct, x) if self.frequency else x  # (B, L, D), DCT along time
        return self.merge(0.5 * self.time(x) + 0.5 * self.freq(second))


class Rotary(nn.Module):
    """Rotary position encoding for sequences of a fixed length: each pair of dimensions
    (x0, x1) at position p turned by p * theta_i to (x0 cos - x1 sin, x1 cos + x0 sin).

    The weights were trained with pairs as adjacent dimensions (2i, 2i + 1). ``halves``
    reorders a projection's output dimensions so that pair i is (i, i + hd/2): queries and
    keys reordered alike keep every q k^T, and ``rotate`` then turns a projection by
    swapping its halves, the sign in the sine, with no second product."""

    def __init__(self, length: int, head_dim: int) -> None:
        super().__init__()
        inv_freq = 1.0 / (10000 ** (torch.arange(0, head_dim, 2, dtype=torch.float64) / head_dim))
        angles = torch.arange(length, dtype=torch.float64)[:, None] * inv_freq[None, :]  # (n, hd/2)
        self.register_buffer("cos", angles.cos().repeat(1, 2).float(), persistent=False)
        self.register_buffer("sin", torch.cat((-angles.sin(), angles.sin()), dim=-1).float(), persistent=False)
        self.register_buffer("to_halves", torch.cat((torch.arange(0, head_dim, 2), torch.arange(1, head_dim, 2))), persistent=False)

    def halves(self, w: torch.Tensor) -> torch.Tensor:
        """Head-major weights (H, d, hd) with their output dimensions in ``rotate``'s pair order."""
        return w[..., self.to_halves]

    def rotate(self, x: torch.Tensor) -> torch.Tensor:  # x: (B, H, n, hd), pairs as ``halves``
        first, second = x.chunk(2, dim=-1)
        # in x's precision: under bf16 autocast, fp32 tables would promote the heads to fp32
        return x * self.cos.to(x.dtype) + torch.cat((second, first), dim=-1) * self.sin.to(x.dtype)


def head_major(weight: torch.Tensor, heads: int) -> torch.Tensor:
    """A bias-free projection's weight (H hd, d) as (H, d, hd): x (B, 1, n, d) times it gives
    the heads (B, H, n, hd) with no activation split, reshaped or transposed."""
    return weight.unflatten(0, (heads, -1)).transpose(1, 2)


def project_heads(x: torch.Tensor, weight: torch.Tensor, training: bool) -> torch.Tensor:
    """x (B, n, d) through head-major weights (H, d, hd) -> the heads (B, H, n, hd). The
    exported graph multiplies x (B, 1, n, d) by them directly, with no transpose; training
    takes one (B n, d) x (d, H hd) product instead, because autograd differentiates a
    product broadcast over B and H as many small ones and sums them (slow on a CPU)."""
    if training:
        return F.linear(x, weight.transpose(1, 2).flatten(0, 1)).unflatten(-1, (weight.shape[0], -1)).transpose(1, 2)
    return torch.matmul(x.unsqueeze(1), weight)


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, scale: float, bias: torch.Tensor | None = None) -> torch.Tensor:
    """softmax((q scale) k^T + bias) v over (B, H, n, hd) tensors; scale is 1 / sqrt(hd),
    applied to the queries (hd wide) rather than the scores (n wide)."""
    scores = torch.matmul(q * scale, k.transpose(-1, -2))
    if bias is not None:
        scores = scores + bias.to(scores.dtype)
    # In the scores' precision: bf16 autocast would run softmax in fp32 and cast the
    # (B, H, n, n) probabilities back for the product (torch accumulates in fp32 anyway).
    with torch.autocast(q.device.type, enabled=False):
        weights = torch.softmax(scores, dim=-1)
    return torch.matmul(weights, v)


class BlockRecurrentLayer(nn.Module):
    """Tokens attend to themselves and to the state; the state attends to itself and to the
    tokens and is updated through LSTM-style gates (Hutchins et al., 2022).

        H_e  = Cat(SelfAttn(RoPE(E)), CrossAttn(E -> S)) ; E' = E + Proj_e(H_e) ; E' = E' + MLP(E')
        H_s  = Cat(SelfAttn(RoPE(S)), CrossAttn(S -> E)) ; h = Proj_s(H_s)
        S~   = Gate(S, h)       ;  S' = Gate(S~, MLP_s(S~))
        Gate(S, h) = sigmoid(W_f h + 1) * S + sigmoid(W_i h - 1) * tanh(W_z h)
    In the horizontal direction gates take the place of the residual connections, after the
    attention and after the MLP, as in the block-recurrent transformer. Keys and values of tokens and of the state are computed once and shared by both
    directions; each direction has its own queries.

    The projections are the Linear layers' weights read head-major, x (B, 1, n, d) times
    (H, d, hd), so that the heads come out of the product itself and no activation is
    split, reshaped or transposed on the way in (and a checkpoint's weights are as ever).
    """

    def __init__(self, cfg: TFBRTConfig) -> None:
        super().__init__()
        inner = cfg.heads * cfg.head_dim
        self.heads = cfg.heads
        self.scale = 1.0 / math.sqrt(cfg.head_dim)
        self.norm_state = nn.LayerNorm(cfg.d_model)
        self.kv_tokens = nn.Linear(cfg.d_model, 2 * inner, bias=False)
        self.kv_state = nn.Linear(cfg.d_model, 2 * inner, bias=False)
        self.q_tokens = nn.Linear(cfg.d_model, 2 * inner, bias=False)  # self and cross queries
        self.q_state = nn.Linear(cfg.d_model, 2 * inner, bias=False)
        self.rope_tokens = Rotary(cfg.window, cfg.head_dim)
        self.rope_state = Rotary(cfg.state_len, cfg.head_dim)
        self.proj_tokens = nn.Linear(2 * inner, cfg.d_model)
        self.proj_state = nn.Linear(2 * inner, cfg.d_model)
        self.mlp = nn.Sequential(nn.LayerNorm(cfg.d_model), nn.Linear(cfg.d_model, cfg.ff_hidden), nn.GELU(), nn.Linear(cfg.ff_hidden, cfg.d_model))
        self.state_mlp = nn.Sequential(nn.LayerNorm(cfg.d_model), nn.Linear(cfg.d_model, cfg.ff_hidden), nn.GELU(), nn.Linear(cfg.ff_hidden, cfg.d_model))
        self.gate_attention = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.gate_mlp = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.dropout = nn.Dropout(cfg.dropout)
        causal = torch.full((cfg.window, cfg.window), MASKED).triu(1)
        self.register_buffer("causal", causal, persistent=False)

    @staticmethod
    def _gate(gates: nn.Linear, s: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """LSTM-style: forget gate biased open (+1), input gate biased shut (-1)."""
        z, i, f = gates(h).chunk(3, dim=-1)
        return torch.sigmoid(f + 1.0) * s + torch.sigmoid(i - 1.0) * torch.tanh(z)

    def _heads(self, linear: nn.Linear) -> tuple[torch.Tensor, torch.Tensor]:
        """A bias-free Linear (d -> 2 H hd) as its two halves' weights, head-major (H, d, hd)."""
        return tuple(head_major(w, self.heads) for w in linear.weight.chunk(2, dim=0))

    def _queries(self, linear: nn.Linear) -> tuple[torch.Tensor, torch.Tensor]:
        """Both query weights, head-major, in the rotation's pair order (``Rotary.halves``)."""
        return tuple(self.rope_tokens.halves(w) for w in self._heads(linear))

    def _keys_values(self, linear: nn.Linear) -> tuple[torch.Tensor, torch.Tensor]:
        """Key weights in the queries' pair order and value weights as they are, head-major."""
        w_k, w_v = self._heads(linear)
        return self.rope_tokens.halves(w_k), w_v

    @staticmethod
    def _project_out(linear: nn.Linear, first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
        """linear(Cat(heads of first, heads of second)), (B, H, n, hd) each -> (B, n, d),
        as two products with the halves of its weight: no concatenated copy."""
        w_first, w_second = linear.weight.chunk(2, dim=1)
        merged = (t.transpose(1, 2).flatten(-2) for t in (first, second))  # (B, n, H*hd)
        return F.linear(next(merged), w_first, linear.bias) + F.linear(next(merged), w_second)

    def state_keys(self, s: torch.Tensor) -> KeysValues:
        """The state's keys and values, s (B, Ls, d) -> (B, H, Ls, hd) each: computed when the
        state is made, so that the next window's velocity does not wait for them."""
        s1 = self.norm_state(s)  # (B, Ls, d)
        w_k_s, w_v_s = self._keys_values(self.kv_state)
        return project_heads(s1, w_k_s, self.training), project_heads(s1, w_v_s, self.training)

    def tokens(self, e: torch.Tensor, state_kv: KeysValues) -> tuple[torch.Tensor, KeysValues]:
        """The token direction, all the velocity needs: e (B, L, d) and the state's keys and
        values -> E', and the tokens' keys and values, which the state direction reuses."""
        k_s, v_s = state_kv
        heads = partial(project_heads, e, training=self.training)  # weights (H, d, hd) -> (B, H, L, hd)
        w_k_e, w_v_e = self._keys_values(self.kv_tokens)
        w_q_ee, w_q_es = self._queries(self.q_tokens)
        k_e, v_e = heads(w_k_e), heads(w_v_e)
        rope = self.rope_tokens.rotate
        token_self = attend(rope(heads(w_q_ee)), rope(k_e), v_e, self.scale, self.causal)
        token_cross = attend(heads(w_q_es), k_s, v_s, self.scale)
        e = e + self.dropout(self._project_out(self.proj_tokens, token_self, token_cross))
        e = e + self.dropout(self.mlp(e))
        return e, (k_e, v_e)

    def state(self, s: torch.Tensor, state_kv: KeysValues, token_kv: KeysValues) -> torch.Tensor:
        """The state direction: s (B, Ls, d), its keys and values and the tokens' -> S'."""
        (k_s, v_s), (k_e, v_e) = state_kv, token_kv
        s1 = self.norm_state(s)  # (B, Ls, d)
        w_q_ss, w_q_se = self._queries(self.q_state)
        rope = self.rope_state.rotate
        state_self = attend(rope(project_heads(s1, w_q_ss, self.training)), rope(k_s), v_s, self.scale)
        state_cross = attend(project_heads(s1, w_q_se, self.training), k_e, v_e, self.scale)
        h = self._project_out(self.proj_state, state_self, state_cross)
        s = self._gate(self.gate_attention, s, h)
        return self._gate(self.gate_mlp, s, self.state_mlp(s))

    def forward(self, e: torch.Tensor, s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # e: (B, L, d) tokens; s: (B, Ls, d) state
        state_kv = self.state_keys(s)
        e, token_kv = self.tokens(e, state_kv)
        return e, self.state(s, state_kv, token_kv)


class SelfAttentionLayer(nn.Module):
    """The ablation of the block-recurrent layer: the same token path without the state,
    E' = E + Proj(SelfAttn(RoPE(E))) ; E' = E' + MLP(E')."""

    def __init__(self, cfg: TFBRTConfig) -> None:
        super().__init__()
        inner = cfg.heads * cfg.head_dim
        self.heads = cfg.heads
        self.scale = 1.0 / math.sqrt(cfg.head_dim)
        self.qkv = nn.Linear(cfg.d_model, 3 * inner, bias=False)
        self.rope = Rotary(cfg.window, cfg.head_dim)
        self.proj = nn.Linear(inner, cfg.d_model)
        self.mlp = nn.Sequential(nn.LayerNorm(cfg.d_model), nn.Linear(cfg.d_model, cfg.ff_hidden), nn.GELU(), nn.Linear(cfg.ff_hidden, cfg.d_model))
        self.dropout = nn.Dropout(cfg.dropout)
        self.register_buffer("causal", torch.full((cfg.window, cfg.window), MASKED).triu(1), persistent=False)

    def forward(self, e: torch.Tensor) -> torch.Tensor:  # (B, L, d)
        w_q, w_k, w_v = (head_major(w, self.heads) for w in self.qkv.weight.chunk(3, dim=0))
        rope = self.rope
        q, k = (rope.rotate(project_heads(e, rope.halves(w), self.training)) for w in (w_q, w_k))  # (B, H, L, hd)
        h = attend(q, k, project_heads(e, w_v, self.training), self.scale, self.causal).transpose(1, 2).flatten(-2)
        e = e + self.dropout(self.proj(h))
        return e + self.dropout(self.mlp(e))


class ConvModule(nn.Module):
    """LayerNorm, pointwise conv + GLU, depthwise conv, BatchNorm, Swish, pointwise conv."""

    def __init__(self, cfg: TFBRTConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.norm = nn.LayerNorm(d)
        self.pointwise_in = nn.Conv1d(d, 2 * d, 1)
        self.depthwise = nn.Conv1d(d, d, cfg.conv_kernel, padding=cfg.conv_kernel // 2, groups=d)
        self.batch_norm = nn.BatchNorm1d(d)
        self.pointwise_out = nn.Conv1d(d, d, 1)
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, L, d)
        y = self.norm(x).transpose(1, 2)  # (B, d, L)
        y = F.glu(self.pointwise_in(y), dim=1)
        y = F.silu(self.batch_norm(self.depthwise(y)))
        return self.dropout(self.pointwise_out(y).transpose(1, 2))


class RelativeSelfAttention(nn.Module):
    """LayerNorm, then multi-head self-attention with a learned bias per head and relative offset."""

    def __init__(self, cfg: TFBRTConfig) -> None:
        super().__init__()
        head_dim = cfg.attention_head_dim or cfg.head_dim
        self.heads = cfg.heads
        self.scale = 1.0 / math.sqrt(head_dim)
        inner = cfg.heads * head_dim
        self.norm = nn.LayerNorm(cfg.d_model)
        self.qkv = nn.Linear(cfg.d_model, 3 * inner, bias=False)
        self.out = nn.Linear(inner, cfg.d_model)
        self.rel_bias = nn.Parameter(torch.zeros(cfg.heads, 2 * cfg.window - 1))
        offsets = torch.arange(cfg.window)[None, :] - torch.arange(cfg.window)[:, None] + cfg.window - 1
        self.register_buffer("offsets", offsets, persistent=False)
        self.dropout = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # (B, L, d)
        q, k, v = (t.unflatten(-1, (self.heads, -1)).transpose(1, 2) for t in self.qkv(self.norm(x)).chunk(3, dim=-1))
        bias = self.rel_bias[:, self.offsets]  # (H, L, L)
        return self.dropout(self.out(attend(q, k, v, self.scale, bias).transpose(1, 2).flatten(-2)))


class FeedForward(nn.Module):
    def __init__(self, cfg: TFBRTConfig) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.LayerNorm(cfg.d_model), nn.Linear(cfg.d_model, cfg.ff_hidden), nn.SiLU(), nn.Dropout(cfg.dropout),
            nn.Linear(cfg.ff_hidden, cfg.d_model), nn.Dropout(cfg.dropout),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class TFBRT(nn.Module):
    def __init__(self, cfg: TFBRTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.input = TimeFrequencyProjection(cfg)
        self.norm_in = nn.LayerNorm(cfg.d_model)
        self.recurrent = BlockRecurrentLayer(cfg) if cfg.recurrent else SelfAttentionLayer(cfg)
        self.conv = ConvModule(cfg)
        self.attention = RelativeSelfAttention(cfg)
        self.feed_forward = FeedForward(cfg)
        self.norm_out = nn.LayerNorm(cfg.d_model)
        h1, h2 = cfg.out_hidden
        self.output = nn.Sequential(nn.Linear(cfg.d_model, h1), nn.GELU(), nn.Linear(h1, h2), nn.GELU(), nn.Linear(h2, 2))

    def initial_state(self, batch: int, device=None) -> torch.Tensor | None:
        """Zeros (B, Ls, d); None for the stateless ablation."""
        if not self.cfg.recurrent:
            return None
        return torch.zeros(batch, self.cfg.state_len, self.cfg.d_model, device=device)

    def step(self, x: torch.Tensor, state: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One window: x (B, L, D), state (B, Ls, d) -> velocity (B, L, 2), next state."""
        if not self.cfg.recurrent:
            return self._head(self.recurrent(self.norm_in(self.input(x)))), None
        state_kv = self.recurrent.state_keys(state)
        velocity, token_kv = self.velocity_stage(x, state_kv)
        return velocity, self.recurrent.state(state, state_kv, token_kv)

    def velocity_stage(self, x: torch.Tensor, state_kv: KeysValues) -> tuple[torch.Tensor, KeysValues]:
        """The velocity without the next state: x (B, L, D) and the state's keys and values
        -> velocity (B, L, 2) and the tokens' keys and values, which ``state_stage`` takes,
        so a runtime can publish the pose before it spends the rest of the step."""
        e, token_kv = self.recurrent.tokens(self.norm_in(self.input(x)), state_kv)
        return self._head(e), token_kv

    def state_stage(self, state: torch.Tensor, state_kv: KeysValues, token_kv: KeysValues) -> tuple[torch.Tensor, KeysValues]:
        """The rest of the step: the next state and already its keys and values, for the
        next window's velocity stage."""
        next_state = self.recurrent.state(state, state_kv, token_kv)
        return next_state, self.recurrent.state_keys(next_state)

    def _head(self, e: torch.Tensor) -> torch.Tensor:  # (B, L, d) -> velocity (B, L, 2)
        e = e + self.conv(e)
        e = e + self.attention(e)
        e = e + self.feed_forward(e)
        return self.output(self.norm_out(e))

    def forward(self, windows: torch.Tensor, state: torch.Tensor | None, detach_every: int = 0):
        return stream_windows(self, windows, state, detach_every)


def stream_windows(model: nn.Module, windows: torch.Tensor, state: torch.Tensor | None, detach_every: int = 0):
    """Consecutive windows (B, K, L, D) through ``model.step`` with the state carried through
    them -> velocities (B, K, L, 2) and the last state; the gradient flows back through
    ``detach_every`` windows of state (0: through all K). Every network here trains this way."""
    velocities = []
    for k in range(windows.shape[1]):
        if k and detach_every and state is not None and k % detach_every == 0:
            state = state.detach()
        v, state = model.step(windows[:, k], state)
        velocities.append(v)
    return torch.stack(velocities, dim=1), state


class StepModule(nn.Module):
    """The graph that is exported: one window (and the state) in, velocity (and the next state) out."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model

    def forward(self, imu: torch.Tensor, *state: torch.Tensor):
        velocity, next_state = self.model.step(imu, state[0] if state else None)
        return (velocity, next_state) if state else velocity


class StateKeysStage(nn.Module):
    """The exported graph that starts a stream: a state in, its keys and values out."""

    def __init__(self, model: TFBRT) -> None:
        super().__init__()
        self.model = model

    def forward(self, state: torch.Tensor):
        return self.model.recurrent.state_keys(state)


class VelocityStage(nn.Module):
    """The exported stage a pose waits for: imu and the state's keys and values in, velocity
    and the tokens' keys and values out."""

    def __init__(self, model: TFBRT) -> None:
        super().__init__()
        self.model = model

    def forward(self, imu: torch.Tensor, state_keys: torch.Tensor, state_values: torch.Tensor):
        velocity, token_kv = self.model.velocity_stage(imu, (state_keys, state_values))
        return (velocity, *token_kv)


class StateStage(nn.Module):
    """The exported stage after the pose: the state, its keys and values and the tokens' in;
    the next state and its keys and values out."""

    def __init__(self, model: TFBRT) -> None:
        super().__init__()
        self.model = model

    def forward(self, state: torch.Tensor, state_keys: torch.Tensor, state_values: torch.Tensor,
                token_keys: torch.Tensor, token_values: torch.Tensor):
        next_state, next_kv = self.model.state_stage(state, (state_keys, state_values), (token_keys, token_values))
        return (next_state, *next_kv)


def parameter_count(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())
