"""A trained agent's per-step network as an ONNX graph, checked with onnxruntime against the
agent's own deterministic action.

``mean_action_network`` writes the deterministic action of every actor the project trains
as one ``torch.nn.Sequential`` on the scaled features (what the exporter traces and hls4ml
reads): ``agents.controller.deterministic_action`` exactly, layer for layer:

- PPO, TRPO and BPTT's container (``ActorCriticPolicy``): ``mlp_extractor``'s actor then
  ``action_net`` (the mean action; the env clips it);
- SAC and TQC (SB3's ``Actor``): ``latent_pi``, ``mu`` (with gSDE its ``Hardtanh`` clip of
  the mean to [-2, 2]), then the ``tanh`` squash: the mode of the squashed Gaussian;
- ARS: its ``action_net`` (with the ``tanh`` of an MLP policy);
- SBX (``agents.flax_actors``): the same layers rebuilt in torch from the Flax parameters
  (a Dense kernel is the transpose of a Linear weight), with SAC's clip and squash.

As stable-baselines3's export guide does (opset >= 14), everything around it stays outside
the graph:

- in: ``features``, shape (batch, n_features), float32: the scaled state features
  (``task.features``, dimensionless), computed by the caller as in the exported C;
- out: ``action``, shape (batch, 1), float32: the deterministic action of the normalised
  quad-current command, *unclipped* (SAC's is in (-1, 1) by its squash). The env (and any
  firmware) clips it to [-1, 1] after the graph.

The export goes through torch's default exporter (``dynamo=True``, built on
``torch.export``; it needs ``onnxscript``). The TorchScript exporter (``dynamo=False``) still
works in torch 2.13 but warns that it will be removed.
"""

from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.torch_layers import FlattenExtractor

from mu2e_ablate.agents.controller import deterministic_action

INPUT = "features"
OUTPUT = "action"
MIN_OPSET = 14
"""SB3's export guide: torch 2 and opset 14 or later."""


def _flat(extractor: Any, name: str) -> None:
    """Refuse a features extractor other than SB3's flatten (the graph takes flat features)."""
    if not isinstance(extractor, FlattenExtractor):
        raise TypeError(
            f"ONNX export takes a policy whose {name} is a flatten, not {type(extractor).__name__}"
        )


def _sb3_layers(policy: BasePolicy) -> list[torch.nn.Module]:
    """The deterministic action's layers of a stable-baselines3 / sb3-contrib policy."""
    from sb3_contrib.ars.policies import ARSPolicy

    actor: Any = getattr(policy, "actor", None)
    if isinstance(policy, ActorCriticPolicy):
        _flat(policy.pi_features_extractor, "features extractor")
        if policy.squash_output:
            raise TypeError("ONNX export takes an ActorCriticPolicy without squash_output")
        return [*policy.mlp_extractor.policy_net, policy.action_net]
    if isinstance(policy, ARSPolicy):
        _flat(policy.features_extractor, "features extractor")
        return list(policy.action_net)  # its MLP's tanh is in it (squash_output)
    if actor is not None and hasattr(actor, "latent_pi") and hasattr(actor, "mu"):
        # SAC's and TQC's Actor: mode of the squashed Gaussian = tanh(mu(latent_pi(f)))
        _flat(actor.features_extractor, "actor's features extractor")
        mu = list(actor.mu) if isinstance(actor.mu, torch.nn.Sequential) else [actor.mu]
        return [*actor.latent_pi, *mu, torch.nn.Tanh()]
    raise TypeError(
        f"ONNX export takes a PPO, TRPO, BPTT, SAC, TQC or ARS policy, not {type(policy).__name__}"
    )


def _flax_activation(fn: Any) -> torch.nn.Module:
    """The torch module of an SBX actor's hidden activation (``flax.linen.tanh`` or ``relu``)."""
    import flax.linen as nn

    if fn is nn.tanh:
        return torch.nn.Tanh()
    if fn is nn.relu:
        return torch.nn.ReLU()
    raise TypeError(f"ONNX export takes an SBX actor with tanh or relu units, not {fn!r}")


def _dense(params: Any) -> torch.nn.Linear:
    """A Flax ``Dense`` (kernel (in, out), bias (out,)) as a torch ``Linear``, float32 exactly."""
    kernel = np.asarray(params["kernel"], dtype=np.float32)
    layer = torch.nn.Linear(kernel.shape[0], kernel.shape[1])
    with torch.no_grad():
        layer.weight.copy_(torch.from_numpy(np.ascontiguousarray(kernel.T)))
        layer.bias.copy_(torch.from_numpy(np.asarray(params["bias"], dtype=np.float32)))
    return layer


