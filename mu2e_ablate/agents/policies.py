"""Actors for stable-baselines3: the neuralized PID and the MLP.

Neuralized PID: the actor has no hidden layer; its mean action is one linear layer over
the (scaled) state features, ``a = K . f + b``. With P, I, D and Act this is a learnable
PID plus a linear term in the previous action. ``init=pid`` sets K from the tuned PID
gains (``K_P``, ``K_I * INTEGRAL_SCALE``, ``K_D``, and ``K_D`` for CD, which equals D after
fill-up; 0 for Act, Over1 and every resonator tap of ``Res``:
``controllers.pid_weights``) and b = 0, so the untrained agent *is* the tuned PID.

- PPO: ``NeuralizedPidPolicy`` subclasses ``ActorCriticPolicy`` with ``net_arch =
  dict(pi=[], vf=critic)``: SB3's ``action_net`` is then the single linear layer. Its
  initial weights are a constructor argument, so save/load rebuilds the same structure
  (the loaded state dict then replaces them). ``ortho_init=False`` keeps them.
- SAC: ``NeuralizedPidSacPolicy`` subclasses ``SACPolicy`` with ``net_arch =
  dict(pi=[], qf=critic)``: the actor's mean ``mu`` is the single linear layer, squashed
  by SAC's tanh (so a = tanh(K . f + b), equal to the PID to O(a^3) where |a| is small).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from sb3_contrib.ars.policies import ARSPolicy
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.sac.policies import SACPolicy


def set_linear(layer: torch.nn.Linear, weights: Sequence[float], bias: float) -> None:
    with torch.no_grad():
        layer.weight.copy_(torch.as_tensor([list(weights)], dtype=layer.weight.dtype))
        layer.bias.fill_(bias)


def mean_layer(policy: ActorCriticPolicy | SACPolicy) -> torch.nn.Linear:
    """The last linear layer of the actor's mean (the only one for the neuralized PID)."""
    head = policy.action_net if isinstance(policy, ActorCriticPolicy) else policy.actor.mu
    if isinstance(head, torch.nn.Sequential):  # SAC with gSDE: Linear then Hardtanh
        head = head[0]
    assert isinstance(head, torch.nn.Linear)
    return head


def linear_actor(policy: BasePolicy) -> torch.nn.Linear | None:
    """The layer ``L`` when the policy's deterministic action is exactly ``L(features)``
    on the flat features (a PPO or TRPO neuralized PID, ARS's linear policy: no hidden
    layer, no squashing), else None.

    The compiled linear loop (``task.linear_loop``) runs such an actor; anything else (an
    MLP, SAC's tanh-squashed mean) goes through the torch closed loop.
    """
    if isinstance(policy, ARSPolicy):  # ARS's linear policy: Linear, no squashing
        layers = list(policy.action_net)
        if policy.squash_output or len(layers) != 1 or not isinstance(layers[0], torch.nn.Linear):
            return None
        if not isinstance(policy.features_extractor, FlattenExtractor):
            return None
        return layers[0] if layers[0].out_features == 1 else None
    if not isinstance(policy, NeuralizedPidPolicy) or policy.squash_output:
        return None
    if len(policy.mlp_extractor.policy_net) or not isinstance(
        policy.pi_features_extractor, FlattenExtractor
    ):
        return None
    head = policy.action_net
    return head if isinstance(head, torch.nn.Linear) and head.out_features == 1 else None


class NeuralizedPidPolicy(ActorCriticPolicy):
    """PPO policy whose actor is one linear layer over the state features."""

    def __init__(
        self, *args: Any, initial_weights: Sequence[float] | None = None, **kwargs: Any
    ) -> None:
        self.initial_weights = (
            None if initial_weights is None else [float(w) for w in initial_weights]
        )
        kwargs.setdefault("ortho_init", False)
        super().__init__(*args, **kwargs)
        head = self.action_net
        assert isinstance(head, torch.nn.Linear)
        set_linear(head, self.initial_weights or [0.0] * head.in_features, 0.0)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(initial_weights=self.initial_weights)
        return data


class NeuralizedPidSacPolicy(SACPolicy):
    """SAC policy whose actor mean is one linear layer over the state features."""

    def __init__(
        self, *args: Any, initial_weights: Sequence[float] | None = None, **kwargs: Any
    ) -> None:
        self.initial_weights = (
            None if initial_weights is None else [float(w) for w in initial_weights]
        )
        super().__init__(*args, **kwargs)
        mean = mean_layer(self)
        set_linear(mean, self.initial_weights or [0.0] * mean.in_features, 0.0)
        if isinstance(self.actor.log_std, torch.nn.Linear):
            # Without gSDE: start with the configured noise, independent of the state.
            set_linear(
                self.actor.log_std, [0.0] * self.actor.log_std.in_features, self.actor.log_std_init
            )

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data = super()._get_constructor_parameters()
        data.update(initial_weights=self.initial_weights)
        return data
