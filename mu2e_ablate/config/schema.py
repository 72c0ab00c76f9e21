"""Configuration schemas: one dataclass per Hydra config group, registered in the ConfigStore.

Every parameter of a run is defined here once, with its unit and meaning. The YAML files
under ``conf/`` only choose values; they are merged onto these typed schemas, so a typo'd
key or a wrong type fails at compose time. Range checks live in ``__post_init__`` and run
when a composed config is turned into these objects (``to_run_config``); they raise
``ConfigError`` with a one-line message naming the key and what is accepted.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf


class ConfigError(ValueError):
    """A configuration value is invalid; the message is one line naming key and accepted values."""


def shown(value: object, limit: int = 60) -> str:
    """``value`` as text for a one-line message: whole when short, else its start and its
    length, so a 10,000-character mistake does not become a 10,000-character line."""
    text = value if isinstance(value, str) else repr(value)
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _require(ok: bool, key: str, accepted: str, value: Any) -> None:
    if not ok:
        raise ConfigError(f"{key}={shown(repr(value))} is invalid: accepted {accepted}")


MAX_SEED = 2**32 - 1
"""Largest seed: a run's ``seed`` reaches ``np.random.seed`` (through SB3's
``set_random_seed``), which takes [0, 2**32 - 1]; the setting streams
(``mu2e_ablate.sim.seeding``) and torch take more, so this is the binding limit. Every
key holding seeds is checked against it, since any of them can become a run's ``seed``."""

SEEDS = f"[0, {MAX_SEED}] (2**32 - 1, numpy's seed range)"


def _require_seeds(key: str, seeds: list[int], non_empty: bool = True) -> None:
    """``seeds`` (the value of ``key``) are seeds: integers in [0, MAX_SEED]."""
    _require(
        (len(seeds) >= 1 or not non_empty) and all(0 <= s <= MAX_SEED for s in seeds),
        key,
        f"a non-empty list of integers in {SEEDS}",
        list(seeds),
    )


NAME_MAX, PATH_MAX = 255, 4096
"""Linux's limits: bytes of one path component, and of a whole path with its NUL."""


def check_path(key: str, path: str) -> None:
    """``path`` (the value of ``key``) can name a file on Linux: no NUL, every component at
    most ``NAME_MAX`` bytes and the whole less than ``PATH_MAX`` (UTF-8); else the OS would
    refuse it only when the first file is written, after the work.

    Raises:
        ConfigError: naming ``key`` and the limits.
    """
    encoded = path.encode("utf-8", "surrogateescape")
    longest = max((len(part) for part in encoded.split(b"/")), default=0)
    if b"\0" in encoded or longest > NAME_MAX or len(encoded) >= PATH_MAX:
        raise ConfigError(
            f"{key}={shown(path)} is invalid: accepted a path without NUL whose every component "
            f"is at most {NAME_MAX} bytes and whole at most {PATH_MAX - 1} bytes (UTF-8)"
        )


