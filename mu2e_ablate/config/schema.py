"""Configuration schemas: one dataclass per Hydra config group, registered in the ConfigStore.

Every parameter of a run is defined here once, with its unit and meaning. The YAML files
under ``conf/`` only choose values; they are merged onto these typed schemas, so a typo'd
key or a wrong type fails at compose time. A field's range is declared on the field itself
(``field(metadata=bounds(AtLeast(1)))``) and checked by one validator, ``check_bounds``,
which each ``__post_init__`` calls; the few checks that relate several fields follow it as
``_require`` calls. They run when a composed config is turned into these objects
(``to_run_config``) and raise ``ConfigError`` with a one-line message naming the key and
what is accepted; ``docs/configuration.md`` shows the same texts (``config.reference``).
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from typing import Any, TypeVar

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from mu2e_ablate.config.bounds import (
    SEED,
    SEED_LIST,
    Above,
    AtLeast,
    Between,
    ConfigError,
    Distinct,
    FilePath,
    Finite,
    FiniteAbove,
    FiniteAtLeast,
    ListFrom,
    ListOf,
    OneOf,
    Satisfies,
    _require,
    bounds,
    check_bounds,
    discriminator,
)


@dataclass
class SimConfig:
    """Reduced resonant-extraction model of the Mu2e Delivery Ring spill (see ``mu2e_ablate.sim``).

    No field has a default here: the values live once, in ``conf/sim/<preset>.yaml``.
    """

    name: str
    """Preset name (for records only)."""
    backend: str = field(metadata=bounds(OneOf("reduced", "tracking")))
    """Simulator backend: ``reduced`` (differentiable torch model) or ``tracking``
    (macro-particles through a Henon-type one-turn map; slower, for validation)."""
    n_steps: int = field(metadata=bounds(AtLeast(2)))
    """Control steps per spill (one step = ``step_ms``)."""
    step_ms: float = field(metadata=bounds(Above(0, "[ms]")))
    """Control step and spill-rate bin width [ms] (10 kHz loop)."""
    substeps: int = field(metadata=bounds(AtLeast(1)))
    """Integration sub-steps per control step."""
    initial_circulating: float = field(metadata=bounds(Between(0, 1, "()", what="a fraction")))
    """F0: beam fraction inside the stable triangle at the start of the spill."""
    extracted_fraction: float
    """Fraction of the beam the ramp extracts, linearly in time, over the spill."""
    triangle_factor: float = field(metadata=bounds(Above(0)))
    """c: stable-triangle size per unit tune distance, R = c * |delta| [sigma per unit tune]."""
    ripple_hz: list[float] = field(metadata=bounds(ListOf(Above(0, "[Hz]"), "frequencies")))
    """Frequencies of the power-supply ripple lines [Hz]."""
    ripple_tune: list[float] = field(metadata=bounds(ListOf(AtLeast(0), "amplitudes")))
    """Median tune amplitude of each ripple line [unit tune]."""
    ripple_line_sigma: float = field(metadata=bounds(FiniteAtLeast(0)))
    """Log-normal spread of each line's amplitude between setting seeds [ln units]."""
    ripple_overall_sigma: float = field(metadata=bounds(FiniteAtLeast(0)))
    """Log-normal spread common to all lines between setting seeds [ln units]."""
    episode_amplitude_jitter: float = field(metadata=bounds(FiniteAtLeast(0)))
    """Relative rms jitter of each line's amplitude from spill to spill."""
    episode_phase_jitter: float = field(metadata=bounds(FiniteAtLeast(0)))
    """Rms jitter of each line's phase from spill to spill [rad]."""
    episode_timing_jitter_ms: float = field(metadata=bounds(FiniteAtLeast(0)))
    """Rms jitter of the spill start relative to the mains phase, common to all lines [ms]."""
    noise_tune_rms: float = field(metadata=bounds(FiniteAtLeast(0)))
    """Rms of the coloured tune noise [unit tune]."""
    noise_tau_ms: float = field(metadata=bounds(Above(0, "[ms]")))
    """Correlation time of the coloured noise (OU process, then a first-order low-pass) [ms]."""
    actuator_gain: float = field(metadata=bounds(Above(0, "[unit tune]")))
    """g: tune shift per unit normalised quad-current command [unit tune]."""
    screening_cutoff_hz: float = field(metadata=bounds(Above(0, "[Hz]")))
    """f_c: first-order cutoff of the beam-pipe eddy-current screening [Hz]."""
    latency_steps: int = field(metadata=bounds(AtLeast(0)))
    """L: control steps between a command and its application."""
    transit_delay_ms: float = field(metadata=bounds(FiniteAtLeast(0)))
    """Pure delay from the septum to the spill monitor [ms]."""
    transit_tail_ms: float = field(metadata=bounds(Above(0, "[ms]")))
    """Time constant of the exponential tail of the transit-time kernel [ms]."""
    monitor_noise: float = field(metadata=bounds(FiniteAtLeast(0)))
    """Rms additive noise of the spill monitor, in units of the nominal spill rate."""
    fill_bins: int
    """Bins at the spill start excluded from the SDF and from the error signal (transit fill-up)."""
    dtype: str = field(
        metadata=bounds(Satisfies(lambda d: d in ("float32", "float64"), "float32 or float64"))
    )
    """Torch dtype of the simulation: ``float32`` or ``float64``."""
    revolution_us: float = field(metadata=bounds(Above(0, "[us]")))
    """Tracking: Delivery Ring revolution period [us]."""
    tracking_particles: int = field(metadata=bounds(AtLeast(1)))
    """Tracking: macro-particles per spill."""
    sextupole_strength: float = field(metadata=bounds(Above(0)))
    """Tracking: normalised thin-sextupole kick S, p <- p + S x^2 [1 / sigma]."""
    septum_sigma: float = field(metadata=bounds(Above(0, "[sigma]")))
    """Tracking: septum position; a particle with x beyond it is extracted [sigma]."""
    tracking_prep_turns: int = field(metadata=bounds(AtLeast(0)))
    """Tracking: turns at the initial tune before the spill, to let the unstable tail leave."""

    def __post_init__(self) -> None:
        # before the lists' own bounds: lists of two lengths are reported as that
        _require(
            len(self.ripple_hz) == len(self.ripple_tune),
            "sim.ripple_tune",
            f"a list as long as sim.ripple_hz ({len(self.ripple_hz)})",
            list(self.ripple_tune),
        )
        check_bounds(self, "sim")
        _require(
            0 < self.extracted_fraction < self.initial_circulating,
            "sim.extracted_fraction",
            f"a fraction in (0, initial_circulating={self.initial_circulating})",
            self.extracted_fraction,
        )
        _require(
            0 <= self.fill_bins < self.n_steps - 1,
            "sim.fill_bins",
            f"an integer in [0, n_steps-1={self.n_steps - 1})",
            self.fill_bins,
        )


