"""The settings of the commands beside a run: Optuna (``tune``), the tracking validation
(``validate``), the robustness scoring (``robustness``) and the fixed-point builds
(``deploy``). None is part of a run's identity (``experiment.records.identity_payload``
drops them); ``config.schema.RunConfig`` holds one of each, and re-exports every name here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from mu2e_ablate.config.bounds import (
    SEED,
    SEED_LIST,
    Between,
    Distinct,
    ListFrom,
    ListOf,
    OneOf,
    Satisfies,
    _require,
    bounds,
    check_bounds,
)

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
    n_trials: int = field(default=50, metadata=bounds(Between(1, 10**6, what="an integer")))
    """Trials this invocation adds to the study."""
    total_trials: int = field(default=0, metadata=bounds(Between(0, 10**6, what="an integer")))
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
    reports: int = field(default=4, metadata=bounds(Between(1, 10**4, what="an integer")))
    """Agent target: intermediate evaluations per trial (pruning points)."""
    pid_episodes: int = field(default=8, metadata=bounds(Between(1, 4096, what="an integer")))
    """PID target: tuning spills per setting seed scored by each trial."""
    heartbeat_s: int = field(
        default=10, metadata=bounds(Between(1, 86400, what="an integer", note="[s]"))
    )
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
    episodes: int = field(default=3, metadata=bounds(Between(1, 4096, what="an integer")))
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
            Satisfies(
                lambda n: 1 <= n <= 1024 or n == -1, "an integer in [1, 1024], or -1 (one per core)"
            )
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
    input_frac_bits: int = field(metadata=bounds(Between(0, 128, what="an integer")))
    """Fraction bits of the monitor's sample x (data_bits - input_frac_bits integer bits)."""
    output_frac_bits: int = field(metadata=bounds(Between(0, 128, what="an integer")))
    """Fraction bits of the command word."""
    rounding: str = field(metadata=bounds(OneOf("half_up", "truncate")))
    """Rounding of every right shift: half_up, or truncate (toward -inf)."""
    realisation: str = field(metadata=bounds(OneOf("direct", "coupled")))
    """Resonator realisation: direct (r_t, r_{t-1}) or coupled (the normal form)."""
    headroom_bits: int = field(metadata=bounds(Between(0, 8, what="an integer")))
    """Integer bits of a state word over its measured peak (each doubles its range)."""
    range_spills: int = field(metadata=bounds(Between(1, 4096, what="an integer")))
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
            Satisfies(
                lambda n: 1 <= n <= 1024 or n == -1, "an integer in [1, 1024], or -1 (one per core)"
            )
        ),
    )
    """``quantize``: parallel scoring processes (-1: one per core), one torch thread each."""
    hls_check: bool = True
    """``export``: run each MLP actor through hls4ml's C simulation (a g++ build, 3.5-16 s a
    network) and refuse it above 1 % of its largest action; false: ONNX and onnxruntime's
    check alone, the bundle saying the hls check was not asked for."""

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