@dataclass
class SimConfig:
    """Reduced resonant-extraction model of the Mu2e Delivery Ring spill (see ``mu2e_ablate.sim``).

    No field has a default here: the values live once, in ``conf/sim/<preset>.yaml``.
    """

    name: str
    """Preset name (for records only)."""
    backend: str
    """Simulator backend: ``reduced`` (differentiable torch model) or ``tracking``
    (macro-particles through a Henon-type one-turn map; slower, for validation)."""
    n_steps: int
    """Control steps per spill (one step = ``step_ms``)."""
    step_ms: float
    """Control step and spill-rate bin width [ms] (10 kHz loop)."""
    substeps: int
    """Integration sub-steps per control step."""
    initial_circulating: float
    """F0: beam fraction inside the stable triangle at the start of the spill."""
    extracted_fraction: float
    """Fraction of the beam the ramp extracts, linearly in time, over the spill."""
    triangle_factor: float
    """c: stable-triangle size per unit tune distance, R = c * |delta| [sigma per unit tune]."""
    ripple_hz: list[float]
    """Frequencies of the power-supply ripple lines [Hz]."""
    ripple_tune: list[float]
    """Median tune amplitude of each ripple line [unit tune]."""
    ripple_line_sigma: float
    """Log-normal spread of each line's amplitude between setting seeds [ln units]."""
    ripple_overall_sigma: float
    """Log-normal spread common to all lines between setting seeds [ln units]."""
    episode_amplitude_jitter: float
    """Relative rms jitter of each line's amplitude from spill to spill."""
    episode_phase_jitter: float
    """Rms jitter of each line's phase from spill to spill [rad]."""
    episode_timing_jitter_ms: float
    """Rms jitter of the spill start relative to the mains phase, common to all lines [ms]."""
    noise_tune_rms: float
    """Rms of the coloured tune noise [unit tune]."""
    noise_tau_ms: float
    """Correlation time of the coloured noise (OU process, then a first-order low-pass) [ms]."""
    actuator_gain: float
    """g: tune shift per unit normalised quad-current command [unit tune]."""
    screening_cutoff_hz: float
    """f_c: first-order cutoff of the beam-pipe eddy-current screening [Hz]."""
    latency_steps: int
    """L: control steps between a command and its application."""
    transit_delay_ms: float
    """Pure delay from the septum to the spill monitor [ms]."""
    transit_tail_ms: float
    """Time constant of the exponential tail of the transit-time kernel [ms]."""
    monitor_noise: float
    """Rms additive noise of the spill monitor, in units of the nominal spill rate."""
    fill_bins: int
    """Bins at the spill start excluded from the SDF and from the error signal (transit fill-up)."""
    dtype: str
    """Torch dtype of the simulation: ``float32`` or ``float64``."""
    revolution_us: float
    """Tracking: Delivery Ring revolution period [us]."""
    tracking_particles: int
    """Tracking: macro-particles per spill."""
    sextupole_strength: float
    """Tracking: normalised thin-sextupole kick S, p <- p + S x^2 [1 / sigma]."""
    septum_sigma: float
    """Tracking: septum position; a particle with x beyond it is extracted [sigma]."""
    tracking_prep_turns: int
    """Tracking: turns at the initial tune before the spill, to let the unstable tail leave."""

    def __post_init__(self) -> None:
        _require(
            self.backend in ("reduced", "tracking"),
            "sim.backend",
            "one of: reduced, tracking",
            self.backend,
        )
        _require(
            self.revolution_us > 0, "sim.revolution_us", "a value > 0 [us]", self.revolution_us
        )
        _require(
            self.tracking_particles >= 1,
            "sim.tracking_particles",
            "an integer >= 1",
            self.tracking_particles,
        )
        _require(
            self.sextupole_strength > 0,
            "sim.sextupole_strength",
            "a value > 0",
            self.sextupole_strength,
        )
        _require(
            self.septum_sigma > 0, "sim.septum_sigma", "a value > 0 [sigma]", self.septum_sigma
        )
        _require(
            self.tracking_prep_turns >= 0,
            "sim.tracking_prep_turns",
            "an integer >= 0",
            self.tracking_prep_turns,
        )
        _require(self.n_steps >= 2, "sim.n_steps", "an integer >= 2", self.n_steps)
        _require(self.step_ms > 0, "sim.step_ms", "a value > 0 [ms]", self.step_ms)
        _require(self.substeps >= 1, "sim.substeps", "an integer >= 1", self.substeps)
        _require(
            0 < self.initial_circulating < 1,
            "sim.initial_circulating",
            "a fraction in (0, 1)",
            self.initial_circulating,
        )
        _require(
            0 < self.extracted_fraction < self.initial_circulating,
            "sim.extracted_fraction",
            f"a fraction in (0, initial_circulating={self.initial_circulating})",
            self.extracted_fraction,
        )
        _require(
            self.triangle_factor > 0, "sim.triangle_factor", "a value > 0", self.triangle_factor
        )
        _require(
            len(self.ripple_hz) == len(self.ripple_tune),
            "sim.ripple_tune",
            f"a list as long as sim.ripple_hz ({len(self.ripple_hz)})",
            list(self.ripple_tune),
        )
        _require(
            all(f > 0 for f in self.ripple_hz),
            "sim.ripple_hz",
            "frequencies > 0 [Hz]",
            list(self.ripple_hz),
        )
        _require(
            all(a >= 0 for a in self.ripple_tune),
            "sim.ripple_tune",
            "amplitudes >= 0",
            list(self.ripple_tune),
        )
        for key in (
            "ripple_line_sigma",
            "ripple_overall_sigma",
            "episode_amplitude_jitter",
            "episode_phase_jitter",
            "episode_timing_jitter_ms",
            "noise_tune_rms",
            "monitor_noise",
            "transit_delay_ms",
        ):
            value = getattr(self, key)
            _require(
                value >= 0 and math.isfinite(value), f"sim.{key}", "a finite value >= 0", value
            )
        _require(self.noise_tau_ms > 0, "sim.noise_tau_ms", "a value > 0 [ms]", self.noise_tau_ms)
        _require(
            self.transit_tail_ms > 0,
            "sim.transit_tail_ms",
            "a value > 0 [ms]",
            self.transit_tail_ms,
        )
        _require(
            self.actuator_gain > 0,
            "sim.actuator_gain",
            "a value > 0 [unit tune]",
            self.actuator_gain,
        )
        _require(
            self.screening_cutoff_hz > 0,
            "sim.screening_cutoff_hz",
            "a value > 0 [Hz]",
            self.screening_cutoff_hz,
        )
        _require(
            self.latency_steps >= 0, "sim.latency_steps", "an integer >= 0", self.latency_steps
        )
        _require(
            0 <= self.fill_bins < self.n_steps - 1,
            "sim.fill_bins",
            f"an integer in [0, n_steps-1={self.n_steps - 1})",
            self.fill_bins,
        )
        _require(
            self.dtype in ("float32", "float64"), "sim.dtype", "float32 or float64", self.dtype
        )


