"""The ``algo`` group's schemas: one dataclass per algorithm option, each registered by
``@algo_option`` into ``ALGO_OPTIONS`` (``config.schema.GROUP_OPTIONS["algo"]``).

A field is named as the library's argument it sets (``agents.algorithms.sb3_builder`` passes
them through), with its unit and range as in ``config.schema``; the YAML files under
``conf/algo/`` choose the values. ``config.schema`` re-exports every name here, so
``from mu2e_ablate.config.schema import PpoConfig`` keeps working.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, TypeVar

from mu2e_ablate.config.bounds import (
    Above,
    AtLeast,
    Between,
    Finite,
    FiniteAbove,
    FiniteAtLeast,
    OneOf,
    _require,
    bounds,
    check_bounds,
    discriminator,
)

ALGO_OPTIONS: dict[str, type] = {}
"""The ``algo`` group's schemas by option (``GROUP_OPTIONS["algo"]``), in the order they are
defined: each registers itself with ``@algo_option``, and the algorithm registry
(``agents.algorithms``) names its entries by their schemas. Adding an algorithm is its schema
here, its registry entry and ``conf/algo/<name>.yaml``."""

BACKENDS = ("sb3", "sbx")
"""The implementations ``algo.backend`` names: stable-baselines3 (torch) and SBX (JAX). Which
algorithm has which is the registry's (``agents.algorithms``: an entry's ``sbx``)."""
DEFAULT_BACKEND = "sb3"
"""The default backend: left out of a run's identity and its saved config (``default_backend_dropped``),
so every run id and record of before the key stays as it was."""


def default_backend_dropped(algo: dict[str, Any]) -> dict[str, Any]:
    """An algo section (``asdict`` of its schema) without ``backend`` when that is the default."""
    if algo.get("backend") == DEFAULT_BACKEND:
        return {k: v for k, v in algo.items() if k != "backend"}
    return algo


_Schema = TypeVar("_Schema", bound=type)


def algo_option(schema: _Schema) -> _Schema:
    """Class decorator: ``schema`` is the ``algo`` option its ``name`` discriminator names."""
    name = {f.name: f.default for f in dataclasses.fields(schema)}.get("name")
    if not isinstance(name, str) or not name:
        raise TypeError(f"{schema.__name__} has no name = discriminator(...) field")
    if ALGO_OPTIONS.setdefault(name, schema) is not schema:
        raise TypeError(f"algo={name} has a schema already: {ALGO_OPTIONS[name].__name__}")
    return schema


@dataclass
class _RlAlgo:
    """Fields every stable-baselines3-style algorithm reads (PPO, SAC, TQC, TRPO)."""

    learning_rate: float = field(default=1e-4, metadata=bounds(Above(0)))
    """Adam learning rate (the paper's 1e-4)."""
    gamma: float = field(default=0.99, metadata=bounds(Between(0, 1, "(]")))
    """Discount factor per control step."""
    backend: str = field(default=DEFAULT_BACKEND, metadata=bounds(OneOf(*BACKENDS)))
    """Implementation of the algorithm: ``sb3`` (stable-baselines3, torch) or ``sbx`` (SBX,
    the same algorithms in JAX: PPO and SAC, with the ``sbx`` extra installed). Part of a
    run's identity when not ``sb3`` (an ``sb3`` run's id and record are as before the key)."""

    def __post_init__(self) -> None:
        check_bounds(self, "algo")


@dataclass
class _OnPolicyAlgo(_RlAlgo):
    """Fields of the on-policy actor-critic algorithms (PPO, TRPO). One rollout =
    ``n_steps`` steps of each of the B spills."""

    n_steps: int = field(default=430, metadata=bounds(Between(1, 10**6, what="an integer")))
    """Steps per env per rollout (430 = one spill per env)."""
    batch_size: int = field(default=1720, metadata=bounds(Between(2, 10**7, what="an integer")))
    """Minibatch size of the rollout."""
    gae_lambda: float = field(default=0.95, metadata=bounds(Between(0, 1)))
    """GAE lambda."""


@algo_option
@dataclass
class PpoConfig(_OnPolicyAlgo):
    """PPO from stable-baselines3: the clipped policy ratio over ``n_epochs`` passes."""

    name: str = discriminator("ppo")
    """Discriminator of the algo group."""
    n_epochs: int = field(default=10, metadata=bounds(Between(1, 1000, what="an integer")))
    """Passes over each rollout."""
    clip_range: float = field(default=0.2, metadata=bounds(Above(0)))
    """Policy-ratio clip."""
    ent_coef: float = field(default=0.0, metadata=bounds(AtLeast(0, what="a value")))
    """Entropy coefficient."""


@algo_option
@dataclass
class SacConfig(_RlAlgo):
    """SAC from stable-baselines3 with the entropy coefficient tuned automatically."""

    name: str = discriminator("sac")
    """Discriminator of the algo group."""
    batch_size: int = field(default=256, metadata=bounds(Between(2, 10**7, what="an integer")))
    """Minibatch size of the replay buffer."""
    buffer_size: int = field(default=300000, metadata=bounds(Between(1, 10**7, what="an integer")))
    """Replay buffer size [transitions]."""
    learning_starts: int = field(
        default=4300, metadata=bounds(Between(0, 10**9, what="an integer"))
    )
    """Transitions collected before learning starts."""
    tau: float = field(default=0.005, metadata=bounds(Between(0, 1, "(]")))
    """Target-network soft-update coefficient."""
    train_freq: int = field(default=1, metadata=bounds(Between(1, 10**6, what="an integer")))
    """Vec-env steps between updates."""
    gradient_steps: int = field(default=4, metadata=bounds(Between(1, 10**4, what="an integer")))
    """Gradient steps per update."""
    target_entropy: float = field(default=-4.0, metadata=bounds(Finite("[nats]")))
    """Entropy target of the automatic entropy tuning [nats]; SB3's default -dim(A) = -1
    asks for a command noise of ~0.1, which alone ruins the spill."""
    ent_coef: float = field(
        default=1e-3, metadata=bounds(Above(0, "(initial entropy coefficient)"))
    )
    """Initial value of the automatically tuned entropy coefficient (SB3 starts at 1.0,
    which next to rewards of ~-0.4 per step swamps the reward)."""


@algo_option
@dataclass
class TqcConfig(SacConfig):
    """TQC from sb3-contrib (Kuznetsov et al. 2020): SAC's actor and entropy tuning, with
    critics that learn quantiles of the return, the top ones of each dropped from the target
    (truncation against the overestimation of Q)."""

    name: str = discriminator("tqc")
    """Discriminator of the algo group."""
    top_quantiles_to_drop_per_net: int = field(
        default=2, metadata=bounds(Between(0, 1000, what="an integer"))
    )
    """Quantiles of each critic dropped from the top of the target."""
    n_quantiles: int = field(default=25, metadata=bounds(Between(1, 1000, what="an integer")))
    """Quantiles each critic learns."""
    n_critics: int = field(default=2, metadata=bounds(Between(1, 100, what="an integer")))
    """Critic networks."""

    def __post_init__(self) -> None:
        check_bounds(self, "algo")
        _require(
            self.top_quantiles_to_drop_per_net < self.n_quantiles,
            "algo.top_quantiles_to_drop_per_net",
            f"an integer in [0, algo.n_quantiles={self.n_quantiles})",
            self.top_quantiles_to_drop_per_net,
        )


@algo_option
@dataclass
class BpttConfig:
    """Back-propagation through time: gradient ascent of the mean SDF through the
    differentiable simulator, on the run's actor (the analytic-gradient method; each actor
    structure's ceiling). Needs ``sim.backend=reduced``; reads no reward."""

    name: str = discriminator("bptt")
    """Discriminator of the algo group."""
    learning_rate: float = field(default=1e-2, metadata=bounds(FiniteAbove(0)))
    """Adam learning rate of the neuralized PID's one linear layer (linear warm-up, then
    halved at each plateau of the curve-spill score)."""
    mlp_learning_rate: float = field(default=1e-3, metadata=bounds(FiniteAbove(0)))
    """The same for the MLP actor: its many weights on order-1 features take steps ~10x
    smaller (docs/experiments.md: why this value)."""
    grad_clip: float = field(default=1.0, metadata=bounds(FiniteAbove(0)))
    """Largest gradient norm of a step (the closed loop can ring; a clipped step stays sane)."""
    warmup: int = field(
        default=15, metadata=bounds(Between(0, 10**6, what="an integer", note="(steps)"))
    )
    """Steps over which the learning rate rises linearly to ``learning_rate``: Adam's first
    steps are ~lr per weight whatever the gradient, which can throw a PID-started loop into
    ringing (docs/experiments.md: why this value)."""
    curve_every: int = field(default=5, metadata=bounds(Between(1, 10**6, what="an integer")))
    """Steps between learning-curve points (curve spills, ``train.curve_episodes``); the
    best point on the curve spills is the actor kept (never the held-out spills)."""
    patience: int = field(
        default=4, metadata=bounds(Between(1, 10**6, what="an integer", note="(curve points)"))
    )
    """Curve points in a row without a gain of ``min_improvement`` before the learning
    rate halves (``agents.bptt.Plateau``)."""
    min_improvement: float = field(default=2e-4, metadata=bounds(FiniteAtLeast(0, "[SDF]")))
    """Smallest gain of the curve-spill SDF that counts as progress [SDF]."""
    lr_reductions: int = field(default=2, metadata=bounds(Between(0, 100, what="an integer")))
    """Halvings of the learning rate; the plateau after the last one stops the ascent (the
    steps stop earlier than ``train.bptt_steps`` when it has converged)."""
    start: str = field(default="better", metadata=bounds(OneOf("init", "better", "both")))
    """Neuralized PID: where the ascent starts. ``init``: the run's ``policy.init``.
    ``better``: the run's ``policy.init`` or zero weights, whichever scores higher on the
    curve spills. ``both``: an ascent from each, on the same spills, and the better end on the
    curve spills is kept (the strongest bound, about twice the time: docs/performance.md).
    The MLP has one start."""

    def __post_init__(self) -> None:
        check_bounds(self, "algo")


@algo_option
@dataclass
class TrpoConfig(_OnPolicyAlgo):
    """TRPO from sb3-contrib: PPO's actor-critic family, with the policy step bounded by a
    KL trust region (conjugate gradient and a line search) instead of a clipped ratio;
    ``batch_size`` is the critic's minibatch."""

    name: str = discriminator("trpo")
    """Discriminator of the algo group."""
    target_kl: float = field(default=0.01, metadata=bounds(FiniteAbove(0, "[nats]")))
    """Largest KL divergence of one policy step (the trust region) [nats]."""
    n_critic_updates: int = field(default=10, metadata=bounds(Between(1, 1000, what="an integer")))
    """Critic passes over each rollout (``learning_rate`` is the critic's)."""
    cg_max_steps: int = field(default=15, metadata=bounds(Between(1, 1000, what="an integer")))
    """Conjugate-gradient steps of the natural-gradient direction."""
    cg_damping: float = field(default=0.1, metadata=bounds(AtLeast(0, what="a value")))
    """Damping of the Fisher-vector product."""


@algo_option
@dataclass
class ArsConfig:
    """Augmented random search (Mania, Guy & Recht 2018, sb3-contrib's ``ARS``): antithetic
    random perturbations of the actor's weights, each candidate scored by its return over
    whole spills; no critic and no gradient. Every candidate of an iteration runs at once on
    the batched env (``agents.ars``)."""

    name: str = discriminator("ars")
    """Discriminator of the algo group."""
    n_delta: int = field(default=8, metadata=bounds(Between(1, 4096, what="an integer")))
    """Random directions per iteration: 2 ``n_delta`` candidates, ``w + delta`` and ``w - delta``."""
    n_top: int = field(default=4, metadata=bounds(Between(1, 4096, what="an integer")))
    """Directions (the best by the larger return of their pair) that make the step."""
    delta_std: float = field(default=0.005, metadata=bounds(FiniteAbove(0)))
    """Exploration: rms perturbation of each weight [the weight's own unit: command per
    unit of scaled feature]."""
    learning_rate: float = field(default=0.005, metadata=bounds(FiniteAbove(0)))
    """Step size, divided by ``n_top`` times the std of the top candidates' returns."""
    n_eval_episodes: int = field(default=1, metadata=bounds(Between(1, 4096, what="an integer")))
    """Spills each candidate regulates per iteration."""
    common_spills: bool = True
    """Both members of a pair regulate the same spills (common random numbers), so their
    difference is the actor's and not the spills'."""
    keep_best: bool = True
    """End with the actor of the best learning-curve point (on the curve spills, as BPTT
    keeps its best), not the last iterate's."""

    def __post_init__(self) -> None:
        check_bounds(self, "algo")
        _require(
            1 <= self.n_top <= self.n_delta,
            "algo.n_top",
            f"an integer in [1, algo.n_delta={self.n_delta}]",
            self.n_top,
        )
