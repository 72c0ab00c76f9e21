"""Build a stable-baselines3 model from a run config: algorithm x policy."""

from __future__ import annotations

from typing import Any

import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.vec_env import VecEnv

from mu2e_ablate.agents.policies import (
    NeuralizedPidPolicy,
    NeuralizedPidSacPolicy,
    pid_feature_weights,
)
from mu2e_ablate.config.schema import MlpPolicy, PidPolicy, PpoConfig, RunConfig
from mu2e_ablate.controllers.pid import PidGains
from mu2e_ablate.task.features import resonator_bank

ALGORITHMS: dict[str, type[BaseAlgorithm]] = {"ppo": PPO, "sac": SAC}


def policy_spec(run: RunConfig, gains: PidGains | None) -> tuple[Any, dict[str, Any]]:
    """(policy class or name, policy_kwargs) for the run's algorithm and actor."""
    critic = list(run.policy.critic_hidden)
    # BPTT trains the same actor a PPO run has (agents.bptt keeps it in a PPO model).
    algo = "ppo" if run.algo.name == "bptt" else run.algo.name
    if isinstance(run.policy, PidPolicy):
        weights = None
        if run.policy.init == "pid":
            if gains is None:
                raise ValueError("policy.init=pid needs the tuned PID gains")
            weights = pid_feature_weights(
                gains, run.state.features, resonator_bank(run.state, run.sim)
            )
        if algo == "ppo":
            kwargs = dict(
                net_arch=dict(pi=[], vf=critic),
                initial_weights=weights,
                log_std_init=run.policy.log_std_init,
            )
            return NeuralizedPidPolicy, kwargs
        kwargs = dict(
            net_arch=dict(pi=[], qf=critic),
            initial_weights=weights,
            log_std_init=run.policy.log_std_init,
        )
        return NeuralizedPidSacPolicy, kwargs
    assert isinstance(run.policy, MlpPolicy)
    actor = list(run.policy.actor_hidden)
    if algo == "ppo":
        return "MlpPolicy", dict(
            net_arch=dict(pi=actor, vf=critic),
            log_std_init=run.policy.log_std_init,
            activation_fn=torch.nn.Tanh,
        )
    return "MlpPolicy", dict(
        net_arch=dict(pi=actor, qf=critic), log_std_init=run.policy.log_std_init
    )


def build_model(
    run: RunConfig, env: VecEnv, gains: PidGains | None, tensorboard_log: str | None = None
) -> BaseAlgorithm:
    """The SB3 model of the run, seeded with ``run.seed``."""
    policy, policy_kwargs = policy_spec(run, gains)
    # Adam's multi-tensor step: on the CPU it runs the same per-tensor kernels from one call
    # instead of a dozen Python-level ops per parameter (the same values, bit for bit).
    # SB3's ActorCriticPolicy uses eps 1e-5 only when given no optimizer_kwargs: keep it.
    optimizer_kwargs: dict[str, Any] = {"foreach": True}
    if isinstance(run.algo, PpoConfig):
        optimizer_kwargs["eps"] = 1e-5
    policy_kwargs = {**policy_kwargs, "optimizer_kwargs": optimizer_kwargs}
    a = run.algo
    common: dict[str, Any] = dict(
        policy=policy,
        env=env,
        learning_rate=a.learning_rate,
        gamma=a.gamma,
        seed=run.seed,
        policy_kwargs=policy_kwargs,
        device="cpu",
        verbose=0,
        tensorboard_log=tensorboard_log,
        use_sde=run.policy.sde,
        sde_sample_freq=run.policy.sde_sample_freq,
    )
    if isinstance(a, PpoConfig):
        return PPO(
            n_steps=a.n_steps,
            batch_size=a.batch_size,
            n_epochs=a.n_epochs,
            gae_lambda=a.gae_lambda,
            clip_range=a.clip_range,
            ent_coef=a.ent_coef,
            **common,
        )
    return SAC(
        buffer_size=a.buffer_size,
        batch_size=a.batch_size,
        learning_starts=a.learning_starts,
        tau=a.tau,
        train_freq=a.train_freq,
        gradient_steps=a.gradient_steps,
        target_entropy=a.target_entropy,
        ent_coef=f"auto_{a.ent_coef}",
        **common,
    )