STATE_FEATURES = ("P", "I", "D", "Act", "CD", "Over1", "Res")


@dataclass
class StateConfig:
    """Which state features the controller observes (see ``mu2e_ablate.task.features``)."""

    name: str = "pid_act"
    """Preset name (for records and tables)."""
    features: list[str] = field(default_factory=lambda: ["P", "I", "D", "Act"])
    """Ordered feature names, from: P, I, D, Act, CD, Over1, Res (``Res`` expands to the
    2 * len(resonator_hz) resonator taps R<f>a = r_t(f), R<f>b = r_{t-1}(f))."""
    resonator_hz: list[float] = field(default_factory=lambda: [60.0, 120.0, 180.0, 360.0, 720.0])
    """Frequencies of the damped resonators on the error behind ``Res`` [Hz]."""
    resonator_pole: float = 0.995
    """Pole radius rho of every resonator (decay time step_ms / (1 - rho): 20 ms at 0.995)."""
    resonator_scale: float = 1.0
    """Extra divisor of the resonator taps, on top of the documented order-1 scale
    (``mu2e_ablate.features``); > 1 shrinks the features (and the actor's step on their weights)."""

    def __post_init__(self) -> None:
        _require(
            len(self.resonator_hz) >= 1 and all(0 < f for f in self.resonator_hz),
            "state.resonator_hz",
            "a non-empty list of frequencies > 0 [Hz]",
            list(self.resonator_hz),
        )
        _require(
            len(set(self.resonator_hz)) == len(self.resonator_hz),
            "state.resonator_hz",
            "frequencies without repeats",
            list(self.resonator_hz),
        )
        _require(
            0 < self.resonator_pole < 1,
            "state.resonator_pole",
            "a pole radius in (0, 1)",
            self.resonator_pole,
        )
        _require(
            self.resonator_scale > 0 and math.isfinite(self.resonator_scale),
            "state.resonator_scale",
            "a finite value > 0",
            self.resonator_scale,
        )
        bad = [f for f in self.features if f not in STATE_FEATURES]
        _require(
            not bad and len(self.features) > 0,
            "state.features",
            f"a non-empty list from {list(STATE_FEATURES)}",
            list(self.features),
        )
        _require(
            len(set(self.features)) == len(self.features),
            "state.features",
            "names without repeats",
            list(self.features),
        )


@dataclass
class EvalConfig:
    """Held-out evaluation."""

    episodes: int = 32
    """Held-out spills per setting seed."""
    setting_seeds: list[int] = field(default_factory=lambda: list(range(9)))
    """Setting seeds evaluated by ``make table`` and used to tune the PID."""
    backend: str = "sim"
    """Simulator of the held-out evaluation: ``sim`` (as ``sim.backend``), ``reduced`` or
    ``tracking`` (macro-particles; ~1 s per spill, for final tables)."""

    def __post_init__(self) -> None:
        _require(self.episodes >= 1, "eval.episodes", "an integer >= 1", self.episodes)
        _require(
            self.backend in ("sim", "reduced", "tracking"),
            "eval.backend",
            "one of: sim, reduced, tracking",
            self.backend,
        )
        _require_seeds("eval.setting_seeds", list(self.setting_seeds))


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
    gains_file: str
    """Gains file that ``tune-pid`` writes and evaluation reads; ``auto`` =
    ``<results_dir>/pid/<sim.name>-<hash of the sim config>.yaml``, so a changed simulator
    never reuses gains tuned for another."""
    tune_iterations: int
    """Adam iterations of the gradient tuning."""
    tune_episodes: int
    """Spills per setting seed in each tuning batch (fresh tuning episodes every iteration)."""
    tune_lr: float
    """Adam learning rate on the scaled gains."""
    pidr_iterations: int
    """Adam iterations of the PID+R baseline's tuning (PID plus the resonators of the
    ``pid_act_res`` state preset, one gain set for all settings, on the same tuning spills)."""
    pidr_lr: float
    """Adam learning rate on the PID+R weights (cosine decay to 0)."""

    def __post_init__(self) -> None:
        _require(
            self.tune_iterations >= 1,
            "pid.tune_iterations",
            "an integer >= 1",
            self.tune_iterations,
        )
        _require(
            self.tune_episodes >= 1, "pid.tune_episodes", "an integer >= 1", self.tune_episodes
        )
        _require(self.tune_lr > 0, "pid.tune_lr", "a value > 0", self.tune_lr)
        _require(
            self.pidr_iterations >= 1,
            "pid.pidr_iterations",
            "an integer >= 1",
            self.pidr_iterations,
        )
        _require(self.pidr_lr > 0, "pid.pidr_lr", "a value > 0", self.pidr_lr)
        if self.gains_file != "auto":
            check_path("pid.gains_file", self.gains_file)