STATE_FEATURES = ("P", "I", "D", "Act", "CD", "Over1", "Res")


@dataclass
class StateConfig:
    """Which state features the controller observes (see ``mu2e_ablate.task.features``)."""

    name: str = "pid_act"
    """Preset name (for records and tables)."""
    features: list[str] = field(
        default_factory=lambda: ["P", "I", "D", "Act"],
        metadata=bounds(ListFrom(STATE_FEATURES), Distinct("names")),
    )
    """Ordered feature names, from: P, I, D, Act, CD, Over1, Res (``Res`` expands to the
    2 * len(resonator_hz) resonator taps R<f>a = r_t(f), R<f>b = r_{t-1}(f))."""
    resonator_hz: list[float] = field(
        default_factory=lambda: [60.0, 120.0, 180.0, 360.0, 720.0],
        metadata=bounds(
            ListOf(Above(0, "[Hz]"), "frequencies", non_empty=True), Distinct("frequencies")
        ),
    )
    """Frequencies of the damped resonators on the error behind ``Res`` [Hz]."""
    resonator_pole: float = field(
        default=0.995, metadata=bounds(Between(0, 1, "()", what="a pole radius"))
    )
    """Pole radius rho of every resonator (decay time step_ms / (1 - rho): 20 ms at 0.995)."""
    resonator_scale: float = field(default=1.0, metadata=bounds(FiniteAbove(0)))
    """Extra divisor of the resonator taps, on top of the documented order-1 scale
    (``mu2e_ablate.features``); > 1 shrinks the features (and the actor's step on their weights)."""

    def __post_init__(self) -> None:
        check_bounds(self, "state")


