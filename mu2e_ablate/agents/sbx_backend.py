"""The SBX (JAX) implementation of PPO and SAC, ``algo.backend=sbx``: a second, independent
implementation of the same algorithms, with the same actors (``agents.flax_actors``) and
settings as the stable-baselines3 ones. Imported only when a run asks for it (the registry's
``sbx`` entries): it needs the ``sbx`` extra (jax, flax, sbx-rl).

A builder passes the schema's fields to SBX under their own names, as ``sb3_builder`` does
to SB3: SBX takes the same arguments. What still differs between the two implementations,
by SBX's design (docs/backend.md): PPO's actor and critic have an Adam and a gradient-norm
clip each (SB3: one over both), the advantage's std is the biased one, the critics start at
Flax's initialisation (lecun normal, zero bias; SB3: torch's uniform), and SAC's gradient
step draws its actions' noise independently per sample (SB3's gSDE: one noise matrix per step).
"""

from __future__ import annotations

from dataclasses import asdict
from importlib.metadata import version
from typing import Any

from mu2e_ablate.agents.algorithms import Implementation, initial_weights
from mu2e_ablate.agents.flax_actors import PidPpoPolicy, PidSacPolicy
from mu2e_ablate.config.schema import MlpPolicy, PidPolicy, RunConfig
from mu2e_ablate.controllers.pid import PidGains
from mu2e_ablate.util.process import configure_jax

configure_jax()

import flax.linen as nn  # noqa: E402
from sbx import PPO, SAC  # noqa: E402
from stable_baselines3.common.vec_env import VecEnv  # noqa: E402

ADAM_EPS = {"ppo": 1e-5, "sac": 1e-8}
"""Adam's epsilon, as the SB3 entries have it (PPO's 1e-5, SAC's torch default)."""


def library_versions() -> dict[str, str]:
    """The versions of the libraries behind an SBX run, for its record."""
    return {
        name: version(dist)
        for name, dist in (("jax", "jax"), ("flax", "flax"), ("sbx_rl", "sbx-rl"))
    }


class ActorFreeze:
    """``train.actor_warmup`` for SBX: while frozen the actor's Adam steps by a learning rate
    of 0 (its parameters stay bit for bit); unfrozen, its Adam state starts afresh, as torch's
    does for parameters that had no gradient (``ActorWarmup`` sets ``requires_grad``)."""

    actor_frozen = False
    policy: Any

    def freeze_actor(self, frozen: bool) -> None:
        if self.actor_frozen and not frozen:
            state = self.policy.actor_state
            self.policy.actor_state = state.replace(opt_state=state.tx.init(state.params))
        self.actor_frozen = frozen

    def _update_learning_rate(self, optimizers: Any, learning_rate: float, **kwargs: Any) -> None:
        super()._update_learning_rate(optimizers, learning_rate, **kwargs)  # type: ignore[misc]
        if self.actor_frozen:
            _hyperparams(self.policy.actor_state.opt_state)["learning_rate"] = 0.0


def _hyperparams(opt_state: Any) -> dict[str, Any]:
    """The injected hyperparameters of an actor's optimiser state: PPO's is
    chain(clip_by_global_norm, adam), the Adam second; SAC's the Adam alone."""
    inject = opt_state if hasattr(opt_state, "hyperparams") else opt_state[1]
    hyperparams: dict[str, Any] = inject.hyperparams
    return hyperparams


class SbxPpo(ActorFreeze, PPO):  # type: ignore[misc]  # SBX's own signature
    """SBX's PPO, with ``train.actor_warmup``."""


class SbxSac(ActorFreeze, SAC):  # type: ignore[misc]  # SBX's own signature
    """SBX's SAC, with ``train.actor_warmup``."""


def _actor_kwargs(run: RunConfig, env: VecEnv, gains: PidGains | None) -> dict[str, Any]:
    """The actor's settings: the neuralized PID's starting weights (the tuned PID's or zero)
    or the MLP's hidden layers."""
    n_features = int(env.observation_space.shape[0])  # type: ignore[index]
    if isinstance(run.policy, PidPolicy):
        weights = initial_weights(run, gains) or [0.0] * n_features
        return {"n_features": n_features, "mean_weights": list(weights), "pi": []}
    assert isinstance(run.policy, MlpPolicy)
    return {"n_features": n_features, "mean_weights": None, "pi": list(run.policy.actor_hidden)}


def build_ppo(run: RunConfig, env: VecEnv, gains: PidGains | None, log: str | None) -> SbxPpo:
    """SBX's PPO of the run: tanh units (SB3's on-policy default), the MLP orthogonal."""
    actor = _actor_kwargs(run, env, gains)
    settings = {k: v for k, v in asdict(run.algo).items() if k not in ("name", "backend")}
    return SbxPpo(
        policy=PidPpoPolicy,
        env=env,
        policy_kwargs=dict(
            net_arch={"pi": actor.pop("pi"), "vf": list(run.policy.critic_hidden)},
            log_std_init=run.policy.log_std_init,
            activation_fn=nn.tanh,
            ortho_init=isinstance(run.policy, MlpPolicy),
            # SB3's on-policy base hands use_sde to its policy; SBX's PPO does not
            use_sde=run.policy.sde,
            optimizer_kwargs={"eps": ADAM_EPS["ppo"]},
            **actor,
        ),
        **_learner_kwargs(run, log),
        **settings,
    )


def _learner_kwargs(run: RunConfig, log: str | None) -> dict[str, Any]:
    """What SBX's PPO and SAC both take beside the policy and the algorithm's settings: the
    exploration noise, the seed, the CPU, the log dir."""
    return dict(
        use_sde=run.policy.sde,
        sde_sample_freq=run.policy.sde_sample_freq,
        seed=run.seed,
        device="cpu",
        verbose=0,
        tensorboard_log=log,
    )


def build_sac(run: RunConfig, env: VecEnv, gains: PidGains | None, log: str | None) -> SbxSac:
    """SBX's SAC of the run: ReLU units (SB3's off-policy default), the entropy coefficient
    tuned from ``ent_coef`` (``auto_<value>``, as the SB3 entry)."""
    actor = _actor_kwargs(run, env, gains)
    settings = {k: v for k, v in asdict(run.algo).items() if k not in ("name", "backend")}
    settings["ent_coef"] = f"auto_{settings['ent_coef']}"
    return SbxSac(
        policy=PidSacPolicy,
        env=env,
        policy_kwargs=dict(
            net_arch={"pi": actor.pop("pi"), "qf": list(run.policy.critic_hidden)},
            log_std_init=run.policy.log_std_init,
            activation_fn=nn.relu,
            optimizer_kwargs={"eps": ADAM_EPS["sac"]},
            **actor,
        ),
        **_learner_kwargs(run, log),
        **settings,
    )


def ppo() -> Implementation:
    """The registry's ``sbx`` entry of ``algo=ppo``."""
    return Implementation(SbxPpo, build_ppo, library_versions)


def sac() -> Implementation:
    """The registry's ``sbx`` entry of ``algo=sac``."""
    return Implementation(SbxSac, build_sac, library_versions)
