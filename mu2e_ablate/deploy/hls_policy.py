"""The ``nn`` row's per-step network through hls4ml: its bit-accurate C simulation against torch.

hls4ml is an optional extra (``pip install 'hls4ml>=1.3,<2'``: its PyTorch frontend needs no
TensorFlow). ``hls_error`` converts the policy's mean action (the actor MLP and
``action_net``; features in, unclipped action out, as in ``onnx_policy``) with
``convert_from_pytorch_model``, builds the C simulation with the machine's C++ compiler
(``compile()``) and runs it (``predict()``). Only figures hls4ml gives without vendor tools
come out of here: no synthesis, no resource or latency report.
"""

from __future__ import annotations

import copy
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.torch_layers import FlattenExtractor

from mu2e_ablate.deploy.onnx_policy import torch_actions

INSTALL = "hls_error needs hls4ml (an optional extra): pip install 'hls4ml>=1.3,<2'"


def _hls4ml() -> Any:
    try:
        import hls4ml
    except ImportError:
        raise ImportError(INSTALL) from None
    return hls4ml


def mean_action_mlp(policy: BasePolicy) -> torch.nn.Sequential:
    """A copy of the mean action of ``policy`` as one ``Sequential`` (what hls4ml reads): the
    actor's hidden layers then ``action_net``; features (batch, n) in, action (batch, 1) out."""
    if not isinstance(policy, ActorCriticPolicy):
        raise TypeError(
            f"hls export takes a PPO/TRPO ActorCriticPolicy, not {type(policy).__name__}"
        )
    if not isinstance(policy.pi_features_extractor, FlattenExtractor):
        raise TypeError("hls export takes a policy whose features extractor is a flatten")
    layers = [*policy.mlp_extractor.policy_net, policy.action_net]
    return copy.deepcopy(torch.nn.Sequential(*layers)).cpu().eval()


def hls_actions(
    policy: BasePolicy,
    features: np.ndarray,
    *,
    precision: str = "ap_fixed<18,8>",
    table_size: int = 1024,
    output_dir: Path | None = None,
) -> np.ndarray:
    """hls4ml's C simulation of the mean action on ``features`` (batch, n; float32):
    (batch, 1) float64, the unclipped normalised command.

    ``precision``: the ``ap_fixed<W, I>`` (W bits, I of them integer bits with the sign) of
    every result and tanh table, and of the weights, biases and accumulators that hls4ml
    leaves at ``auto``; ``table_size``: entries of each tanh's lookup table. ``output_dir``: hls4ml's project (a temporary directory by default).

    Raises:
        ImportError: hls4ml is not installed (the message says how to install it).
    """
    hls4ml = _hls4ml()
    mlp = mean_action_mlp(policy)
    x = np.ascontiguousarray(features, dtype=np.float32)
    config = hls4ml.utils.config_from_pytorch_model(
        mlp, input_shape=(x.shape[1],), granularity="name", default_precision=precision
    )
    for layer in config["LayerName"].values():
        if "TableSize" in layer:  # a tanh: its lookup table in the same word
            layer["TableSize"] = table_size
            layer["Precision"]["table"] = precision
    with tempfile.TemporaryDirectory(prefix="hls4ml-") as scratch:
        model = hls4ml.converters.convert_from_pytorch_model(
            mlp,
            hls_config=config,
            output_dir=str(output_dir or Path(scratch) / "prj"),
            backend="Vivado",
            io_type="io_parallel",
        )
        model.compile()
        return np.asarray(model.predict(x), dtype=np.float64).reshape(len(x), 1)


def hls_error(
    policy: BasePolicy,
    features: np.ndarray,
    *,
    precision: str = "ap_fixed<18,8>",
    table_size: int = 1024,
    output_dir: Path | None = None,
) -> float:
    """max |hls4ml C simulation - torch| of the unclipped mean action over the rows of
    ``features``, in units of the normalised command (``hls_actions`` for the settings)."""
    hls = hls_actions(
        policy, features, precision=precision, table_size=table_size, output_dir=output_dir
    )
    return float(np.max(np.abs(hls - torch_actions(policy, features))))