@dataclass
class EvalConfig:
    """Held-out evaluation."""

    episodes: int = field(default=32, metadata=bounds(AtLeast(1)))
    """Held-out spills per setting seed."""
    setting_seeds: list[int] = field(
        default_factory=lambda: list(range(9)), metadata=bounds(SEED_LIST)
    )
    """Setting seeds evaluated by ``make table`` and used to tune the PID."""
    backend: str = field(default="sim", metadata=bounds(OneOf("sim", "reduced", "tracking")))
    """Simulator of the held-out evaluation: ``sim`` (as ``sim.backend``), ``reduced`` or
    ``tracking`` (macro-particles, far dearer per spill: for final tables)."""

    def __post_init__(self) -> None:
        check_bounds(self, "eval")


@dataclass
class PidConfig:
    """Discrete PID baseline and its gradient tuning (see ``mu2e_ablate.controllers.pid``).

    Values live in ``conf/pid/gradient.yaml``.
    """

    kp: float
    """Untuned starting K_P [command per unit error]."""
    ki: float
    """Untuned starting K_I [command per unit error per step]."""
    kd: float
    """Untuned starting K_D [command per unit error change per step]."""
    gains_file: str = field(metadata=bounds(FilePath()))
    """Gains file that ``tune-pid`` writes and evaluation reads; ``auto`` =
    ``<results_dir>/pid/<sim.name>-<hash of the sim config>.yaml``, so a changed simulator
    never reuses gains tuned for another."""
    tune_iterations: int = field(metadata=bounds(AtLeast(1)))
    """Adam iterations of the gradient tuning."""
    tune_episodes: int = field(metadata=bounds(AtLeast(1)))
    """Spills per setting seed in each tuning batch (fresh tuning episodes every iteration)."""
    tune_lr: float = field(metadata=bounds(Above(0)))
    """Adam learning rate on the scaled gains."""
    pidr_iterations: int = field(metadata=bounds(AtLeast(1)))
    """Adam iterations of the PID+R baseline's tuning (PID plus the resonators of the
    ``pid_act_res`` state preset, one gain set for all settings, on the same tuning spills)."""
    pidr_lr: float = field(metadata=bounds(Above(0)))
    """Adam learning rate on the PID+R weights (cosine decay to 0)."""

    def __post_init__(self) -> None:
        check_bounds(self, "pid")


@dataclass
class EmaReward:
    """Reward ``-EMA_t``, ``EMA_t = alpha |e_t| + (1 - alpha) EMA_{t-1}`` (see ``task.rewards``)."""

    kind: str = discriminator("ema")
    """Discriminator of the reward group."""
    alpha: float = field(default=0.5, metadata=bounds(Between(0, 1)))
    """EMA weight of the newest |e|, in [0, 1]."""

    def __post_init__(self) -> None:
        check_bounds(self, "reward")


@dataclass
class SumReward:
    """Reward minus the running sum of |e| (see ``task.rewards``); it has no parameter."""

    kind: str = discriminator("sum")
    """Discriminator of the reward group."""

    def __post_init__(self) -> None:
        check_bounds(self, "reward")


@dataclass
class SdfReward:
    """The spill's SDF, given once at its last step (0 before): the table's objective
    itself (see ``task.rewards``); it has no parameter."""

    kind: str = discriminator("sdf")
    """Discriminator of the reward group."""

    def __post_init__(self) -> None:
        check_bounds(self, "reward")


RewardConfig = EmaReward | SumReward | SdfReward
"""A reward option: the schema named by ``reward.kind``."""


@dataclass
class _ActorCritic:
    """Fields every actor shares: the critic and the exploration noise."""

    critic_hidden: list[int] = field(
        default_factory=lambda: [64, 64],
        metadata=bounds(ListOf(AtLeast(1), "widths", non_empty=True)),
    )
    """Hidden layers of the critic (value function for PPO, Q-functions for SAC)."""
    log_std_init: float = field(default=-2.5, metadata=bounds(Finite()))
    """Initial log standard deviation of the exploration noise: of the command [ln command],
    or with ``sde`` of the noise weights per (scaled) feature."""
    sde: bool = False
    """Generalised state-dependent exploration: noise = features . W_noise, W_noise drawn
    every ``sde_sample_freq`` steps; for the linear actor this is noise on the gains."""
    sde_sample_freq: int = -1
    """Steps between redraws of W_noise (-1: once per rollout, i.e. per spill with PPO)."""

    def __post_init__(self) -> None:
        check_bounds(self, "policy")


