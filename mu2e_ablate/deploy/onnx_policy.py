"""The ``nn`` row's per-step network as an ONNX graph, checked with onnxruntime against torch.

The graph is the PPO policy's deterministic (mean) action, exactly
``agents.controller.deterministic_action``: features extractor, ``mlp_extractor``'s actor,
``action_net``. As stable-baselines3's export guide does (opset >= 14), everything around
it stays outside the graph:

- in: ``features``, shape (batch, n_features), float32: the scaled state features
  (``task.features``, dimensionless), computed by the caller as in the exported C;
- out: ``action``, shape (batch, 1), float32: the *unclipped* mean of the normalised
  quad-current command. The env (and any firmware) clips it to [-1, 1] after the graph.

The export goes through torch's default exporter (``dynamo=True``, built on
``torch.export``; it needs ``onnxscript``). The TorchScript exporter (``dynamo=False``) still
works in torch 2.13 but warns that it will be removed.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import onnxruntime as ort
import torch
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy

from mu2e_ablate.agents.controller import deterministic_action

INPUT = "features"
OUTPUT = "action"
MIN_OPSET = 14
"""SB3's export guide: torch 2 and opset 14 or later."""


class _MeanAction(torch.nn.Module):
    """``deterministic_action`` of ``policy`` as a module of one tensor (what the exporter traces)."""

    def __init__(self, policy: ActorCriticPolicy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        return deterministic_action(self.policy, features)


def _actor_critic(policy: BasePolicy) -> ActorCriticPolicy:
    if not isinstance(policy, ActorCriticPolicy):
        raise TypeError(
            f"ONNX export takes a PPO/TRPO ActorCriticPolicy, not {type(policy).__name__}"
        )
    return policy


def _features32(features: np.ndarray) -> np.ndarray:
    """``features`` as a C-contiguous float32 (batch, n) array (what the graph and torch take)."""
    array = np.ascontiguousarray(features, dtype=np.float32)
    if array.ndim != 2:
        raise ValueError(f"features must be (batch, n_features), got shape {array.shape}")
    return array


def export_policy_onnx(policy: BasePolicy, n_features: int, path: Path, opset: int = 17) -> None:
    """Write the mean action of ``policy`` to ``path`` as ONNX (one file, no external data).

    Input ``features`` (batch, n_features) float32, output ``action`` (batch, 1) float32,
    the batch axis dynamic. No clip, no unscale in the graph. The file appears whole or not
    at all: written to ``.<name>.<pid>.tmp`` beside it, fsynced, then ``os.replace``d.

    Raises:
        TypeError: ``policy`` is not an ``ActorCriticPolicy``.
        ValueError: ``opset`` below 14, or ``n_features`` not the policy's observation width.
    """
    module = _MeanAction(_actor_critic(policy))
    if opset < MIN_OPSET:
        raise ValueError(f"opset={opset} is too old: accepted {MIN_OPSET} or later")
    if policy.observation_space.shape != (n_features,):
        raise ValueError(
            f"n_features={n_features} is not the policy's: accepted {policy.observation_space.shape}"
        )
    example = torch.zeros(2, n_features, dtype=torch.float32, device=policy.device)
    was_training = policy.training
    module.eval()  # the policy too: the mean action does not depend on it (no dropout)
    try:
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
    finally:
        policy.set_training_mode(was_training)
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
    unclipped mean action, (batch, 1) float32, by onnxruntime on the CPU with one thread."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = 1
    options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
    (action,) = session.run([OUTPUT], {INPUT: _features32(features)})
    return np.asarray(action)


@torch.no_grad()
def torch_actions(policy: BasePolicy, features: np.ndarray) -> np.ndarray:
    """``deterministic_action`` of ``policy`` on ``features`` (cast to float32), (batch, 1)."""
    obs = torch.from_numpy(_features32(features)).to(policy.device)
    return deterministic_action(policy, obs).cpu().numpy()


def max_onnx_error(policy: BasePolicy, path: Path, features: np.ndarray) -> float:
    """max |onnx - torch| of the unclipped mean action over the rows of ``features``, in
    units of the normalised command (1 = the full [-1, 1] half-range)."""
    return float(np.max(np.abs(onnx_actions(path, features) - torch_actions(policy, features))))
