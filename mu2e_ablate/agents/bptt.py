"""``algo=bptt``: train a run's actor by gradient ascent of the SDF through the simulator.

The actor is the same SB3 policy a PPO run of that config would have (neuralized PID or
MLP, any state), inside a PPO model that is never used to learn: it only holds the policy
so the result saves and loads as ``PPO.load`` like any run, and evaluation and figures
treat it the same. Each of the ``train.bptt_steps`` Adam steps runs ``train.bptt_spills``
fresh training spills of setting ``seed`` (``Purpose.TRAIN``) in closed loop under the
deterministic actor and ascends their mean SDF; every ``algo.curve_every`` steps the actor
is scored on the curve spills and the best one there is kept (the held-out spills are
never looked at). A neuralized PID starts from the better of the PID and zero weights on
the curve spills (``algo.start``). This is the analytic-gradient method of the differentiable-simulator
literature and each actor structure's ceiling in the table.

The neuralized PID's actor is one linear layer, so its gradient comes from the compiled
loop of ``task.linear_loop`` (forward mode); any other actor, the MLP, from the compiled
loop of ``task.actor_loop`` (reverse mode, the actor's own passes batched in autograd).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from stable_baselines3 import PPO
from stable_baselines3.common.policies import ActorCriticPolicy

from mu2e_ablate.agents.algorithms import actor_critic_spec
from mu2e_ablate.agents.controller import deterministic_action
from mu2e_ablate.agents.policies import linear_actor
from mu2e_ablate.agents.training import LearningCurve, TrainingResult, make_training_env
from mu2e_ablate.config.schema import BpttConfig, MlpPolicy, PidPolicy, RunConfig
from mu2e_ablate.controllers.pid import PidGains
from mu2e_ablate.controllers.tuning import MeanSdf, ascend_sdf
from mu2e_ablate.sim import Episode, ReducedSpillModel, draw_disturbance
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task import features as feat
from mu2e_ablate.task.actor_loop import ActorLoop
from mu2e_ablate.task.linear_loop import LinearLoop
from mu2e_ablate.util.progress import progress_bar


def mean_parameters(policy: ActorCriticPolicy) -> list[torch.nn.Parameter]:
    """The parameters of the actor's mean action (what BPTT trains): ``action_net`` and the
    actor's hidden layers, not its noise."""
    return list(policy.action_net.parameters()) + list(policy.mlp_extractor.policy_net.parameters())


def actor_objective(
    policy: ActorCriticPolicy,
    sim: ReducedSpillModel,
    feature_names: list[str],
    resonators: feat.ResonatorBank | None,
) -> MeanSdf:
    """Mean SDF of a batch under the policy's deterministic actor, differentiable w.r.t. its
    parameters: the compiled linear loop for the neuralized PID, the compiled reverse-mode
    loop for any other actor."""
    layer = linear_actor(policy)
    if layer is not None:
        loop = LinearLoop(sim, feature_names, resonators)
        return lambda batch: loop.mean_sdf(batch, layer.weight.reshape(-1), layer.bias.reshape(()))
    actor_loop = ActorLoop(sim, feature_names, resonators)
    return lambda batch: actor_loop.mean_sdf(batch, lambda obs: deterministic_action(policy, obs))


def curve_scorer(
    policy: ActorCriticPolicy,
    curve: LearningCurve,
    sim: ReducedSpillModel,
    feature_names: list[str],
    resonators: feat.ResonatorBank | None,
) -> Callable[[], float]:
    """The actor's score on the curve spills [SDF], as ``actor_objective`` runs it: the
    learning curve's own for the neuralized PID (its compiled linear loop), the compiled
    actor loop's forward pass for any other actor (float64 physics, float32 features; the
    torch loop's value to ~1e-7)."""
    if linear_actor(policy) is not None:
        return lambda: curve.score(policy)
    loop = ActorLoop(sim, feature_names, resonators)
    return lambda: float(
        loop.sdf(curve.disturbance, lambda obs: deterministic_action(policy, obs)).mean()
    )


