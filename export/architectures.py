"""Every network this project trains, by configuration name, and how to build one.

A configuration name picks an architecture and its size: ``paper``, ``small`` and
``tiny`` are TF-BRT (``paper-time-only`` and ``paper-self-attention`` its ablations); the
rest are the paper's learned baselines (``export.baselines``). Checkpoints and manifests
record the architecture and its configuration, so a network can always be rebuilt.
"""
from __future__ import annotations

from torch import nn

from export.baselines import (IONet, IONetConfig, LLIO, LLIOConfig, RFNet, RFNetConfig, RoninLSTM, RoninLSTMConfig, RoninResNet,
                              RoninResNetConfig, UniTS, UniTSConfig)
from export.model import CONFIGS as TFBRT_CONFIGS
from export.model import TFBRT, NetworkConfig, TFBRTConfig

NETWORKS: dict[str, tuple[type[NetworkConfig], type[nn.Module]]] = {
    cfg.architecture: (cfg, net)
    for cfg, net in ((TFBRTConfig, TFBRT), (IONetConfig, IONet), (RoninLSTMConfig, RoninLSTM), (RoninResNetConfig, RoninResNet),
                     (LLIOConfig, LLIO), (UniTSConfig, UniTS), (RFNetConfig, RFNet))
}

MODEL_CONFIGS: dict[str, NetworkConfig] = {
    **TFBRT_CONFIGS,
    "ionet": IONetConfig(),
    "ronin-lstm": RoninLSTMConfig(),
    "ronin-resnet": RoninResNetConfig(),
    "llio": LLIOConfig(),
    "units": UniTSConfig(),
    "rfnet": RFNetConfig(),
}


class ArchitectureError(ValueError):
    pass


def build_network(cfg: NetworkConfig) -> nn.Module:
    return NETWORKS[cfg.architecture][1](cfg)


def config_from_dict(architecture: str, d: dict) -> NetworkConfig:
    if architecture not in NETWORKS:
        raise ArchitectureError(f"architecture {architecture!r} is not one of {', '.join(NETWORKS)}")
    return NETWORKS[architecture][0].from_dict(d)


def is_stateful(network: nn.Module) -> bool:
    return network.initial_state(1) is not None
