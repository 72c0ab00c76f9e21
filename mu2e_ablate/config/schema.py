"""Configuration schemas: one dataclass per Hydra config group, registered in the ConfigStore.

Every parameter of a run is defined here once, with its unit and meaning. The YAML files
under ``conf/`` only choose values; they are merged onto these typed schemas, so a typo'd
key or a wrong type fails at compose time. A field's range is declared on the field itself
(``field(metadata=bounds(AtLeast(1)))``) and checked by one validator, ``check_bounds``,
which each ``__post_init__`` calls; the few checks that relate several fields follow it as
``_require`` calls. They run when a composed config is turned into these objects
(``to_run_config``) and raise ``ConfigError`` with a one-line message naming the key and
what is accepted; ``docs/configuration.md`` shows the same texts (``config.reference``).

The ``algo`` group's schemas are in ``config.algo_schema``, the settings of the commands
beside a run (``tune``, ``validate``, ``robustness``, ``deploy``) in ``config.study_schema``;
this module re-exports their names, so ``from mu2e_ablate.config.schema import PpoConfig``
works as before.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, DictConfig, OmegaConf

from mu2e_ablate.config.algo_schema import (  # noqa: F401 (re-exported)
    ALGO_OPTIONS,
    ArsConfig,
    BpttConfig,
    PpoConfig,
    SacConfig,
    TqcConfig,
    TrpoConfig,
    algo_option,
)
from mu2e_ablate.config.bounds import (
    SEED,
    SEED_LIST,
    Above,
    Between,
    ConfigError,
    Distinct,
    FilePath,
    Finite,
    FiniteAbove,
    ListFrom,
    ListOf,
    OneOf,
    Satisfies,
    _require,
    bounds,
    check_bounds,
    discriminator,
)
from mu2e_ablate.config.study_schema import (  # noqa: F401 (re-exported)
    MAX_STUDY_NAME,
    DeployConfig,
    RobustnessConfig,
    TuneConfig,
    ValidateConfig,
)

RESOLUTION = 1e-15
"""The smallest non-zero spread or jitter a key takes: far below anything physical, far above
the denormals (1e-320) the numerics should not meet, and below the values the calibration's
least squares tries (it keeps its trial points strictly inside its bounds, ~1e-10 from 0)."""
_SPREAD = Between(RESOLUTION, 3, note="[ln units]", or_zero=True)
"""A log-normal spread between settings: 0 (none) or up to 3 (a factor e^3 = 20 at one
sigma; the fit's own bound is 1.5)."""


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
    n_steps: int = field(metadata=bounds(Between(2, 100_000, what="an integer")))
    """Control steps per spill (one step = ``step_ms``)."""
    step_ms: float = field(metadata=bounds(Between(0.001, 10, note="[ms]")))
    """Control step and spill-rate bin width [ms] (10 kHz loop); from 1 us (finer than one
    Delivery Ring turn, 1.7 us, the reduced model means nothing) to 10 ms (a 100 Hz loop)."""
    substeps: int = field(metadata=bounds(Between(1, 1000, what="an integer")))
    """Integration sub-steps per control step."""
    initial_circulating: float = field(metadata=bounds(Between(0.01, 1, "[)", what="a fraction")))
    """F0: beam fraction inside the stable triangle at the start of the spill."""
    extracted_fraction: float = field(metadata=bounds(Between(0.01, 1, "[)", what="a fraction")))
    """Fraction of the beam the ramp extracts, linearly in time, over the spill (below
    ``initial_circulating``; from 1 %: the rate is normalised by it)."""
    triangle_factor: float = field(metadata=bounds(Between(1, 1e5, note="[sigma per unit tune]")))
    """c: stable-triangle size per unit tune distance, R = c * |delta| [sigma per unit tune]
    (372 in the Delivery Ring: the triangle holds a few sigma at tune distances of 1e-3)."""
    ripple_hz: list[float] = field(
        metadata=bounds(ListOf(Between(1, 1e5, note="[Hz]"), "frequencies"))
    )
    """Frequencies of the power-supply ripple lines [Hz] (mains harmonics; up to 100 kHz, the
    Nyquist frequency of the finest sub-step grid worth integrating)."""
    ripple_tune: list[float] = field(
        metadata=bounds(ListOf(Between(1e-12, 1, note="[unit tune]", or_zero=True), "amplitudes"))
    )
    """Median tune amplitude of each ripple line [unit tune]; 0 (off) or up to a whole unit of
    tune (the fractional tune lives in [0, 1); the ramp crosses 1e-2 to 8.5e-4 of it)."""
    ripple_line_sigma: float = field(metadata=bounds(_SPREAD))
    """Log-normal spread of each line's amplitude between setting seeds [ln units]."""
    ripple_overall_sigma: float = field(metadata=bounds(_SPREAD))
    """Log-normal spread common to all lines between setting seeds [ln units]."""
    episode_amplitude_jitter: float = field(
        metadata=bounds(Between(RESOLUTION, 1, note="(relative)", or_zero=True))
    )
    """Relative rms jitter of each line's amplitude from spill to spill (up to 100 %)."""
    episode_phase_jitter: float = field(
        metadata=bounds(Between(RESOLUTION, 2 * math.pi, note="[rad]", or_zero=True))
    )
    """Rms jitter of each line's phase from spill to spill [rad] (up to 2 pi: a uniform phase)."""
    episode_timing_jitter_ms: float = field(
        metadata=bounds(Between(RESOLUTION, 100, note="[ms]", or_zero=True))
    )
    """Rms jitter of the spill start relative to the mains phase, common to all lines [ms]
    (up to 100 ms, six mains periods: beyond one the phase is uniform anyway)."""
    noise_tune_rms: float = field(
        metadata=bounds(Between(1e-12, 1, note="[unit tune]", or_zero=True))
    )
    """Rms of the coloured tune noise [unit tune]; 0 (off) or up to a whole unit of tune (the
    calibration's sampler draws noise of rms 1 and scales it)."""
    noise_tau_ms: float = field(metadata=bounds(Between(0.001, 1000, note="[ms]")))
    """Correlation time of the coloured noise (OU process, then a first-order low-pass) [ms];
    from 1 us (white at any sub-step) to 1 s (a constant over a spill)."""
    actuator_gain: float = field(metadata=bounds(Between(1e-6, 0.1, note="[unit tune]")))
    """g: tune shift per unit normalised quad-current command [unit tune] (8e-4 at Mu2e; up to
    ten times the ramp's whole tune distance)."""
    screening_cutoff_hz: float = field(metadata=bounds(Between(1, 1e7, note="[Hz]")))
    """f_c: first-order cutoff of the beam-pipe eddy-current screening [Hz] (2 kHz; 10 MHz is
    no screening at any sub-step)."""
    latency_steps: int = field(metadata=bounds(Between(0, 1000, what="an integer")))
    """L: control steps between a command and its application."""
    transit_delay_ms: float = field(metadata=bounds(Between(1e-6, 100, note="[ms]", or_zero=True)))
    """Pure delay from the septum to the spill monitor [ms] (0.15 ms: a hundred turns; up to
    100 ms, two spills)."""
    transit_tail_ms: float = field(metadata=bounds(Between(0.001, 100, note="[ms]")))
    """Time constant of the exponential tail of the transit-time kernel [ms]."""
    monitor_noise: float = field(
        metadata=bounds(Between(1e-9, 1, note="[nominal rate]", or_zero=True))
    )
    """Rms additive noise of the spill monitor, in units of the nominal spill rate (0.02; up
    to the rate itself)."""
    fill_bins: int
    """Bins at the spill start excluded from the SDF and from the error signal (transit fill-up)."""
    dtype: str = field(
        metadata=bounds(Satisfies(lambda d: d in ("float32", "float64"), "float32 or float64"))
    )
    """Torch dtype of the simulation: ``float32`` or ``float64``."""
    revolution_us: float = field(metadata=bounds(Between(0.1, 30, note="[us]")))
    """Tracking: Delivery Ring revolution period [us] (1.695; 0.1 to 30 us spans rings of
    30 m to 9 km, the Tevatron's 21 us among them)."""
    tracking_particles: int = field(metadata=bounds(Between(1, 10**7, what="an integer")))
    """Tracking: macro-particles per spill."""
    sextupole_strength: float = field(metadata=bounds(Between(1e-4, 10, note="[1 / sigma]")))
    """Tracking: normalised thin-sextupole kick S, p <- p + S x^2 [1 / sigma]."""
    septum_sigma: float = field(metadata=bounds(Between(0.1, 100, note="[sigma]")))
    """Tracking: septum position; a particle with x beyond it is extracted [sigma]."""
    tracking_prep_turns: int = field(metadata=bounds(Between(0, 10**6, what="an integer")))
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


MAX_BATCH_SAMPLES = 2**27
"""Integration sub-steps of the largest batch of spills a run simulates at once (spills x
sim.n_steps x sim.substeps): 134 M, about 1 GiB per float64 array of the batch, a few of them
at once, within this machine's 24 GiB (the default run's largest batch is 0.28 M)."""
BATCH_FITS = f"at most {MAX_BATCH_SAMPLES:.3g} sub-steps a batch with sim.n_steps x sim.substeps"
"""What a batch's spill count accepts (``RunConfig._check_batch_memory``)."""
TUNING_BATCH_FITS = (
    f"at most {MAX_BATCH_SAMPLES:.3g} sub-steps a batch with len(eval.setting_seeds) x "
    "sim.n_steps x sim.substeps (the tuning simulates every setting at once)"
)
"""What a PID tuning's spills per setting accept (``RunConfig._check_batch_memory``)."""
MAX_SETTINGS = 4096
"""Setting seeds of one evaluation at most (each tuning batch holds spills of all of them)."""


@dataclass
class EvalConfig:
    """Held-out evaluation."""

    episodes: int = field(default=32, metadata=bounds(Between(1, 4096, what="an integer")))
    """Held-out spills per setting seed."""
    setting_seeds: list[int] = field(
        default_factory=lambda: list(range(9)),
        metadata=bounds(
            SEED_LIST,
            Satisfies(lambda s: len(s) <= MAX_SETTINGS, f"at most {MAX_SETTINGS} setting seeds"),
        ),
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
    tune_iterations: int = field(metadata=bounds(Between(1, 10**6, what="an integer")))
    """Adam iterations of the gradient tuning."""
    tune_episodes: int = field(metadata=bounds(Between(1, 4096, what="an integer")))
    """Spills per setting seed in each tuning batch (fresh tuning episodes every iteration)."""
    tune_lr: float = field(metadata=bounds(Above(0)))
    """Adam learning rate on the scaled gains."""
    pidr_iterations: int = field(metadata=bounds(Between(1, 10**6, what="an integer")))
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
        metadata=bounds(ListOf(Between(1, 4096, what="an integer"), "widths", non_empty=True)),
    )
    """Hidden layers of the critic (value function for PPO, Q-functions for SAC)."""
    log_std_init: float = field(default=-2.5, metadata=bounds(Finite()))
    """Initial log standard deviation of the exploration noise: of the command [ln command],
    or with ``sde`` of the noise weights per (scaled) feature."""
    sde: bool = False
    """Generalised state-dependent exploration: noise = features . W_noise, W_noise drawn
    every ``sde_sample_freq`` steps; for the linear actor this is noise on the gains."""
    sde_sample_freq: int = field(
        default=-1,
        metadata=bounds(Between(-1, 10**6, what="an integer", note="(-1: once a rollout)")),
    )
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
        metadata=bounds(ListOf(Between(1, 4096, what="an integer"), "widths", non_empty=True)),
    )
    """Hidden layers of the actor."""