@dataclass
class PidPolicy(_ActorCritic):
    """Neuralized PID: the actor is one linear layer over the state features, a = K . f + b."""

    kind: str = discriminator("pid")
    """Discriminator of the policy group."""
    init: str = field(default="pid", metadata=bounds(OneOf("pid", "zero")))
    """Initial actor weights: ``pid`` (the tuned PID gains; other features 0) or ``zero``."""


@dataclass
class MlpPolicy(_ActorCritic):
    """MLP actor over the state features (tanh hidden units with PPO, ReLU with SAC: SB3's
    defaults for each), randomly initialised."""

    kind: str = discriminator("nn")
    """Discriminator of the policy group."""
    actor_hidden: list[int] = field(
        default_factory=lambda: [64, 64],
        metadata=bounds(ListOf(AtLeast(1), "widths", non_empty=True)),
    )
    """Hidden layers of the actor."""


ALGO_OPTIONS: dict[str, type] = {}
"""The ``algo`` group's schemas by option (``GROUP_OPTIONS["algo"]``), in the order they are
defined: each registers itself with ``@algo_option``, and the algorithm registry
(``agents.algorithms``) names its entries by their schemas. Adding an algorithm is its schema
here, its registry entry and ``conf/algo/<name>.yaml``."""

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
    """Fields both stable-baselines3 algorithms read."""

    learning_rate: float = field(default=1e-4, metadata=bounds(Above(0)))
    """Adam learning rate (the paper's 1e-4)."""
    gamma: float = field(default=0.99, metadata=bounds(Between(0, 1, "(]")))
    """Discount factor per control step."""

    def __post_init__(self) -> None:
        check_bounds(self, "algo")


@dataclass
class _OnPolicyAlgo(_RlAlgo):
    """Fields of the on-policy actor-critic algorithms (PPO, TRPO). One rollout =
    ``n_steps`` steps of each of the B spills."""

    n_steps: int = field(default=430, metadata=bounds(AtLeast(1)))
    """Steps per env per rollout (430 = one spill per env)."""
    batch_size: int = field(default=1720, metadata=bounds(AtLeast(2)))
    """Minibatch size of the rollout."""
    gae_lambda: float = field(default=0.95, metadata=bounds(Between(0, 1)))
    """GAE lambda."""


@algo_option
@dataclass
class PpoConfig(_OnPolicyAlgo):
    """PPO from stable-baselines3: the clipped policy ratio over ``n_epochs`` passes."""

    name: str = discriminator("ppo")
    """Discriminator of the algo group."""
    n_epochs: int = field(default=10, metadata=bounds(AtLeast(1)))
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
    batch_size: int = field(default=256, metadata=bounds(AtLeast(2)))
    """Minibatch size of the replay buffer."""
    buffer_size: int = field(default=300000, metadata=bounds(AtLeast(1)))
    """Replay buffer size [transitions]."""
    learning_starts: int = field(default=4300, metadata=bounds(AtLeast(0)))
    """Transitions collected before learning starts."""
    tau: float = field(default=0.005, metadata=bounds(Between(0, 1, "(]")))
    """Target-network soft-update coefficient."""
    train_freq: int = field(default=1, metadata=bounds(AtLeast(1)))
    """Vec-env steps between updates."""
    gradient_steps: int = field(default=4, metadata=bounds(AtLeast(1)))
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
    top_quantiles_to_drop_per_net: int = field(default=2, metadata=bounds(AtLeast(0)))
    """Quantiles of each critic dropped from the top of the target."""
    n_quantiles: int = field(default=25, metadata=bounds(AtLeast(1)))
    """Quantiles each critic learns."""
    n_critics: int = field(default=2, metadata=bounds(AtLeast(1)))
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
    warmup: int = field(default=15, metadata=bounds(AtLeast(0, "(steps)")))
    """Steps over which the learning rate rises linearly to ``learning_rate``: Adam's first
    steps are ~lr per weight whatever the gradient, which can throw a PID-started loop into
    ringing (docs/experiments.md: why this value)."""
    curve_every: int = field(default=5, metadata=bounds(AtLeast(1)))
    """Steps between learning-curve points (curve spills, ``train.curve_episodes``); the
    best point on the curve spills is the actor kept (never the held-out spills)."""
    patience: int = field(default=4, metadata=bounds(AtLeast(1, "(curve points)")))
    """Curve points in a row without a gain of ``min_improvement`` before the learning
    rate halves (``agents.bptt.Plateau``)."""
    min_improvement: float = field(default=2e-4, metadata=bounds(FiniteAtLeast(0, "[SDF]")))
    """Smallest gain of the curve-spill SDF that counts as progress [SDF]."""
    lr_reductions: int = field(default=2, metadata=bounds(AtLeast(0)))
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
    n_critic_updates: int = field(default=10, metadata=bounds(AtLeast(1)))
    """Critic passes over each rollout (``learning_rate`` is the critic's)."""
    cg_max_steps: int = field(default=15, metadata=bounds(AtLeast(1)))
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
    n_delta: int = field(default=8, metadata=bounds(AtLeast(1)))
    """Random directions per iteration: 2 ``n_delta`` candidates, ``w + delta`` and ``w - delta``."""
    n_top: int = 4
    """Directions (the best by the larger return of their pair) that make the step."""
    delta_std: float = field(default=0.005, metadata=bounds(FiniteAbove(0)))
    """Exploration: rms perturbation of each weight [the weight's own unit: command per
    unit of scaled feature]."""
    learning_rate: float = field(default=0.005, metadata=bounds(FiniteAbove(0)))
    """Step size, divided by ``n_top`` times the std of the top candidates' returns."""
    n_eval_episodes: int = field(default=1, metadata=bounds(AtLeast(1)))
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