@dataclass
class EmaReward:
    """Reward ``-EMA_t``, ``EMA_t = alpha |e_t| + (1 - alpha) EMA_{t-1}`` (see ``task.rewards``)."""

    kind: str = "ema"
    """Discriminator of the reward group."""
    alpha: float = 0.5
    """EMA weight of the newest |e|, in [0, 1]."""

    def __post_init__(self) -> None:
        _require(self.kind == "ema", "reward.kind", "ema for this schema", self.kind)
        _require(0.0 <= self.alpha <= 1.0, "reward.alpha", "a value in [0, 1]", self.alpha)


@dataclass
class SumReward:
    """Reward minus the running sum of |e| (see ``task.rewards``); it has no parameter."""

    kind: str = "sum"
    """Discriminator of the reward group."""

    def __post_init__(self) -> None:
        _require(self.kind == "sum", "reward.kind", "sum for this schema", self.kind)


@dataclass
class SdfReward:
    """The spill's SDF, given once at its last step (0 before): the table's objective
    itself (see ``task.rewards``); it has no parameter."""

    kind: str = "sdf"
    """Discriminator of the reward group."""

    def __post_init__(self) -> None:
        _require(self.kind == "sdf", "reward.kind", "sdf for this schema", self.kind)


RewardConfig = EmaReward | SumReward | SdfReward
"""A reward option: the schema named by ``reward.kind``."""


@dataclass
class _ActorCritic:
    """Fields every actor shares: the critic and the exploration noise."""

    critic_hidden: list[int] = field(default_factory=lambda: [64, 64])
    """Hidden layers of the critic (value function for PPO, Q-functions for SAC)."""
    log_std_init: float = -2.5
    """Initial log standard deviation of the exploration noise: of the command [ln command],
    or with ``sde`` of the noise weights per (scaled) feature."""
    sde: bool = False
    """Generalised state-dependent exploration: noise = features . W_noise, W_noise drawn
    every ``sde_sample_freq`` steps; for the linear actor this is noise on the gains."""
    sde_sample_freq: int = -1
    """Steps between redraws of W_noise (-1: once per rollout, i.e. per spill with PPO)."""

    def _check_common(self) -> None:
        widths = list(self.critic_hidden)
        _require(
            len(widths) >= 1 and all(h >= 1 for h in widths),
            "policy.critic_hidden",
            "a non-empty list of widths >= 1",
            widths,
        )
        _require(
            math.isfinite(self.log_std_init),
            "policy.log_std_init",
            "a finite value",
            self.log_std_init,
        )


@dataclass
class PidPolicy(_ActorCritic):
    """Neuralized PID: the actor is one linear layer over the state features, a = K . f + b."""

    kind: str = "pid"
    """Discriminator of the policy group."""
    init: str = "pid"
    """Initial actor weights: ``pid`` (the tuned PID gains; other features 0) or ``zero``."""

    def __post_init__(self) -> None:
        _require(self.kind == "pid", "policy.kind", "pid for this schema", self.kind)
        _require(self.init in ("pid", "zero"), "policy.init", "one of: pid, zero", self.init)
        self._check_common()


@dataclass
class MlpPolicy(_ActorCritic):
    """MLP actor over the state features (tanh hidden units with PPO, ReLU with SAC: SB3's
    defaults for each), randomly initialised."""

    kind: str = "nn"
    """Discriminator of the policy group."""
    actor_hidden: list[int] = field(default_factory=lambda: [64, 64])
    """Hidden layers of the actor."""

    def __post_init__(self) -> None:
        _require(self.kind == "nn", "policy.kind", "nn for this schema", self.kind)
        widths = list(self.actor_hidden)
        _require(
            len(widths) >= 1 and all(h >= 1 for h in widths),
            "policy.actor_hidden",
            "a non-empty list of widths >= 1",
            widths,
        )
        self._check_common()


PolicyConfig = PidPolicy | MlpPolicy
"""A policy option: the schema named by ``policy.kind``."""


@dataclass
class _RlAlgo:
    """Fields both stable-baselines3 algorithms read."""

    learning_rate: float = 1e-4
    """Adam learning rate (the paper's 1e-4)."""
    gamma: float = 0.99
    """Discount factor per control step."""

    def _check_common(self) -> None:
        _require(self.learning_rate > 0, "algo.learning_rate", "a value > 0", self.learning_rate)
        _require(0 < self.gamma <= 1, "algo.gamma", "a value in (0, 1]", self.gamma)


