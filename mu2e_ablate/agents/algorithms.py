"""The algorithm registry: everything the project knows of each ``algo`` option, in one place.

An entry holds the option's schema (``config.algo_schema``), its library class, how its model
is built for each actor (neuralized PID, MLP) and initialised from the tuned PID, which
parameters are its actor's, its Optuna search space, its training env's layout, and how a
saved model loads. Everything else asks the registry (``algorithm(name)``); adding an
algorithm is an entry here, its schema (``@algo_option`` in ``config.algo_schema``, whose
name the entry takes) and ``conf/algo/<name>.yaml``. An SB3-style library needs no code of its own:
``sb3_builder`` passes the schema's fields (named as the library's arguments) to it, and
puts the neuralized PID (``agents.policies.neuralized_pid``) on its policy class.

The actors:
- PPO and TRPO (on-policy, ``ActorCriticPolicy``): ``NeuralizedPidPolicy`` (one linear
  layer over the scaled features) or SB3's MLP, a critic beside it;
- SAC and TQC: the neuralized PID over their policy class (the linear layer under the
  actor's tanh) or SB3's MLP, beside their Q-function critics;
- ARS (no critic): sb3-contrib's linear policy with bias, clipped to [-1, 1] as the env
  does (exactly the neuralized PID's deterministic action), or its MLP (tanh output);
- BPTT: the actor a PPO run would have, kept in a PPO model that never learns
  (``agents.bptt``), so its model saves and loads as PPO's.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import torch
from sb3_contrib import TQC, TRPO
from sb3_contrib.tqc.policies import TQCPolicy
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.policies import ActorCriticPolicy, BasePolicy
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.sac.policies import SACPolicy

from mu2e_ablate.agents.ars import BatchedArs
from mu2e_ablate.agents.model_file import check_model_file, foreign_model
from mu2e_ablate.agents.policies import linear_actor, neuralized_pid, set_linear
from mu2e_ablate.config.algo_schema import DEFAULT_BACKEND
from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.schema import (
    ALGO_OPTIONS,
    ArsConfig,
    BpttConfig,
    MlpPolicy,
    PidPolicy,
    PpoConfig,
    RunConfig,
    SacConfig,
    TqcConfig,
    TrpoConfig,
)
from mu2e_ablate.controllers.pid import PidGains
from mu2e_ablate.controllers.pid_weights import pid_feature_weights
from mu2e_ablate.task.features import resonator_bank

if TYPE_CHECKING:  # the search spaces' signatures only: the studies that sample import optuna
    import optuna

Builder = Callable[[RunConfig, VecEnv, PidGains | None, str | None], BaseAlgorithm]

SBX_EXTRA = "pip install -e '.[sbx]' (make install installs it)"
"""How to install the ``sbx`` extra (jax, flax, sbx-rl) that ``algo.backend=sbx`` needs."""


@lru_cache(maxsize=1)
def sbx_installed() -> bool:
    """Whether jax, flax and sbx-rl are importable (the ``sbx`` extra), without importing them."""
    try:
        return all(importlib.util.find_spec(name) is not None for name in ("jax", "flax", "sbx"))
    except (ImportError, ValueError):  # a module set to None in sys.modules: not importable
        return False


@dataclass(frozen=True)
class Implementation:
    """One library's implementation of an algorithm: the ``algo.backend`` it is."""

    library: type[BaseAlgorithm]
    """The class whose ``load`` reads its saved model."""
    build: Builder | None
    """Model of a run on its training env; None for BPTT (``agents.bptt`` trains it)."""
    versions: Callable[[], dict[str, str]] = dict
    """Versions of its libraries that a record names beyond ``util.provenance.versions``
    (SBX's: jax, flax, sbx-rl)."""