def train_bptt(
    run: RunConfig, gains: PidGains | None, directory: Path | None = None
) -> TrainingResult:
    """Train the run's actor by BPTT; returns the model (a PPO holding it), curve, wall time.

    A neuralized PID has two starts (``bptt_starts``: the run's ``policy.init`` and zero
    weights). With ``algo.start=better`` both are scored on the curve spills and the better
    one ascends; with ``both`` each ascends, on the same training spills, and the better end
    is kept. The model's ``num_timesteps`` counts the env-steps of every ascent; the curve is
    the kept one's."""
    algo = run.algo
    assert isinstance(algo, BpttConfig)
    start = time.perf_counter()
    inits = bptt_starts(run)
    containers = {init: _container(_from(run, init), gains) for init in inits}
    curve = LearningCurve(run, every=1)  # its spills and scoring only; not a callback here
    initial: dict[str, float] = {}
    if algo.start == "better" and len(inits) > 1:  # the first (the run's own) on a tie
        initial = {init: curve.score(model.policy) for init, model in containers.items()}
        chosen = max(inits, key=lambda init: initial[init])
        containers = {chosen: containers[chosen]}
    ascents = {init: _ascend(_from(run, init), model, curve) for init, model in containers.items()}
    for init, a in ascents.items():  # an ascent's first curve point is its start's score
        initial.setdefault(init, a.curve[0][1])
    kept = max(ascents, key=lambda init: ascents[init].best_curve)  # first on a tie
    model = ascents[kept].model
    model.num_timesteps = sum(a.timesteps for a in ascents.values())
    starts = {init: {"initial_sdf": initial[init], "ascended": init in ascents} for init in inits}
    for init, a in ascents.items():
        starts[init].update(
            curve_best_sdf=a.best_curve, steps=a.steps, converged=a.converged, kept=init == kept
        )
    return TrainingResult(
        model, ascents[kept].curve, time.perf_counter() - start, bptt_starts=starts
    )


def bptt_starts(run: RunConfig) -> list[str]:
    """The ``policy.init`` values BPTT may start from: the run's own, then zero weights for a
    neuralized PID unless ``algo.start=init`` (an MLP has one start, ``random``)."""
    algo = run.algo
    assert isinstance(algo, BpttConfig)
    own = run.policy.init if isinstance(run.policy, PidPolicy) else "random"
    if isinstance(run.policy, PidPolicy) and algo.start != "init" and own != "zero":
        return [own, "zero"]
    return [own]


def _from(run: RunConfig, init: str) -> RunConfig:
    """The run with its neuralized PID started from ``init`` (an MLP run as it is)."""
    if not isinstance(run.policy, PidPolicy) or run.policy.init == init:
        return run
    return replace(run, policy=replace(run.policy, init=init))


@dataclass
class _Ascent:
    """One start's ascent: the model holding its best actor on the curve spills."""

    model: PPO
    curve: list[tuple[int, float]]
    best_curve: float
    """The kept actor's curve-spill score [SDF]."""
    steps: int
    """Adam steps taken (the plateau may stop before ``train.bptt_steps``)."""
    timesteps: int
    """Env-steps simulated: steps x ``train.bptt_spills`` x steps per spill."""
    converged: bool
    """The plateau rule stopped it (False: it ran out of ``train.bptt_steps``)."""


def _container(run: RunConfig, gains: PidGains | None) -> PPO:
    """The run's actor, initialised, in a PPO model only as its container (never learns):
    the same policy class as a PPO run, so the result saves and loads as one."""
    policy_class, policy_kwargs = actor_critic_spec(run, gains)
    env = make_training_env(run)
    return PPO(
        policy_class,
        env,
        policy_kwargs=policy_kwargs,
        seed=run.seed,
        device="cpu",
        verbose=0,
        use_sde=run.policy.sde,
        n_steps=run.sim.n_steps,
        # One minibatch of the whole (never filled) buffer: SB3 warns of a truncated last
        # minibatch otherwise, about settings the user never chose.
        batch_size=run.sim.n_steps * env.num_envs,
    )