@dataclass
class TrainConfig:
    """Training budget and data."""

    timesteps: int = field(default=550_400, metadata=bounds(Between(1, 10**9, what="an integer")))
    """Budget in env-steps (control steps summed over all spills); 550,400 = 1,280 spills = 20
    PPO rollouts of 64 spills (docs/experiments.md: why this budget)."""
    spills: int = field(default=64, metadata=bounds(AtLeast(1, "(B)")))
    """B: spills stepped together by the batched VecEnv."""
    episode_reuse: int = field(default=1, metadata=bounds(AtLeast(1)))
    """Spills that share one disturbance episode (the paper rotated its seed every 1000)."""
    curve_every: int = field(default=27520, metadata=bounds(AtLeast(1)))
    """Env-steps between learning-curve points (eval SDF on ``curve_episodes`` spills)."""
    curve_episodes: int = field(default=16, metadata=bounds(AtLeast(1)))
    """Spills of the curve stream (disjoint from the held-out evaluation spills)."""
    actor_warmup: int = field(default=0, metadata=bounds(AtLeast(0)))
    """Env-steps at the start during which only the critic learns (the actor is frozen), so
    a PID-initialised actor is not pushed around by an untrained critic."""
    bptt_steps: int = field(default=400, metadata=bounds(Between(1, 100_000, what="an integer")))
    """BPTT's budget, of an ``algo=bptt`` run and of every RL run's ceiling: the most Adam
    steps; the ascent stops before when its curve-spill score has converged (``algo.patience``,
    ``algo.lr_reductions``). A step runs a compiled loop with its exact gradient: forward
    mode for the neuralized PID, reverse mode for the MLP (docs/performance)."""
    bptt_spills: int = field(default=64, metadata=bounds(Between(1, 4096, what="an integer")))
    """BPTT's fresh training spills per Adam step (setting ``seed``, training stream)."""
    progress_bar: bool = True
    """Show a progress bar while training."""

    def __post_init__(self) -> None:
        check_bounds(self, "train")


MAX_STUDY_NAME = 512
"""Longest Optuna study name: its RDB storage keeps names in a VARCHAR(512) column."""


def _is_storage(url: str) -> bool:
    """Empty (the default file), an RDB URL or a journal file (``TuneConfig.storage``)."""
    return not url or url.startswith("journal:") or "://" in url


