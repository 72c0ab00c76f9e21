"""Training of one agent on the batched VecEnv, with a learning curve.

The agent trains on spills of setting ``run.seed`` drawn from the training stream; the
learning curve scores the deterministic policy on ``train.curve_episodes`` spills of a
separate stream (not the held-out evaluation spills, so nothing is selected on them).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.policies import BasePolicy

from mu2e_ablate.agents.algorithms import algorithm, build_model
from mu2e_ablate.agents.controller import PolicyController
from mu2e_ablate.agents.policies import linear_parameters
from mu2e_ablate.config.schema import RunConfig
from mu2e_ablate.controllers.pid import PidGains
from mu2e_ablate.envs import Mu2eSpillVecEnv
from mu2e_ablate.sim import Episode, ReducedSpillModel, draw_disturbance, make_model
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.closed_loop import run_closed_loop
from mu2e_ablate.task.features import resonator_bank
from mu2e_ablate.task.linear_loop import LinearLoop
from mu2e_ablate.util.progress import Progress


@dataclass
class TrainingResult:
    model: BaseAlgorithm
    curve: list[tuple[int, float]]
    """(timesteps, mean SDF of the curve spills) pairs."""
    train_seconds: float
    selected_timesteps: int | None = None
    """The curve point whose actor the model holds, when it keeps its best (``keep_best``);
    None: the actor at the end of training."""
    bptt_starts: dict[str, dict[str, Any]] | None = None
    """BPTT: each start (``policy.init``) with its curve-spill score before any step, whether
    it ascended, and for those that did their best curve-spill score, Adam steps, whether the
    plateau rule stopped them and whether they were kept; None for the other algorithms."""


def curve_episodes(run: RunConfig) -> list[Episode]:
    """The learning curve's spills: ``train.curve_episodes`` of the curve stream of setting
    ``run.seed`` (never the held-out evaluation spills)."""
    return [Episode(run.seed, Purpose.CURVE, i) for i in range(run.train.curve_episodes)]


class LearningCurve(BaseCallback):
    """Scores the deterministic policy every ``every`` env-steps on fixed curve spills.

    With ``keep_best``, the model ends training with the actor of its best curve point
    (the first of equal ones), as BPTT's stopping rule keeps its best: a policy is chosen on
    the curve spills, never on the held-out ones.
    """

    def __init__(self, run: RunConfig, every: int, keep_best: bool = False) -> None:
        super().__init__()
        self.run = run
        self.every = every
        self.keep_best = keep_best
        self.best: tuple[int, float, dict[str, Any]] | None = None
        """(timesteps, curve SDF, the policy's parameters) of the best point so far."""
        # The run's own backend: a tracking run's curve is scored on tracked spills too.
        self.model_sim = make_model(run.sim)
        self.disturbance = draw_disturbance(run.sim, curve_episodes(run))
        self.resonators = resonator_bank(run.state, run.sim)
        # The neuralized PID's curve runs in the compiled linear loop (float64; it differed
        # from the torch loop by ~2e-7 in SDF at float32 where measured), without the torch
        # loop's per-op overhead at every step.
        self.linear_loop = (
            LinearLoop(self.model_sim, run.state.features, self.resonators)
            if type(self.model_sim) is ReducedSpillModel
            else None
        )
        self.points: list[tuple[int, float]] = []
        self._next = 0

    def score(self, policy: BasePolicy | None = None) -> float:
        """Mean SDF of the curve spills under ``policy`` (default: the model's) [1]."""
        policy = self.model.policy if policy is None else policy
        linear = linear_parameters(policy)
        if self.linear_loop is not None and linear is not None:
            weights, bias = linear
            sdf, _ = self.linear_loop.sdf_and_gradient(
                self.disturbance, weights, bias, with_gradient=False
            )
            value = float(sdf.mean())
        else:
            controller = PolicyController(policy, self.run.state.features, self.resonators)
            with torch.no_grad():
                trace = run_closed_loop(self.model_sim, self.disturbance, controller)
            value = float(trace.sdf(self.run.sim.fill_bins).mean())
        if not np.isfinite(value):
            raise FloatingPointError(
                f"learning-curve SDF is {value} at {self.num_timesteps} timesteps"
            )
        return value

    def _record(self) -> None:
        value = self.score()
        self.points.append((int(self.num_timesteps), value))
        self.logger.record("eval/sdf", value)
        if self.keep_best and (self.best is None or value > self.best[1]):
            snapshot = getattr(self.model.policy, "snapshot", None)  # an SBX policy's states
            state = (
                snapshot()
                if callable(snapshot)
                else {k: v.detach().clone() for k, v in self.model.policy.state_dict().items()}
            )
            self.best = (int(self.num_timesteps), value, state)

    def restore_best(self) -> int | None:
        """Put the best curve point's actor back into the model (``keep_best``); its timesteps."""
        if not self.keep_best or self.best is None:
            return None
        timesteps, _, state = self.best
        restore = getattr(self.model.policy, "restore", None)
        if callable(restore):  # an SBX policy: its train states back
            restore(state)
            return timesteps
        self.model.policy.load_state_dict(state)
        if getattr(self.model, "weights", None) is not None:  # ARS's own flat copy of them
            flat = torch.nn.utils.parameters_to_vector(self.model.policy.parameters()).detach()
            setattr(self.model, "weights", flat)  # noqa: B010 (an attribute of ARS only)
        return timesteps

    def _on_training_start(self) -> None:
        # learn() may come in chunks (Optuna trials): a chunk goes on from the last point.
        if not self.points or self.points[-1][0] != self.num_timesteps:
            self._record()
        self._next = (self.num_timesteps // self.every + 1) * self.every

    def _on_rollout_start(self) -> None:
        # Between an update and the next rollout (ARS: the next candidates' evaluation): a
        # point at T env-steps scores the actor the updates of those T steps made. Scored at
        # a step inside a rollout, it would show the actor before that rollout's update, and
        # the last update's actor would never be scored.
        while self.num_timesteps >= self._next:
            if self.points[-1][0] != self.num_timesteps:
                self._record()
            self._next += self.every

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        if not self.points or self.points[-1][0] != self.num_timesteps:
            self._record()


class ActorWarmup(BaseCallback):
    """Freezes the actor for the first ``steps`` env-steps while the critic learns."""

    def __init__(self, steps: int, algo: str) -> None:
        super().__init__()
        self.steps = steps
        self.model_name = algo
        self.frozen = False

    def _set(self, frozen: bool) -> None:
        freeze = getattr(self.model, "freeze_actor", None)  # an SBX model's own
        if callable(freeze):
            freeze(frozen)
        else:
            for param in algorithm(self.model_name).actor_parameters(self.model.policy):
                param.requires_grad_(not frozen)
        self.frozen = frozen

    def _on_training_start(self) -> None:
        # learn() may be called in chunks (Optuna trials): freeze only while in the warm-up.
        self._set(self.num_timesteps < self.steps)

    def _on_step(self) -> bool:
        if self.frozen and self.num_timesteps >= self.steps:
            self._set(False)
        return True


class TrainingProgress(BaseCallback):
    """Progress of the env-steps of one training (``util.progress``: a bar or log lines)."""

    def __init__(self, total: int, desc: str, enabled: bool) -> None:
        super().__init__()
        self.bar = Progress(total, desc, enabled)

    def _on_step(self) -> bool:
        self.bar.set(int(self.num_timesteps))
        return True

    def _on_training_end(self) -> None:
        self.bar.close()


def make_training_env(run: RunConfig) -> Mu2eSpillVecEnv:
    """The batched training env of a run: B spills of setting ``run.seed``, training stream
    (B and the episode reuse: ``train.spills`` and ``train.episode_reuse``, or the
    algorithm's own layout, ARS's one spill per candidate)."""
    layout = algorithm(run.algo.name).env_layout
    spills, reuse = (
        layout(run) if layout is not None else (run.train.spills, run.train.episode_reuse)
    )
    return Mu2eSpillVecEnv(
        run.sim,
        run.state,
        run.reward,
        setting_seed=run.seed,
        num_envs=spills,
        purpose=Purpose.TRAIN,
        episode_reuse=reuse,
    )


@dataclass
class TrainingSession:
    """An agent ready to learn, with the callbacks every training of the project uses."""

    model: BaseAlgorithm
    curve: LearningCurve
    callbacks: CallbackList

    def learn(self, timesteps: int) -> None:
        """Train for ``timesteps`` more env-steps (the count continues across calls)."""
        self.model.learn(
            total_timesteps=timesteps, callback=self.callbacks, reset_num_timesteps=False
        )


def start_training(
    run: RunConfig,
    gains: PidGains | None,
    directory: Path | None = None,
    show_progress: bool = False,
) -> TrainingSession:
    """Model, learning curve, actor warm-up and progress of the run's agent, nothing trained yet."""
    env = make_training_env(run)
    tensorboard_log = (
        str(directory / "tensorboard")
        if directory is not None and run.logger == "tensorboard"
        else None
    )
    model = build_model(run, env, gains, tensorboard_log)
    curve = LearningCurve(
        run, run.train.curve_every, keep_best=getattr(run.algo, "keep_best", False)
    )
    callbacks: list[BaseCallback] = [curve, ActorWarmup(run.train.actor_warmup, run.algo.name)]
    if show_progress:
        callbacks.append(
            TrainingProgress(run.train.timesteps, f"train {run.algo.name} seed {run.seed}", True)
        )
    return TrainingSession(model, curve, CallbackList(callbacks))


def train_agent(run: RunConfig, gains: PidGains | None, directory: Path) -> TrainingResult:
    """Train the run's agent; returns the model, its learning curve and the wall time."""
    session = start_training(run, gains, directory, show_progress=run.train.progress_bar)
    start = time.perf_counter()
    session.learn(run.train.timesteps)
    seconds = time.perf_counter() - start
    selected = session.curve.restore_best()
    return TrainingResult(session.model, session.curve.points, seconds, selected)