@dataclass(frozen=True)
class Algorithm:
    """One entry of the registry, named by its schema's ``name`` (``config.algo_schema.algo_option``)."""

    schema: type
    library: type[BaseAlgorithm]
    """The class whose ``load`` reads the option's saved model."""
    build: Builder | None
    """Model of a run on its training env; None for BPTT (``agents.bptt`` trains it)."""
    actor_parameters: Callable[[Any], list[torch.nn.Parameter]]
    """The parameters of the actor alone (its mean and its noise, no critic) of a model's
    policy: what ``train.actor_warmup`` freezes."""
    search_space: Callable[[optuna.Trial, RunConfig], list[str]] | None
    """The Optuna search of ``target=agent``, as config overrides; None: not searchable."""
    env_layout: Callable[[RunConfig], tuple[int, int]] | None = None
    """(spills, episode reuse) of the training env; None: ``train.spills``, ``train.episode_reuse``."""
    reads_reward: bool = True
    """Whether the algorithm reads ``reward`` (BPTT ascends the SDF itself)."""
    policy_keys: tuple[str, ...] | None = None
    """The ``policy`` keys it reads (None: all); a run's id hashes only these."""
    train_keys: tuple[str, ...] | None = None
    """The ``train`` keys it reads (None: all but ``progress_bar``); likewise."""
    sbx: Callable[[], Implementation] | None = None
    """Its SBX (JAX) implementation, ``algo.backend=sbx``, imported only when asked (the
    ``sbx`` extra is optional); None: the library above only (``sb3``)."""

    @property
    def name(self) -> str:
        """The option ``algo=`` takes: the schema's discriminator."""
        return next(str(f.default) for f in fields(self.schema) if f.name == "name")

    def implementation(self, backend: str = DEFAULT_BACKEND) -> Implementation:
        """The implementation ``algo.backend=<backend>`` names.

        Raises:
            ConfigError: the algorithm has none of that backend, or it needs the ``sbx``
                extra and that is not installed (one line saying how to install it).
        """
        if backend == DEFAULT_BACKEND:
            return Implementation(self.library, self.build)
        if backend != "sbx" or self.sbx is None:
            having = [name for name, entry in REGISTRY.items() if entry.sbx is not None]
            raise ConfigError(
                f"algo.backend={backend!r} is invalid with algo={self.name}: accepted "
                f"{DEFAULT_BACKEND} (sbx with algo={', '.join(having)})"
            )
        if not sbx_installed():
            raise ConfigError(
                f"algo.backend=sbx needs the sbx extra (jax, flax, sbx-rl), which is not "
                f"installed: accepted after {SBX_EXTRA}"
            )
        return self.sbx()

    def load(self, path: Path, backend: str = DEFAULT_BACKEND) -> BaseAlgorithm:
        """The saved model at ``path`` of the ``backend`` that trained it (a ``model.zip``:
        pickles, load only what you trust)."""
        return self.implementation(backend).library.load(path, device="cpu")


def initial_weights(run: RunConfig, gains: PidGains | None) -> list[float] | None:
    """The neuralized PID's starting weights: the tuned PID's (``policy.init=pid``,
    resonator taps 0), or None (zero)."""
    if not isinstance(run.policy, PidPolicy) or run.policy.init != "pid":
        return None
    if gains is None:
        raise ValueError("policy.init=pid needs the tuned PID gains")
    return pid_feature_weights(gains, run.state.features, resonator_bank(run.state, run.sim))


def _policy_spec(
    run: RunConfig,
    gains: PidGains | None,
    pid_policy: type[BasePolicy],
    critic_key: str,
    mlp_kwargs: dict[str, Any],
) -> tuple[Any, dict[str, Any]]:
    """(policy, policy_kwargs): the neuralized PID (``pid_policy``, PID-initialised) or SB3's
    MLP actor, beside an MLP critic under ``net_arch[critic_key]`` (``vf`` or ``qf``)."""
    critic = list(run.policy.critic_hidden)
    if isinstance(run.policy, PidPolicy):
        kwargs = dict(
            net_arch={"pi": [], critic_key: critic},
            initial_weights=initial_weights(run, gains),
            log_std_init=run.policy.log_std_init,
        )
        return pid_policy, kwargs
    assert isinstance(run.policy, MlpPolicy)
    return "MlpPolicy", dict(
        net_arch={"pi": list(run.policy.actor_hidden), critic_key: critic},
        log_std_init=run.policy.log_std_init,
        **mlp_kwargs,
    )


ON_POLICY_MLP = {"activation_fn": torch.nn.Tanh}
"""The on-policy algorithms' MLP units: tanh, as SB3's on-policy default."""