@dataclass
class _OnPolicyAlgo(_RlAlgo):
    """Fields of the on-policy actor-critic algorithms (PPO, TRPO). One rollout =
    ``n_steps`` steps of each of the B spills."""

    n_steps: int = 430
    """Steps per env per rollout (430 = one spill per env)."""
    batch_size: int = 1720
    """Minibatch size of the rollout."""
    gae_lambda: float = 0.95
    """GAE lambda."""

    def _check_on_policy(self) -> None:
        self._check_common()
        _require(self.n_steps >= 1, "algo.n_steps", "an integer >= 1", self.n_steps)
        _require(self.batch_size >= 2, "algo.batch_size", "an integer >= 2", self.batch_size)
        _require(0 <= self.gae_lambda <= 1, "algo.gae_lambda", "a value in [0, 1]", self.gae_lambda)


@dataclass
class PpoConfig(_OnPolicyAlgo):
    """PPO from stable-baselines3: the clipped policy ratio over ``n_epochs`` passes."""

    name: str = "ppo"
    """Discriminator of the algo group."""
    n_epochs: int = 10
    """Passes over each rollout."""
    clip_range: float = 0.2
    """Policy-ratio clip."""
    ent_coef: float = 0.0
    """Entropy coefficient."""

    def __post_init__(self) -> None:
        _require(self.name == "ppo", "algo.name", "ppo for this schema", self.name)
        self._check_on_policy()
        _require(self.n_epochs >= 1, "algo.n_epochs", "an integer >= 1", self.n_epochs)
        _require(self.clip_range > 0, "algo.clip_range", "a value > 0", self.clip_range)
        _require(self.ent_coef >= 0, "algo.ent_coef", "a value >= 0", self.ent_coef)


@dataclass
class SacConfig(_RlAlgo):
    """SAC from stable-baselines3 with the entropy coefficient tuned automatically."""

    name: str = "sac"
    """Discriminator of the algo group."""
    batch_size: int = 256
    """Minibatch size of the replay buffer."""
    buffer_size: int = 300000
    """Replay buffer size [transitions]."""
    learning_starts: int = 4300
    """Transitions collected before learning starts."""
    tau: float = 0.005
    """Target-network soft-update coefficient."""
    train_freq: int = 1
    """Vec-env steps between updates."""
    gradient_steps: int = 4
    """Gradient steps per update."""
    target_entropy: float = -4.0
    """Entropy target of the automatic entropy tuning [nats]; SB3's default -dim(A) = -1
    asks for a command noise of ~0.1, which alone ruins the spill."""
    ent_coef: float = 1e-3
    """Initial value of the automatically tuned entropy coefficient (SB3 starts at 1.0,
    which next to rewards of ~-0.4 per step swamps the reward)."""

    def __post_init__(self) -> None:
        _require(self.name == "sac", "algo.name", "sac for this schema", self.name)
        self._check_common()
        _require(self.batch_size >= 2, "algo.batch_size", "an integer >= 2", self.batch_size)
        _require(self.buffer_size >= 1, "algo.buffer_size", "an integer >= 1", self.buffer_size)
        _require(
            self.learning_starts >= 0,
            "algo.learning_starts",
            "an integer >= 0",
            self.learning_starts,
        )
        _require(0 < self.tau <= 1, "algo.tau", "a value in (0, 1]", self.tau)
        _require(self.train_freq >= 1, "algo.train_freq", "an integer >= 1", self.train_freq)
        _require(
            self.gradient_steps >= 1, "algo.gradient_steps", "an integer >= 1", self.gradient_steps
        )
        _require(
            math.isfinite(self.target_entropy),
            "algo.target_entropy",
            "a finite value [nats]",
            self.target_entropy,
        )
        _require(
            self.ent_coef > 0,
            "algo.ent_coef",
            "a value > 0 (initial entropy coefficient)",
            self.ent_coef,
        )