@dataclass
class TrainConfig:
    """Training budget and data."""

    timesteps: int = field(default=550_400, metadata=bounds(Between(1, 10**9, what="an integer")))
    """Budget in env-steps (control steps summed over all spills); 550,400 = 1,280 spills = 20
    PPO rollouts of 64 spills (docs/experiments.md: why this budget)."""
    spills: int = field(
        default=64, metadata=bounds(Between(1, 4096, what="an integer", note="(B)"))
    )
    """B: spills stepped together by the batched VecEnv."""
    episode_reuse: int = field(default=1, metadata=bounds(Between(1, 10**6, what="an integer")))
    """Spills that share one disturbance episode (the paper rotated its seed every 1000)."""
    curve_every: int = field(default=27520, metadata=bounds(Between(1, 10**9, what="an integer")))
    """Env-steps between learning-curve points (eval SDF on ``curve_episodes`` spills)."""
    curve_episodes: int = field(default=16, metadata=bounds(Between(1, 4096, what="an integer")))
    """Spills of the curve stream (disjoint from the held-out evaluation spills)."""
    actor_warmup: int = field(default=0, metadata=bounds(Between(0, 10**9, what="an integer")))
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
        if isinstance(self.sim, SimConfig) and isinstance(self.train, TrainConfig):
            self._check_batch_memory()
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

    def _check_batch_memory(self) -> None:
        """Each batch of spills the run simulates at once holds at most
        ``MAX_BATCH_SAMPLES`` integration sub-steps: training, BPTT and the curve per setting;
        the PID's tunings (gradient and Optuna) over every setting of ``eval.setting_seeds``
        at once; the held-out evaluation; the spills that size an export's words. Each key
        has its own bound, but their product with the spill's length would let a run
        allocate until the kernel ends it."""
        fits = MAX_BATCH_SAMPLES // (self.sim.n_steps * self.sim.substeps)
        train = self.train
        _require(train.spills <= fits, "train.spills", BATCH_FITS, train.spills)
        _require(train.bptt_spills <= fits, "train.bptt_spills", BATCH_FITS, train.bptt_spills)
        _require(
            train.curve_episodes <= fits, "train.curve_episodes", BATCH_FITS, train.curve_episodes
        )
        if isinstance(self.eval, EvalConfig):
            _require(self.eval.episodes <= fits, "eval.episodes", BATCH_FITS, self.eval.episodes)
            settings = len(self.eval.setting_seeds)
            if isinstance(self.pid, PidConfig):
                _require(
                    self.pid.tune_episodes * settings <= fits,
                    "pid.tune_episodes",
                    TUNING_BATCH_FITS,
                    self.pid.tune_episodes,
                )
            if isinstance(self.tune, TuneConfig):
                _require(
                    self.tune.pid_episodes * settings <= fits,
                    "tune.pid_episodes",
                    TUNING_BATCH_FITS,
                    self.tune.pid_episodes,
                )
        if isinstance(self.deploy, DeployConfig):
            _require(
                self.deploy.range_spills <= fits,
                "deploy.range_spills",
                BATCH_FITS,
                self.deploy.range_spills,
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