def _ascend(run: RunConfig, model: PPO, curve: LearningCurve) -> _Ascent:
    """Gradient ascent of the model's actor from where it is until the plateau rule stops
    it (or ``train.bptt_steps``), scored every ``algo.curve_every`` steps by ``curve``; the
    best actor on the curve spills is kept in ``model``."""
    algo = run.algo
    assert isinstance(algo, BpttConfig)
    policy = model.policy
    assert isinstance(policy, ActorCriticPolicy)
    sim = ReducedSpillModel(run.sim)
    resonators = feat.resonator_bank(run.state, run.sim)
    objective = actor_objective(policy, sim, list(run.state.features), resonators)
    curve_score = curve_scorer(policy, curve, sim, list(run.state.features), resonators)
    params = mean_parameters(policy)
    iterations, spills = run.train.bptt_steps, run.train.bptt_spills
    steps_per_iteration = spills * run.sim.n_steps
    best_curve, best_state = -float("inf"), None
    points: list[tuple[int, float]] = []

    def batch(it: int):
        return draw_disturbance(
            run.sim,
            [Episode(run.seed, Purpose.TRAIN, it * spills + k) for k in range(spills)],
        )

    plateau = Plateau(algo.patience, algo.min_improvement, algo.lr_reductions, algo.warmup)
    steps_done = 0
    label = f"bptt seed {run.seed}"
    if isinstance(run.policy, PidPolicy):
        label += f" from {run.policy.init}"
    with progress_bar(iterations + 1, label, run.train.progress_bar) as bar:

        def after(it: int, value: float) -> None:
            nonlocal best_curve, best_state, steps_done
            steps_done = it
            bar.update(1, sdf=f"{value:.4f}")
            if it % algo.curve_every == 0 or it == iterations:
                score = curve_score()  # the actor before this iteration's step
                points.append((it * steps_per_iteration, score))
                plateau.observe(score)
                if score > best_curve:
                    best_curve = score
                    best_state = {k: v.detach().clone() for k, v in policy.state_dict().items()}

        ascend_sdf(
            batch,
            params,
            objective,
            iterations,
            algo.mlp_learning_rate if isinstance(run.policy, MlpPolicy) else algo.learning_rate,
            after,
            grad_clip=algo.grad_clip,
            lr_factor=plateau.factor,
            stop=lambda: plateau.stopped,
        )
    assert best_state is not None
    policy.load_state_dict(best_state)
    return _Ascent(
        model, points, best_curve, steps_done, steps_done * steps_per_iteration, plateau.stopped
    )


class Plateau:
    """BPTT's stopping rule, on the curve-spill scores (never the held-out spills): a linear
    warm-up of the learning rate, then the rate as it is until ``patience`` curve points
    in a row fail to beat the best by ``min_improvement``; then it halves, and after
    ``reductions`` halvings the next such plateau ends the ascent: it has converged."""

    def __init__(self, patience: int, min_improvement: float, reductions: int, warmup: int) -> None:
        self.patience, self.min_improvement = patience, min_improvement
        self.reductions_left, self.warmup = reductions, warmup
        self.best = -float("inf")
        self.since_best = 0
        self.scale = 1.0
        self.stopped = False

    def factor(self, step: int) -> float:
        """The learning rate of Adam step ``step`` as a factor of the configured one."""
        return min(1.0, (step + 1) / self.warmup) * self.scale if self.warmup else self.scale

    def observe(self, score: float) -> None:
        """Take one curve point [SDF]."""
        if score > self.best + self.min_improvement:
            self.best, self.since_best = score, 0
            return
        self.best = max(self.best, score)
        self.since_best += 1
        if self.since_best < self.patience:
            return
        if self.reductions_left == 0:
            self.stopped = True
            return
        self.reductions_left -= 1
        self.scale *= 0.5
        self.since_best = 0