@dataclass
class BpttConfig:
    """Back-propagation through time: gradient ascent of the mean SDF through the
    differentiable simulator, on the run's actor (the analytic-gradient method; each actor
    structure's ceiling). Needs ``sim.backend=reduced``; reads no reward."""

    name: str = "bptt"
    """Discriminator of the algo group."""
    learning_rate: float = 1e-2
    """Adam learning rate of the neuralized PID's one linear layer (linear warm-up, then
    halved at each plateau of the curve-spill score)."""
    mlp_learning_rate: float = 1e-3
    """The same for the MLP actor: its many weights on order-1 features take steps ~10x
    smaller (docs/experiments.md: why this value)."""
    grad_clip: float = 1.0
    """Largest gradient norm of a step (the closed loop can ring; a clipped step stays sane)."""
    warmup: int = 15
    """Steps over which the learning rate rises linearly to ``learning_rate``: Adam's first
    steps are ~lr per weight whatever the gradient, which can throw a PID-started loop into
    ringing (docs/experiments.md: why this value)."""
    curve_every: int = 5
    """Steps between learning-curve points (curve spills, ``train.curve_episodes``); the
    best point on the curve spills is the actor kept (never the held-out spills)."""
    patience: int = 4
    """Curve points in a row without a gain of ``min_improvement`` before the learning
    rate halves (``agents.bptt.Plateau``)."""
    min_improvement: float = 2e-4
    """Smallest gain of the curve-spill SDF that counts as progress [SDF]."""
    lr_reductions: int = 2
    """Halvings of the learning rate; the plateau after the last one stops the ascent (the
    steps stop earlier than ``train.bptt_steps`` when it has converged)."""

    def __post_init__(self) -> None:
        _require(self.name == "bptt", "algo.name", "bptt for this schema", self.name)
        for key in ("learning_rate", "mlp_learning_rate"):
            value = getattr(self, key)
            _require(value > 0 and math.isfinite(value), f"algo.{key}", "a finite value > 0", value)
        _require(
            self.grad_clip > 0 and math.isfinite(self.grad_clip),
            "algo.grad_clip",
            "a finite value > 0",
            self.grad_clip,
        )
        _require(self.curve_every >= 1, "algo.curve_every", "an integer >= 1", self.curve_every)
        _require(self.warmup >= 0, "algo.warmup", "an integer >= 0 (steps)", self.warmup)
        _require(
            self.patience >= 1, "algo.patience", "an integer >= 1 (curve points)", self.patience
        )
        _require(
            self.min_improvement >= 0 and math.isfinite(self.min_improvement),
            "algo.min_improvement",
            "a finite value >= 0 [SDF]",
            self.min_improvement,
        )
        _require(
            self.lr_reductions >= 0, "algo.lr_reductions", "an integer >= 0", self.lr_reductions
        )


@dataclass
class TrpoConfig(_OnPolicyAlgo):
    """TRPO from sb3-contrib: PPO's actor-critic family, with the policy step bounded by a
    KL trust region (conjugate gradient and a line search) instead of a clipped ratio;
    ``batch_size`` is the critic's minibatch."""

    name: str = "trpo"
    """Discriminator of the algo group."""
    target_kl: float = 0.01
    """Largest KL divergence of one policy step (the trust region) [nats]."""
    n_critic_updates: int = 10
    """Critic passes over each rollout (``learning_rate`` is the critic's)."""
    cg_max_steps: int = 15
    """Conjugate-gradient steps of the natural-gradient direction."""
    cg_damping: float = 0.1
    """Damping of the Fisher-vector product."""

    def __post_init__(self) -> None:
        _require(self.name == "trpo", "algo.name", "trpo for this schema", self.name)
        self._check_on_policy()
        _require(
            self.target_kl > 0 and math.isfinite(self.target_kl),
            "algo.target_kl",
            "a finite value > 0 [nats]",
            self.target_kl,
        )
        _require(
            self.n_critic_updates >= 1,
            "algo.n_critic_updates",
            "an integer >= 1",
            self.n_critic_updates,
        )
        _require(self.cg_max_steps >= 1, "algo.cg_max_steps", "an integer >= 1", self.cg_max_steps)
        _require(self.cg_damping >= 0, "algo.cg_damping", "a value >= 0", self.cg_damping)


@dataclass
class ArsConfig:
    """Augmented random search (Mania, Guy & Recht 2018, sb3-contrib's ``ARS``): antithetic
    random perturbations of the actor's weights, each candidate scored by its return over
    whole spills; no critic and no gradient. Every candidate of an iteration runs at once on
    the batched env (``agents.ars``)."""

    name: str = "ars"
    """Discriminator of the algo group."""
    n_delta: int = 8
    """Random directions per iteration: 2 ``n_delta`` candidates, ``w + delta`` and ``w - delta``."""
    n_top: int = 4
    """Directions (the best by the larger return of their pair) that make the step."""
    delta_std: float = 0.005
    """Exploration: rms perturbation of each weight [the weight's own unit: command per
    unit of scaled feature]."""
    learning_rate: float = 0.005
    """Step size, divided by ``n_top`` times the std of the top candidates' returns."""
    n_eval_episodes: int = 1
    """Spills each candidate regulates per iteration."""
    common_spills: bool = True
    """Both members of a pair regulate the same spills (common random numbers), so their
    difference is the actor's and not the spills'."""
    keep_best: bool = True
    """End with the actor of the best learning-curve point (on the curve spills, as BPTT
    keeps its best), not the last iterate's."""

    def __post_init__(self) -> None:
        _require(self.name == "ars", "algo.name", "ars for this schema", self.name)
        _require(self.n_delta >= 1, "algo.n_delta", "an integer >= 1", self.n_delta)
        _require(
            1 <= self.n_top <= self.n_delta,
            "algo.n_top",
            f"an integer in [1, algo.n_delta={self.n_delta}]",
            self.n_top,
        )
        for key in ("delta_std", "learning_rate"):
            value = getattr(self, key)
            _require(value > 0 and math.isfinite(value), f"algo.{key}", "a finite value > 0", value)
        _require(
            self.n_eval_episodes >= 1,
            "algo.n_eval_episodes",
            "an integer >= 1",
            self.n_eval_episodes,
        )