def actor_critic_spec(run: RunConfig, gains: PidGains | None) -> tuple[Any, dict[str, Any]]:
    """(policy, policy_kwargs) of the on-policy actor-critic algorithms (PPO, TRPO, BPTT's
    container): tanh units in the MLP, as SB3's on-policy default."""
    return _policy_spec(run, gains, neuralized_pid(ActorCriticPolicy), "vf", ON_POLICY_MLP)


def _common(run: RunConfig, env: VecEnv, tensorboard_log: str | None) -> dict[str, Any]:
    """Arguments every SB3 gradient algorithm of the project takes."""
    return dict(
        env=env,
        learning_rate=run.algo.learning_rate,
        gamma=run.algo.gamma,
        seed=run.seed,
        device="cpu",
        verbose=0,
        tensorboard_log=tensorboard_log,
        use_sde=run.policy.sde,
        sde_sample_freq=run.policy.sde_sample_freq,
    )


def _optimizer(kwargs: dict[str, Any], adam_eps: float | None) -> dict[str, Any]:
    # Adam's multi-tensor step: on the CPU it runs the same per-tensor kernels from one call
    # instead of a dozen Python-level ops per parameter (the same values, bit for bit).
    # SB3's ActorCriticPolicy uses eps 1e-5 only when given no optimizer_kwargs: keep it.
    optimizer: dict[str, Any] = {"foreach": True}
    if adam_eps is not None:
        optimizer["eps"] = adam_eps
    return {**kwargs, "optimizer_kwargs": optimizer}


def sb3_builder(
    library: type[BaseAlgorithm],
    policy_base: type[BasePolicy],
    critic_key: str,
    *,
    mlp_kwargs: dict[str, Any] | None = None,
    adam_eps: float | None = None,
    policy_settings: tuple[str, ...] = (),
    auto_entropy: bool = False,
) -> Builder:
    """The builder of an SB3-style ``library``: the neuralized PID over ``policy_base`` or the
    MLP (``mlp_kwargs``), the critic under ``net_arch[critic_key]``, and every field of the
    option's schema but ``name`` passed to the library under its own name, those of
    ``policy_settings`` to its policy instead (TQC's ``n_quantiles``); with ``auto_entropy``
    ``ent_coef`` is the initial value of the tuned coefficient (``auto_<value>``). The
    neuralized PID's class is made here, when the registry is imported: a saved model's
    pickled policy class finds it (``agents.policies.__getattr__``)."""
    pid_policy = neuralized_pid(policy_base)

    def build(
        run: RunConfig, env: VecEnv, gains: PidGains | None, log: str | None
    ) -> BaseAlgorithm:
        policy, kwargs = _policy_spec(run, gains, pid_policy, critic_key, mlp_kwargs or {})
        settings = {
            k: v
            for k, v in asdict(run.algo).items()
            if k not in ("name", "learning_rate", "gamma", "backend")
        }
        kwargs.update({k: settings.pop(k) for k in policy_settings})
        if auto_entropy:
            settings["ent_coef"] = f"auto_{settings['ent_coef']}"
        return library(
            policy=policy,
            policy_kwargs=_optimizer(kwargs, adam_eps),
            **settings,
            **_common(run, env, log),
        )

    return build


def _build_ars(run: RunConfig, env: VecEnv, gains: PidGains | None, log: str | None) -> BatchedArs:
    a = run.algo
    assert isinstance(a, ArsConfig)
    weights = initial_weights(run, gains)
    kwargs: dict[str, Any]
    if isinstance(run.policy, PidPolicy):
        # a = clip(K . f + b): the neuralized PID's deterministic action (the env clips)
        policy, kwargs = "LinearPolicy", {"with_bias": True}
    else:
        assert isinstance(run.policy, MlpPolicy)
        policy = "MlpPolicy"
        kwargs = {"net_arch": list(run.policy.actor_hidden), "activation_fn": torch.nn.Tanh}
    model = BatchedArs(
        policy,
        env,
        n_delta=a.n_delta,
        n_top=a.n_top,
        learning_rate=a.learning_rate,
        delta_std=a.delta_std,
        # from zero (neuralized PID, init=zero) or the PID; the MLP from its own random init
        zero_policy=isinstance(run.policy, PidPolicy) and weights is None,
        n_eval_episodes=a.n_eval_episodes,
        policy_kwargs=kwargs,
        seed=run.seed,
        device="cpu",
        verbose=0,
        tensorboard_log=log,
    )
    if weights is not None:
        layer = linear_actor(model.policy)
        assert layer is not None
        set_linear(layer, weights, 0.0)
        # ARS updates its own flat copy of the weights: set it too, or the first update
        # starts from the copy taken at construction and the PID start is lost.
        flat = torch.nn.utils.parameters_to_vector(model.policy.parameters()).detach()
        cast(Any, model).weights = flat  # sb3-contrib annotates the attribute as None
    return model