@dataclass
class TuneConfig:
    """Optuna search (``python -m mu2e_ablate.studies.optuna``); not part of a run's identity."""

    target: str = field(default="pid", metadata=bounds(OneOf("pid", "agent")))
    """``pid``: K_P, K_I, K_D on closed-loop spills; ``agent``: RL hyperparameters."""
    n_trials: int = field(default=50, metadata=bounds(AtLeast(1)))
    """Trials this invocation adds to the study."""
    total_trials: int = field(default=0, metadata=bounds(AtLeast(0)))
    """If > 0: stop when the study holds this many complete trials (for several workers)."""
    storage: str = field(
        default="",
        metadata=bounds(
            Satisfies(_is_storage, "empty, an RDB URL (dialect://...) or journal:<path>")
        ),
    )
    """Optuna storage: empty = SQLite file ``<results_dir>/tune/<target>/study.db``; an RDB URL
    (``postgresql://...``, ``mysql://...``, ``sqlite:///...``) or ``journal:<path>``."""
    study_name: str = field(
        default="",
        metadata=bounds(
            Satisfies(
                lambda name: len(name) <= MAX_STUDY_NAME,
                f"a name of at most {MAX_STUDY_NAME} characters (Optuna's RDB column)",
            )
        ),
    )
    """Study name; empty = ``<target>-<hash of the base config>``."""
    sampler_seed: int = field(default=0, metadata=bounds(SEED))
    """Seed of the TPE sampler."""
    pruner: str = field(default="median", metadata=bounds(OneOf("median", "hyperband", "none")))
    """Agent target: ``median``, ``hyperband`` or ``none``."""
    seeds: list[int] = field(default_factory=lambda: [0, 1], metadata=bounds(SEED_LIST))
    """Agent target: setting seeds each trial trains on (its value is their mean)."""
    reports: int = field(default=4, metadata=bounds(AtLeast(1)))
    """Agent target: intermediate evaluations per trial (pruning points)."""
    pid_episodes: int = field(default=8, metadata=bounds(AtLeast(1)))
    """PID target: tuning spills per setting seed scored by each trial."""
    heartbeat_s: int = field(default=10, metadata=bounds(AtLeast(1, "[s]")))
    """Heartbeat interval on RDB storages: a trial whose worker died is failed and retried."""

    def __post_init__(self) -> None:
        check_bounds(self, "tune")


@dataclass
class ValidateConfig:
    """Tracking validation (``mu2e-ablate validate``); not part of a run's identity."""

    particles: int = field(default=100000, metadata=bounds(Between(1000, 10**7, what="an integer")))
    """Macro-particles per tracked spill (counting noise per bin ~ 1/sqrt(particles/430))."""
    setting_seed: int = field(default=0, metadata=bounds(SEED))
    """Setting whose disturbance both backends get."""
    episodes: int = field(default=3, metadata=bounds(AtLeast(1)))
    """Spills of that setting compared (open loop), and run in closed loop with the PID."""

    def __post_init__(self) -> None:
        check_bounds(self, "validate")


@dataclass
class RobustnessConfig:
    """``mu2e-ablate robustness``: which shifts the done records are scored on; not part of a
    run's identity."""

    shifts: list[str] = field(
        default_factory=lambda: [
            "nominal",
            "latency_plus1",
            "latency_plus2",
            "ripple_x1.5",
            "mains_minus0.5pct",
            "mains_plus0.5pct",
            "extra_line",
            "monitor_noise_x2",
            "pathological",
            "tracking",
        ],
        metadata=bounds(
            Satisfies(
                lambda shifts: len(shifts) >= 1 and len(set(shifts)) == len(shifts),
                "a non-empty list of distinct shift names or .yaml paths",
            )
        ),
    )
    """Shifts, each a name of ``conf/shift/*.yaml`` or a ``.yaml`` path."""
    n_jobs: int = field(
        default=-1,
        metadata=bounds(
            Satisfies(lambda n: n >= 1 or n == -1, "an integer >= 1, or -1 (one per core)")
        ),
    )
    """Parallel scoring processes (-1: one per core), one torch thread each."""

    def __post_init__(self) -> None:
        check_bounds(self, "robustness")