def _sbx_layers(policy: Any) -> list[torch.nn.Module]:
    """An SBX actor's (``agents.flax_actors.Actor``) deterministic action rebuilt in torch."""
    actor = policy.actor
    params = policy.actor_state.params["params"]
    layers: list[torch.nn.Module] = []
    for i in range(len(actor.net_arch)):
        layers += [_dense(params[f"hidden_{i}"]), _flax_activation(actor.activation_fn)]
    layers.append(_dense(params["mean"]))
    if actor.squash:
        if actor.use_sde:  # Actor._mean: the mean clipped before the squash
            layers.append(torch.nn.Hardtanh(-actor.clip_mean, actor.clip_mean))
        layers.append(torch.nn.Tanh())
    return layers


def mean_action_network(policy: BasePolicy) -> torch.nn.Sequential:
    """A copy of ``policy``'s deterministic action as one ``Sequential`` on the CPU in eval
    mode: features (batch, n) float32 in, action (batch, 1) out, unclipped (module docstring).

    Raises:
        TypeError: a policy or a layer this does not know (the message names it).
    """
    if callable(getattr(policy, "numpy_mean_action", None)):  # an SBX policy
        layers = _sbx_layers(policy)
    else:
        layers = [copy.deepcopy(layer) for layer in _sb3_layers(policy)]
    return torch.nn.Sequential(*layers).cpu().eval()


def _features32(features: np.ndarray) -> np.ndarray:
    """``features`` as a C-contiguous float32 (batch, n) array (what the graph and torch take)."""
    array = np.ascontiguousarray(features, dtype=np.float32)
    if array.ndim != 2:
        raise ValueError(f"features must be (batch, n_features), got shape {array.shape}")
    return array


def export_policy_onnx(policy: BasePolicy, n_features: int, path: Path, opset: int = 17) -> None:
    """Write the deterministic action of ``policy`` (``mean_action_network``) to ``path`` as
    ONNX (one file, no external data).

    Input ``features`` (batch, n_features) float32, output ``action`` (batch, 1) float32,
    the batch axis dynamic. No clip, no unscale in the graph. The file appears whole or not
    at all: written to ``.<name>.<pid>.tmp`` beside it, fsynced, then ``os.replace``d.

    Raises:
        TypeError: a policy ``mean_action_network`` does not take.
        ValueError: ``opset`` below 14, or ``n_features`` not the policy's observation width.
    """
    module = mean_action_network(policy)
    if opset < MIN_OPSET:
        raise ValueError(f"opset={opset} is too old: accepted {MIN_OPSET} or later")
    if policy.observation_space.shape != (n_features,):
        raise ValueError(
            f"n_features={n_features} is not the policy's: accepted {policy.observation_space.shape}"
        )
    example = torch.zeros(2, n_features, dtype=torch.float32)
    program = torch.onnx.export(
        module,
        (example,),
        dynamo=True,
        verbose=False,
        opset_version=opset,
        input_names=[INPUT],
        output_names=[OUTPUT],
        dynamic_shapes=({0: torch.export.Dim("batch")},),
    )
    assert program is not None  # f=None: the exporter returns the program (weights inline)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as handle:
            handle.write(program.model_proto.SerializeToString())
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    finally:  # a failed write leaves no temp file behind
        tmp.unlink(missing_ok=True)


def onnx_actions(path: Path, features: np.ndarray) -> np.ndarray:
    """The graph at ``path`` on ``features`` (batch, n_features; cast to float32): the
    unclipped deterministic action, (batch, 1) float32, by onnxruntime on the CPU, one thread."""
    import onnxruntime as ort  # here: a linear export checks its agent without loading it

    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    (action,) = session.run([OUTPUT], {INPUT: _features32(features)})
    return np.asarray(action)


@torch.no_grad()
def torch_actions(policy: BasePolicy, features: np.ndarray) -> np.ndarray:
    """The agent's own ``deterministic_action`` on ``features`` (cast to float32), (batch, 1):
    SB3's torch modules, or an SBX policy's jitted JAX action."""
    obs = torch.from_numpy(_features32(features))
    device = getattr(policy, "device", None)
    if isinstance(device, torch.device):
        obs = obs.to(device)
    return deterministic_action(policy, obs).cpu().numpy().reshape(-1, 1)


def max_onnx_error(policy: BasePolicy, path: Path, features: np.ndarray) -> float:
    """max |onnx - agent| of the unclipped deterministic action over the rows of
    ``features``, in units of the normalised command (1 = the full [-1, 1] half-range)."""
    return float(np.max(np.abs(onnx_actions(path, features) - torch_actions(policy, features))))