def _ars_layout(run: RunConfig) -> tuple[int, int]:
    a = run.algo
    assert isinstance(a, ArsConfig)
    return 2 * a.n_delta * a.n_eval_episodes, 2 if a.common_spills else 1


def _actor_critic_actor_parameters(policy: Any) -> list[torch.nn.Parameter]:
    """The actor's parameters of an actor-critic policy: its mean (``action_net``, the actor's
    hidden layers) and its ``log_std``, not the critic's (BPTT's ``mean_parameters``: the mean only)."""
    params = list(policy.action_net.parameters()) + list(
        policy.mlp_extractor.policy_net.parameters()
    )
    return params + [policy.log_std]


def _ppo_space(trial: optuna.Trial, run: RunConfig) -> list[str]:
    lr = trial.suggest_float("learning_rate", 1e-5, 1e-3, log=True)
    n_steps = trial.suggest_categorical("n_steps", [215, 430, 860])
    minibatches = trial.suggest_categorical("minibatches", [4, 16, 64])
    ent = trial.suggest_float("ent_coef", 1e-8, 1e-2, log=True)
    batch = max(2, n_steps * run.train.spills // minibatches)
    return [
        f"algo.learning_rate={lr}",
        f"algo.n_steps={n_steps}",
        f"algo.batch_size={batch}",
        f"algo.ent_coef={ent}",
    ]


def _trpo_space(trial: optuna.Trial, run: RunConfig) -> list[str]:
    lr = trial.suggest_float("learning_rate", 1e-5, 1e-2, log=True)
    kl = trial.suggest_float("target_kl", 1e-4, 5e-2, log=True)
    n_steps = trial.suggest_categorical("n_steps", [215, 430, 860])
    return [f"algo.learning_rate={lr}", f"algo.target_kl={kl}", f"algo.n_steps={n_steps}"]


def _actor_module_parameters(policy: Any) -> list[torch.nn.Parameter]:
    """The actor's parameters of an off-policy policy (SAC's, TQC's): its ``actor`` module."""
    return list(policy.actor.parameters())


def _off_policy_space(trial: optuna.Trial, run: RunConfig) -> list[str]:
    lr = trial.suggest_float("learning_rate", 1e-5, 1e-3, log=True)
    batch = trial.suggest_categorical("batch_size", [64, 256, 1024])
    tau = trial.suggest_float("tau", 1e-3, 5e-2, log=True)
    return [f"algo.learning_rate={lr}", f"algo.batch_size={batch}", f"algo.tau={tau}"]


def _ars_space(trial: optuna.Trial, run: RunConfig) -> list[str]:
    std = trial.suggest_float("delta_std", 1e-4, 5e-2, log=True)
    step = trial.suggest_float("learning_rate", 1e-4, 5e-2, log=True)
    n_delta = trial.suggest_categorical("n_delta", [4, 8, 16])
    top = trial.suggest_categorical("top_share", [0.25, 0.5, 1.0])
    return [
        f"algo.delta_std={std}",
        f"algo.learning_rate={step}",
        f"algo.n_delta={n_delta}",
        f"algo.n_top={max(1, int(n_delta * top))}",
    ]


def _sbx(name: str) -> Callable[[], Implementation]:
    """The SBX implementation of algorithm ``name`` (``agents.sbx_backend``), imported when
    first asked: JAX is configured for one CPU thread before it is imported."""

    def implementation() -> Implementation:
        from mu2e_ablate.agents import sbx_backend

        made: Implementation = getattr(sbx_backend, name)()
        return made

    return implementation


ACTOR_KEYS = ("kind", "init", "actor_hidden")
"""The ``policy`` keys of the actor alone (no critic, no exploration noise)."""

REGISTRY: dict[str, Algorithm] = {
    entry.name: entry
    for entry in (
        Algorithm(
            PpoConfig,
            PPO,
            sb3_builder(PPO, ActorCriticPolicy, "vf", mlp_kwargs=ON_POLICY_MLP, adam_eps=1e-5),
            _actor_critic_actor_parameters,
            _ppo_space,
            sbx=_sbx("ppo"),
        ),
        Algorithm(
            TrpoConfig,
            TRPO,
            sb3_builder(TRPO, ActorCriticPolicy, "vf", mlp_kwargs=ON_POLICY_MLP, adam_eps=1e-5),
            _actor_critic_actor_parameters,
            _trpo_space,
        ),
        Algorithm(
            SacConfig,
            SAC,
            sb3_builder(SAC, SACPolicy, "qf", auto_entropy=True),
            _actor_module_parameters,
            _off_policy_space,
            sbx=_sbx("sac"),
        ),
        Algorithm(
            TqcConfig,
            TQC,
            sb3_builder(
                TQC,
                TQCPolicy,
                "qf",
                auto_entropy=True,
                policy_settings=("n_quantiles", "n_critics"),
            ),
            _actor_module_parameters,
            _off_policy_space,
        ),
        Algorithm(
            ArsConfig,
            BatchedArs,
            _build_ars,
            lambda p: list(p.parameters()),
            _ars_space,
            _ars_layout,
            # no critic, no action noise; its env is one spill per candidate
            policy_keys=ACTOR_KEYS,
            train_keys=("timesteps", "curve_every", "curve_episodes", "bptt_steps", "bptt_spills"),
        ),
        Algorithm(
            BpttConfig,
            PPO,
            None,
            _actor_critic_actor_parameters,
            None,
            # the actor alone, its budget and its curve spills
            reads_reward=False,
            policy_keys=ACTOR_KEYS,
            train_keys=("curve_episodes", "bptt_steps", "bptt_spills"),
        ),
    )
}
"""Every algorithm, by the name ``algo=`` takes."""


def algorithm(name: str) -> Algorithm:
    """The registry's entry of ``name``.

    Raises:
        ConfigError: no entry of that name (the message lists those that exist).
    """
    if name not in REGISTRY:
        why = (
            " (it has a schema, but no entry in agents.algorithms)" if name in ALGO_OPTIONS else ""
        )
        raise ConfigError(f"algo={name!r} is unknown{why}: accepted one of: {', '.join(REGISTRY)}")
    return REGISTRY[name]


def build_model(
    run: RunConfig, env: VecEnv, gains: PidGains | None, tensorboard_log: str | None = None
) -> BaseAlgorithm:
    """The model of the run's algorithm and actor on ``env``, seeded with ``run.seed``."""
    entry = algorithm(run.algo.name)
    build = entry.implementation(getattr(run.algo, "backend", DEFAULT_BACKEND)).build
    if build is None:
        raise ValueError(f"algo={entry.name} is not an SB3 model: train it with its own trainer")
    model = build(run, env, gains, tensorboard_log)
    if tensorboard_log is None:
        model.set_logger(silent_logger())
    return model


def silent_logger() -> Logger:
    """A logger that keeps its values in memory and writes nothing: SB3's own default
    (``configure_logger`` at ``learn``) makes an empty ``SB3-<time>`` directory in the system's
    temp dir for every model it trains, thousands of them over a table."""
    return Logger(folder=None, output_formats=[])


def load_agent(record: dict[str, Any], path: Path) -> BaseAlgorithm:
    """The trained model of a run record, from its ``model.zip`` at ``path``, through the
    implementation that trained it (the record's ``backend``; none named: ``sb3``).

    Raises:
        ConfigError: the record's algorithm or backend is not available here (the ``sbx``
            extra missing, say).
        ModelFileError: ``path`` is truncated, overwritten, or a zip the library cannot load
            as the record's algorithm (``agents.model_file``).
    """
    backend = str(record.get("backend", DEFAULT_BACKEND))
    # The library first, outside the model's try: an unknown algorithm or a backend whose
    # extra is missing is its own one line (ConfigError), not advice to delete a sound run.
    library = algorithm(str(record["algo"])).implementation(backend).library
    check_model_file(path)
    try:
        return library.load(path, device="cpu")
    except Exception as err:  # a whole zip the library cannot unpickle: one line, not its traceback
        raise foreign_model(path, str(record["algo"]), err) from err