@dataclass
class DeployConfig:
    """Fixed-point builds of the exported controllers (``mu2e-ablate export``, ``quantize``;
    ``mu2e_ablate.deploy``, docs/deployment.md); not part of a run's identity. Values live in
    ``conf/deploy/<preset>.yaml``; the fraction bits of the states and coefficients follow
    from their ranges (``deploy.plan``)."""

    data_bits: int = field(metadata=bounds(Between(4, 64, what="an integer")))
    """Input, state and command words [bits, sign included]."""
    coef_bits: int = field(metadata=bounds(Between(4, 64, what="an integer")))
    """Coefficient words [bits]."""
    acc_bits: int = field(metadata=bounds(Between(8, 128, what="an integer")))
    """Accumulator words [bits]."""
    input_frac_bits: int = field(metadata=bounds(AtLeast(0)))
    """Fraction bits of the monitor's sample x (data_bits - input_frac_bits integer bits)."""
    output_frac_bits: int = field(metadata=bounds(AtLeast(0)))
    """Fraction bits of the command word."""
    rounding: str = field(metadata=bounds(OneOf("half_up", "truncate")))
    """Rounding of every right shift: half_up, or truncate (toward -inf)."""
    realisation: str = field(metadata=bounds(OneOf("direct", "coupled")))
    """Resonator realisation: direct (r_t, r_{t-1}) or coupled (the normal form)."""
    headroom_bits: int = field(metadata=bounds(Between(0, 8, what="an integer")))
    """Integer bits of a state word over its measured peak (each doubles its range)."""
    range_spills: int = field(metadata=bounds(AtLeast(1)))
    """Training spills of the record's setting on which the float step's peaks are measured."""
    word_bits: list[int] = field(
        metadata=bounds(ListOf(Between(4, 64, what="an integer"), "word lengths", non_empty=True))
    )
    """``quantize``: the data and coefficient word lengths of the study [bits]; the input and
    command keep the integer bits above, the accumulator max(acc_bits, 2 w + 8) up to 62."""
    realisations: list[str] = field(
        metadata=bounds(ListFrom(("direct", "coupled")), Distinct("realisations"))
    )
    """``quantize``: the realisations compared."""
    n_jobs: int = field(
        metadata=bounds(
            Satisfies(lambda n: n >= 1 or n == -1, "an integer >= 1, or -1 (one per core)")
        ),
    )
    """``quantize``: parallel scoring processes (-1: one per core), one torch thread each."""

    def __post_init__(self) -> None:
        check_bounds(self, "deploy")
        _require(
            self.input_frac_bits <= self.data_bits - 2,
            "deploy.input_frac_bits",
            f"an integer up to deploy.data_bits - 2 = {self.data_bits - 2} (the input holds the "
            "setpoint 1 and a sign)",
            self.input_frac_bits,
        )
        _require(
            self.acc_bits >= self.data_bits + self.coef_bits,
            "deploy.acc_bits",
            f"at least deploy.data_bits + deploy.coef_bits = {self.data_bits + self.coef_bits} "
            "(a product's width)",
            self.acc_bits,
        )
        _require(
            self.output_frac_bits < self.data_bits - 1,
            "deploy.output_frac_bits",
            f"an integer below deploy.data_bits - 1 = {self.data_bits - 1} (the command reaches 1)",
            self.output_frac_bits,
        )
        # The study keeps the input's and the command's integer bits: each word must hold them.
        integer_bits = max(
            self.data_bits - self.input_frac_bits, self.data_bits - self.output_frac_bits
        )
        _require(
            min(self.word_bits) > integer_bits,
            "deploy.word_bits",
            f"word lengths above {integer_bits} (the input's and command's integer bits) in [4, 64]",
            list(self.word_bits),
        )