AlgoConfig = PpoConfig | TrpoConfig | SacConfig | ArsConfig | BpttConfig
"""An algo option: the schema named by ``algo.name``."""


@dataclass
class TrainConfig:
    """Training budget and data."""

    timesteps: int = 550_400
    """Budget in env-steps (control steps summed over all spills); 550,400 = 1,280 spills = 20
    PPO rollouts of 64 spills (docs/experiments.md: why this budget)."""
    spills: int = 64
    """B: spills stepped together by the batched VecEnv."""
    episode_reuse: int = 1
    """Spills that share one disturbance episode (the paper rotated its seed every 1000)."""
    curve_every: int = 27520
    """Env-steps between learning-curve points (eval SDF on ``curve_episodes`` spills)."""
    curve_episodes: int = 16
    """Spills of the curve stream (disjoint from the held-out evaluation spills)."""
    actor_warmup: int = 0
    """Env-steps at the start during which only the critic learns (the actor is frozen), so
    a PID-initialised actor is not pushed around by an untrained critic."""
    bptt_steps: int = 300
    """BPTT's budget, of an ``algo=bptt`` run and of every RL run's ceiling: the most Adam
    steps; the ascent stops before when its curve-spill score has converged (``algo.patience``,
    ``algo.lr_reductions``). A step of the neuralized PID runs the compiled linear loop;
    one of the MLP goes through autograd, far slower per step (docs/performance)."""
    bptt_spills: int = 64
    """BPTT's fresh training spills per Adam step (setting ``seed``, training stream)."""
    progress_bar: bool = True
    """Show a progress bar while training."""

    def __post_init__(self) -> None:
        _require(
            1 <= self.timesteps <= 10**9,
            "train.timesteps",
            "an integer in [1, 1e9]",
            self.timesteps,
        )
        _require(self.spills >= 1, "train.spills", "an integer >= 1 (B)", self.spills)
        _require(
            self.episode_reuse >= 1, "train.episode_reuse", "an integer >= 1", self.episode_reuse
        )
        _require(self.curve_every >= 1, "train.curve_every", "an integer >= 1", self.curve_every)
        _require(
            self.curve_episodes >= 1, "train.curve_episodes", "an integer >= 1", self.curve_episodes
        )
        _require(self.actor_warmup >= 0, "train.actor_warmup", "an integer >= 0", self.actor_warmup)
        _require(
            1 <= self.bptt_steps <= 100_000,
            "train.bptt_steps",
            "an integer in [1, 100000]",
            self.bptt_steps,
        )
        _require(
            1 <= self.bptt_spills <= 4096,
            "train.bptt_spills",
            "an integer in [1, 4096]",
            self.bptt_spills,
        )


MAX_STUDY_NAME = 512
"""Longest Optuna study name: its RDB storage keeps names in a VARCHAR(512) column."""


@dataclass
class TuneConfig:
    """Optuna search (``python -m mu2e_ablate.studies.optuna``); not part of a run's identity."""

    target: str = "pid"
    """``pid``: K_P, K_I, K_D on closed-loop spills; ``agent``: RL hyperparameters."""
    n_trials: int = 50
    """Trials this invocation adds to the study."""
    total_trials: int = 0
    """If > 0: stop when the study holds this many complete trials (for several workers)."""
    storage: str = ""
    """Optuna storage: empty = SQLite file ``<results_dir>/tune/<target>/study.db``; an RDB URL
    (``postgresql://...``, ``mysql://...``, ``sqlite:///...``) or ``journal:<path>``."""
    study_name: str = ""
    """Study name; empty = ``<target>-<hash of the base config>``."""
    sampler_seed: int = 0
    """Seed of the TPE sampler."""
    pruner: str = "median"
    """Agent target: ``median``, ``hyperband`` or ``none``."""
    seeds: list[int] = field(default_factory=lambda: [0, 1])
    """Agent target: setting seeds each trial trains on (its value is their mean)."""
    reports: int = 4
    """Agent target: intermediate evaluations per trial (pruning points)."""
    pid_episodes: int = 8
    """PID target: tuning spills per setting seed scored by each trial."""
    heartbeat_s: int = 10
    """Heartbeat interval on RDB storages: a trial whose worker died is failed and retried."""

    def __post_init__(self) -> None:
        _require(self.target in ("pid", "agent"), "tune.target", "one of: pid, agent", self.target)
        _require(self.n_trials >= 1, "tune.n_trials", "an integer >= 1", self.n_trials)
        _require(self.total_trials >= 0, "tune.total_trials", "an integer >= 0", self.total_trials)
        _require(
            self.pruner in ("median", "hyperband", "none"),
            "tune.pruner",
            "one of: median, hyperband, none",
            self.pruner,
        )
        _require_seeds("tune.seeds", list(self.seeds))
        _require(
            0 <= self.sampler_seed <= MAX_SEED,
            "tune.sampler_seed",
            f"an integer in {SEEDS}",
            self.sampler_seed,
        )
        _require(
            len(self.study_name) <= MAX_STUDY_NAME,
            "tune.study_name",
            f"a name of at most {MAX_STUDY_NAME} characters (Optuna's RDB column)",
            self.study_name,
        )
        _require(self.reports >= 1, "tune.reports", "an integer >= 1", self.reports)
        _require(self.pid_episodes >= 1, "tune.pid_episodes", "an integer >= 1", self.pid_episodes)
        _require(self.heartbeat_s >= 1, "tune.heartbeat_s", "an integer >= 1 [s]", self.heartbeat_s)
        ok = not self.storage or self.storage.startswith("journal:") or "://" in self.storage
        _require(
            ok, "tune.storage", "empty, an RDB URL (dialect://...) or journal:<path>", self.storage
        )


