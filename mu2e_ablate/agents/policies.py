"""Actors for stable-baselines3: the neuralized PID and the MLP.

Neuralized PID: the actor has no hidden layer; its mean action is one linear layer over
the (scaled) state features, ``a = K . f + b``. With P, I, D and Act this is a learnable
PID plus a linear term in the previous action. ``init=pid`` sets K from the tuned PID
gains (``K_P``, ``K_I * INTEGRAL_SCALE``, ``K_D``, and ``K_D`` for CD, which equals D after
fill-up; 0 for Act, Over1 and every resonator tap of ``Res``:
``controllers.pid_weights``) and b = 0, so the untrained agent *is* the tuned PID.

The class is written once (``NeuralizedPid``); ``neuralized_pid(base)`` puts it on a
library's policy class, and only that base differs:

- PPO, TRPO: ``NeuralizedPidPolicy`` over ``ActorCriticPolicy`` with ``net_arch =
  dict(pi=[], vf=critic)``: SB3's ``action_net`` is then the single linear layer. Its
  initial weights are a constructor argument, so save/load rebuilds the same structure
  (the loaded state dict then replaces them). ``ortho_init=False`` keeps them.
- SAC (and TQC, over ``TQCPolicy``): ``NeuralizedPidSacPolicy`` over ``SACPolicy`` with
  ``net_arch = dict(pi=[], qf=critic)``: the actor's mean ``mu`` is the single linear
  layer, squashed by the tanh (so a = tanh(K . f + b), equal to the PID to O(a^3) where
  |a| is small).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from sb3_contrib.ars.policies import ARSPolicy
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.torch_layers import FlattenExtractor
from stable_baselines3.sac.policies import SACPolicy


def set_linear(layer: torch.nn.Linear, weights: Sequence[float], bias: float) -> None:
    with torch.no_grad():
        layer.weight.copy_(torch.as_tensor([list(weights)], dtype=layer.weight.dtype))
        layer.bias.fill_(bias)


def mean_layer(policy: BasePolicy) -> torch.nn.Linear:
    """The last linear layer of the actor's mean (the only one for the neuralized PID): the
    ``action_net`` of an actor-critic policy, else its actor's ``mu`` (SAC's, TQC's)."""
    actor: Any = policy
    head = policy.action_net if isinstance(policy, ActorCriticPolicy) else actor.actor.mu
    if isinstance(head, torch.nn.Sequential):  # SAC or TQC with gSDE: Linear then Hardtanh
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
    if not isinstance(policy, NeuralizedPid) or not isinstance(policy, ActorCriticPolicy):
        return None
    if policy.squash_output:
        return None
    if len(policy.mlp_extractor.policy_net) or not isinstance(
        policy.pi_features_extractor, FlattenExtractor
    ):
        return None
    head = policy.action_net
    return head if isinstance(head, torch.nn.Linear) and head.out_features == 1 else None


def linear_parameters(policy: BasePolicy) -> tuple[np.ndarray, float] | None:
    """(K, b) when the policy's deterministic action is exactly a = K . f + b (``linear_actor``,
    or an SBX policy's own ``linear_parameters``: ``agents.flax_actors``), K as float64; else None."""
    own = getattr(policy, "linear_parameters", None)
    if callable(own):
        found: tuple[np.ndarray, float] | None = own()
        return found
    layer = linear_actor(policy)
    if layer is None:
        return None
    return layer.weight.detach().double().numpy().reshape(-1), float(
        layer.bias.detach().reshape(())
    )


class NeuralizedPid:
    """The neuralized PID on top of any SB3 policy class whose actor mean ends in one linear
    layer (``mean_layer``): that layer starts at ``initial_weights`` (zero without them) and
    a zero bias. Written once; ``neuralized_pid(base)`` makes the policy class of a library.

    The weights are a constructor argument, so save/load rebuilds the same structure (the
    loaded state dict then replaces them). On an ``ActorCriticPolicy`` ``ortho_init=False``
    keeps them; an actor with a state-dependent ``log_std`` layer (SAC's and TQC's, without
    gSDE) starts with the configured noise, independent of the state.
    """

    def __init__(
        self, *args: Any, initial_weights: Sequence[float] | None = None, **kwargs: Any
    ) -> None:
        self.initial_weights = (
            None if initial_weights is None else [float(w) for w in initial_weights]
        )
        if isinstance(self, ActorCriticPolicy):
            kwargs.setdefault("ortho_init", False)
        super().__init__(*args, **kwargs)
        policy: Any = self
        mean = mean_layer(policy)
        set_linear(mean, self.initial_weights or [0.0] * mean.in_features, 0.0)
        actor: Any = getattr(policy, "actor", None)
        if isinstance(getattr(actor, "log_std", None), torch.nn.Linear):
            set_linear(actor.log_std, [0.0] * actor.log_std.in_features, actor.log_std_init)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        data: dict[str, Any] = super()._get_constructor_parameters()  # type: ignore[misc]
        data.update(initial_weights=self.initial_weights)
        return data


_MADE: dict[type, type[BasePolicy]] = {}
"""The neuralized-PID class made over each base."""


def neuralized_pid(base: type[BasePolicy], name: str | None = None) -> type[BasePolicy]:
    """The neuralized-PID policy class over ``base`` (``NeuralizedPid`` first in its MRO),
    made once per base and kept in this module under ``name`` (default
    ``NeuralizedPid<Base>``), where a saved model's pickled policy class finds it again."""
    if base in _MADE:
        return _MADE[base]
    name = name or f"NeuralizedPid{base.__name__}"
    if name in globals():
        raise TypeError(f"{__name__}.{name} exists already: name the class over {base} otherwise")
    doc = f"{base.__name__} whose actor mean is one linear layer over the state features."
    cls = type(name, (NeuralizedPid, base), {"__module__": __name__, "__doc__": doc})
    cls.__qualname__ = name
    globals()[name] = _MADE[base] = cls
    return cls


NeuralizedPidPolicy = neuralized_pid(ActorCriticPolicy, "NeuralizedPidPolicy")
"""PPO's and TRPO's (and BPTT's container's) neuralized PID."""
NeuralizedPidSacPolicy = neuralized_pid(SACPolicy, "NeuralizedPidSacPolicy")
"""SAC's neuralized PID: the linear layer under SAC's tanh."""


def __getattr__(name: str) -> Any:
    """A neuralized-PID class that the registry makes (``agents.algorithms``) for a model
    unpickled before the registry was imported."""
    if name.startswith("NeuralizedPid"):
        import mu2e_ablate.agents.algorithms  # noqa: F401 (its entries make their classes)

        if name in globals():
            return globals()[name]
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