@dataclass
class RunConfig:
    """Top-level schema of ``conf/config.yaml``.

    ``reward``, ``policy`` and ``algo`` hold the schema of the chosen option (``EmaReward``
    or ``SumReward``, ``PidPolicy`` or ``MlpPolicy``, one of ``ALGO_OPTIONS``): each
    group YAML names its schema in its defaults list, so a key the option does not read is
    rejected at compose time and never enters the run's identity. OmegaConf has no unions
    of structured types, hence ``Any`` here; ``to_run_config`` builds the typed object.
    """

    sim: SimConfig = MISSING
    state: StateConfig = MISSING
    reward: Any = MISSING
    policy: Any = MISSING
    algo: Any = MISSING
    train: TrainConfig = field(default_factory=TrainConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    pid: PidConfig = MISSING
    tune: TuneConfig = field(default_factory=TuneConfig)
    validate: ValidateConfig = field(default_factory=ValidateConfig)
    robustness: RobustnessConfig = field(default_factory=RobustnessConfig)
    deploy: DeployConfig = MISSING
    seed: int = field(default=0, metadata=bounds(SEED))
    """Setting seed of the run (fixes the ripple spectrum) and the training seed, in
    [0, ``MAX_SEED``]."""
    results_dir: str = field(
        default="results",
        metadata=bounds(
            Satisfies(lambda path: bool(path.strip()), "a non-empty directory path"), FilePath()
        ),
    )
    """Root of everything a run writes."""
    logger: str = field(default="none", metadata=bounds(OneOf("none", "tensorboard")))
    """Training logger: ``none`` or ``tensorboard`` (event files under the run directory)."""
    row: str = ""
    """Label of ``conf/experiment/<row>.yaml``, kept in the saved config only: a table names
    its rows from the sweep it was asked for, never from who trained a record first."""
    reuse_records: bool = False
    """Accept done records made by other code (another ``code_fingerprint``: the package's
    source or the numeric libraries changed) instead of retraining them, and let ``table``
    aggregate such a mix. Off by default; the table's provenance says when it was on."""
    sweep_id: str = field(
        default="",
        metadata=bounds(
            Satisfies(
                lambda s: s == "" or re.fullmatch(r"[0-9a-f]{32}", s) is not None,
                "empty or 32 hex digits",
            )
        ),
    )
    """Set by ``sweep`` (and ``-m``) on each of its jobs and kept in the record's provenance,
    so the sweep's report counts what it trained itself; not part of the run's identity."""

    def __post_init__(self) -> None:
        check_bounds(self, "")
        if isinstance(self.sim, SimConfig) and isinstance(self.state, StateConfig):
            nyquist = 0.5e3 / self.sim.step_ms
            _require(
                max(self.state.resonator_hz) < nyquist,
                "state.resonator_hz",
                f"frequencies below the loop's Nyquist frequency {nyquist:g} Hz",
                list(self.state.resonator_hz),
            )
        if isinstance(self.algo, BpttConfig) and isinstance(self.sim, SimConfig):
            _require(
                self.sim.backend == "reduced",
                "sim.backend",
                "reduced with algo=bptt (tracking is not differentiable)",
                self.sim.backend,
            )
        if isinstance(self.algo, ArsConfig) and isinstance(self.policy, PidPolicy | MlpPolicy):
            # ARS perturbs the weights themselves: it has no action noise to make state-dependent.
            _require(
                not self.policy.sde,
                "policy.sde",
                "false with algo=ars (ARS explores by perturbing the weights: add policy.sde=false)",
                self.policy.sde,
            )


GROUP_OPTIONS: dict[str, tuple[str, dict[str, type]]] = {
    "reward": ("kind", {"ema": EmaReward, "sum": SumReward, "sdf": SdfReward}),
    "policy": ("kind", {"pid": PidPolicy, "nn": MlpPolicy}),
    "algo": ("name", ALGO_OPTIONS),  # the schemas of agents.algorithms.REGISTRY's entries
}
"""Groups with one schema per option: group -> (discriminator key, option -> schema)."""


def register_configs() -> None:
    """Store the schemas so YAML files are validated against them at compose time."""
    cs = ConfigStore.instance()
    cs.store(name="run_schema", node=RunConfig)
    for group, (_, options) in GROUP_OPTIONS.items():
        for option, schema in options.items():
            cs.store(group=group, name=f"{option}_schema", node=schema)


def build_schema(schema: type, values: dict[str, Any]) -> Any:
    """``schema`` filled with ``values`` through OmegaConf (type conversion, unknown keys
    rejected), then instantiated, which runs its range checks."""
    try:
        return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(schema), values))
    except ConfigError:
        raise
    except Exception as err:  # omegaconf wraps __post_init__ errors
        cause = err.__cause__ or err.__context__
        if isinstance(cause, ConfigError):
            raise cause from None
        raise ConfigError(str(err).splitlines()[0]) from None


def to_run_config(cfg: DictConfig | dict[str, Any]) -> RunConfig:
    """Turn a composed config (or its plain-dict form) into typed objects, running every range check."""
    container = cfg if isinstance(cfg, dict) else OmegaConf.to_container(cfg, resolve=True)
    assert isinstance(container, dict)
    plain = {str(k): v for k, v in container.items() if k != "hydra"}
    typed: dict[str, Any] = {}
    for group, (key, options) in GROUP_OPTIONS.items():
        node = plain.pop(group, None)
        if not isinstance(node, dict):
            raise ConfigError(f"{group} is missing: accepted {group}={{{','.join(options)}}}")
        choice = node.get(key)
        if choice not in options:
            raise ConfigError(
                f"{group}.{key}={choice!r} is invalid: accepted one of: {', '.join(options)}"
            )
        typed[group] = build_schema(options[choice], node)
    # The option groups are typed above; an empty placeholder fills RunConfig's Any fields.
    run = build_schema(RunConfig, {**plain, **{group: {} for group in GROUP_OPTIONS}})
    return dataclasses.replace(run, **typed)