@dataclass
class ValidateConfig:
    """Tracking validation (``python -m mu2e_ablate.studies.validate``); not part of a run's identity."""

    particles: int = 100000
    """Macro-particles per tracked spill (counting noise per bin ~ 1/sqrt(particles/430))."""
    setting_seed: int = 0
    """Setting whose disturbance both backends get."""
    episodes: int = 3
    """Spills of that setting compared (open loop), and run in closed loop with the PID."""

    def __post_init__(self) -> None:
        _require(
            1000 <= self.particles <= 10_000_000,
            "validate.particles",
            "an integer in [1000, 1e7]",
            self.particles,
        )
        _require(
            0 <= self.setting_seed <= MAX_SEED,
            "validate.setting_seed",
            f"an integer in {SEEDS}",
            self.setting_seed,
        )
        _require(self.episodes >= 1, "validate.episodes", "an integer >= 1", self.episodes)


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
        ]
    )
    """Shifts, each a name of ``conf/shift/*.yaml`` or a ``.yaml`` path."""
    n_jobs: int = -1
    """Parallel scoring processes (-1: one per core), one torch thread each."""

    def __post_init__(self) -> None:
        _require(
            len(self.shifts) >= 1 and len(set(self.shifts)) == len(self.shifts),
            "robustness.shifts",
            "a non-empty list of distinct shift names or .yaml paths",
            list(self.shifts),
        )
        _require(
            self.n_jobs >= 1 or self.n_jobs == -1,
            "robustness.n_jobs",
            "an integer >= 1, or -1 (one per core)",
            self.n_jobs,
        )


@dataclass
class RunConfig:
    """Top-level schema of ``conf/config.yaml``.

    ``reward``, ``policy`` and ``algo`` hold the schema of the chosen option (``EmaReward``
    or ``SumReward``, ``PidPolicy`` or ``MlpPolicy``, ``PpoConfig`` or ``SacConfig``): each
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
    seed: int = 0
    """Setting seed of the run (fixes the ripple spectrum) and the training seed, in
    [0, ``MAX_SEED``]."""
    results_dir: str = "results"
    """Root of everything a run writes."""
    logger: str = "none"
    """Training logger: ``none`` or ``tensorboard`` (event files under the run directory)."""
    row: str = ""
    """Label of ``conf/experiment/<row>.yaml``, kept in the saved config only: a table names
    its rows from the sweep it was asked for, never from who trained a record first."""
    reuse_records: bool = False
    """Accept done records made by other code (another ``code_fingerprint``: the package's
    source or the numeric libraries changed) instead of retraining them, and let ``table``
    aggregate such a mix. Off by default; the table's provenance says when it was on."""

    def __post_init__(self) -> None:
        _require(0 <= self.seed <= MAX_SEED, "seed", f"an integer in {SEEDS}", self.seed)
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
        _require(
            self.logger in ("none", "tensorboard"),
            "logger",
            "one of: none, tensorboard",
            self.logger,
        )
        _require(
            bool(self.results_dir.strip()),
            "results_dir",
            "a non-empty directory path",
            self.results_dir,
        )
        check_path("results_dir", self.results_dir)


GROUP_OPTIONS: dict[str, tuple[str, dict[str, type]]] = {
    "reward": ("kind", {"ema": EmaReward, "sum": SumReward, "sdf": SdfReward}),
    "policy": ("kind", {"pid": PidPolicy, "nn": MlpPolicy}),
    # the schemas of agents.algorithms.REGISTRY's entries
    "algo": (
        "name",
        {
            "ppo": PpoConfig,
            "trpo": TrpoConfig,
            "sac": SacConfig,
            "ars": ArsConfig,
            "bptt": BpttConfig,
        },
    ),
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
