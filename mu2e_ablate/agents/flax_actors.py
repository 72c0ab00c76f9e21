"""Actors for SBX (JAX, Flax): the neuralized PID and the MLP, as ``agents.policies`` builds
them in torch for stable-baselines3.

The actor's mean is ``Dense(hidden...)`` then one linear layer, ``mean``; with no hidden
layer (``policy=pid``) it is the neuralized PID, ``a = K . f + b``, whose kernel starts at
the tuned PID's weights (``agents.algorithms.initial_weights``: ``controllers.pid_weights``,
resonator taps 0) or zero, and b = 0: the untrained SBX agent is the tuned PID, as the torch
one is. The MLP's layers start as SB3 starts them for PPO (orthogonal, gain sqrt 2, the mean
0.01, biases 0: ``ortho_init``); SAC's MLP keeps Flax's default (SB3's is torch's uniform).

Exploration, as SB3 does it:
- ``use_sde`` (gSDE): noise = latent . W, W drawn per env from N(0, std^2) with one std per
  (latent feature, action) (``log_std``: ``latent_dim x action_dim``), redrawn when the
  policy's noise key is (``reset_noise``: once per rollout, or every ``sde_sample_freq``
  steps); for the neuralized PID the latent is the features, so this is noise on the gains.
  Its log-probability is that of the per-step marginal, Normal(mean, sqrt(latent^2 . std^2 +
  1e-6)), as SB3's ``StateDependentNoiseDistribution``; PPO's latent enters it detached,
  SAC's not (SB3's ``learn_features``);
- else PPO's state-independent ``log_std`` per action, SAC's ``log_std`` layer over the
  latent (the neuralized PID's at weight 0, bias ``log_std_init``, as ``NeuralizedPid``
  sets it), clipped to [-20, 2].
SAC's actions are tanh-squashed, its mean clipped to [-2, 2] with gSDE (SB3's Hardtanh).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from mu2e_ablate.util.process import configure_jax

configure_jax()  # one CPU thread: before jax is imported

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import tensorflow_probability.substrates.jax as tfp  # noqa: E402
from sbx.common.distributions import TanhTransformedDistribution  # noqa: E402
from sbx.common.policies import BaseJaxPolicy  # noqa: E402
from sbx.ppo.policies import PPOPolicy  # noqa: E402
from sbx.sac.policies import SACPolicy  # noqa: E402

tfd = tfp.distributions

GSDE_EPSILON = 1e-6
"""Added to the gSDE variance before its square root, as SB3's ``StateDependentNoiseDistribution``."""
LOG_STD_RANGE = (-20.0, 2.0)
"""SAC's clip of its state-dependent log std (SB3's LOG_STD_MIN, LOG_STD_MAX) [ln command]."""


def _constant_kernel(weights: Sequence[float]) -> Callable[..., jax.Array]:
    """A Dense kernel initialiser of the neuralized PID's weights, shape (features, 1)."""
    values = np.asarray(weights, dtype=np.float32).reshape(-1, 1)

    def init(key: jax.Array, shape: Sequence[int], dtype: Any = jnp.float32) -> jax.Array:
        if tuple(shape) != values.shape:
            raise ValueError(f"initial weights of shape {values.shape} for a kernel of {shape}")
        return jnp.asarray(values, dtype)

    return init


class Actor(nn.Module):
    """The actor: hidden layers (none for the neuralized PID), the ``mean`` layer, the noise."""

    action_dim: int
    net_arch: Sequence[int]
    n_features: int
    """Width of the observation (the scaled features)."""
    log_std_init: float = 0.0
    activation_fn: Callable[[jax.Array], jax.Array] = nn.tanh
    mean_weights: tuple[float, ...] | None = None
    """The mean layer's starting kernel (the neuralized PID: the tuned PID's or zero); None:
    initialised as the MLP's (``ortho_init``)."""
    use_sde: bool = False
    squash: bool = False
    """SAC: tanh-squashed actions."""
    learn_features: bool = False
    """gSDE: the latent's gradient flows through the noise's scale (SAC), or not (PPO)."""
    ortho_init: bool = False
    clip_mean: float = 2.0
    features_extractor: Any = None  # SBX's PPOPolicy passes it: no CNN here
    features_dim: int = 0

    def get_std(self) -> jax.Array:
        """What SB3's log line reads of a gSDE actor (SBX's actors give 0 as well)."""
        return jnp.array(0.0)

    @property
    def latent_dim(self) -> int:
        return int(self.net_arch[-1]) if self.net_arch else self.n_features

    def setup(self) -> None:
        # Flax's default (lecun normal) unless orthogonal as SB3's on-policy MLP
        hidden_init = (
            nn.initializers.orthogonal(np.sqrt(2))
            if self.ortho_init
            else nn.initializers.lecun_normal()
        )
        self.hidden = [nn.Dense(n, kernel_init=hidden_init) for n in self.net_arch]
        if self.mean_weights is not None:
            kernel = _constant_kernel(self.mean_weights)
        elif self.ortho_init:
            kernel = nn.initializers.orthogonal(0.01)
        else:
            kernel = nn.initializers.lecun_normal()
        self.mean = nn.Dense(self.action_dim, kernel_init=kernel, bias_init=nn.initializers.zeros)
        if self.use_sde:
            self.log_std = self.param(
                "log_std",
                nn.initializers.constant(self.log_std_init),
                (self.latent_dim, self.action_dim),
            )
        elif self.squash and self.mean_weights is not None:
            # the neuralized PID's noise starts independent of the state (NeuralizedPid)
            self.log_std_layer = nn.Dense(
                self.action_dim,
                kernel_init=nn.initializers.zeros,
                bias_init=nn.initializers.constant(self.log_std_init),
            )
        elif self.squash:
            self.log_std_layer = nn.Dense(self.action_dim)
        else:
            self.log_std = self.param(
                "log_std", nn.initializers.constant(self.log_std_init), (self.action_dim,)
            )

    def latent(self, x: jax.Array) -> jax.Array:
        """The last hidden layer's output (the features themselves for the neuralized PID)."""
        x = x.reshape((x.shape[0], -1))
        for layer in self.hidden:
            x = self.activation_fn(layer(x))
        return x

    def _mean(self, latent: jax.Array) -> jax.Array:
        mean = self.mean(latent)
        if self.squash and self.use_sde:
            mean = jnp.clip(mean, -self.clip_mean, self.clip_mean)
        return mean

    def _sde_latent(self, latent: jax.Array) -> jax.Array:
        return latent if self.learn_features else jax.lax.stop_gradient(latent)

    def __call__(self, x: jax.Array) -> tfd.Distribution:  # type: ignore[name-defined]
        """The action distribution (per step: gSDE's marginal)."""
        latent = self.latent(x)
        mean = self._mean(latent)
        if self.use_sde:
            variance = self._sde_latent(latent) ** 2 @ jnp.exp(self.log_std) ** 2
            scale = jnp.sqrt(variance + GSDE_EPSILON)
        elif self.squash:
            scale = jnp.exp(jnp.clip(self.log_std_layer(latent), *LOG_STD_RANGE))
        else:
            scale = jnp.broadcast_to(jnp.exp(self.log_std), mean.shape)
        dist = tfd.MultivariateNormalDiag(loc=mean, scale_diag=scale)
        return TanhTransformedDistribution(dist) if self.squash else dist

    def explore(self, x: jax.Array, eps: jax.Array) -> jax.Array:
        """gSDE's action of each env: mean + latent . (std * eps), ``eps`` (envs, latent,
        actions) standard normal, the same while the policy's noise key is."""
        latent = self.latent(x)
        noise = jnp.einsum("bi,bia->ba", jax.lax.stop_gradient(latent), jnp.exp(self.log_std) * eps)
        action = self._mean(latent) + noise
        return jnp.tanh(action) if self.squash else action


@jax.jit
def _explore(actor_state: Any, observations: jax.Array, key: jax.Array) -> jax.Array:
    params = actor_state.params
    log_std = params["params"]["log_std"]
    eps = jax.random.normal(key, (observations.shape[0], *log_std.shape))
    return actor_state.apply_fn(params, observations, eps, method="explore")


@jax.jit
def _explore_all(
    actor_state: Any, vf_state: Any, observations: jax.Array, key: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    actions = _explore(actor_state, observations, key)
    log_probs = actor_state.apply_fn(actor_state.params, observations).log_prob(actions)
    values = vf_state.apply_fn(vf_state.params, observations).flatten()
    return actions, log_probs, values


class MeanAction:
    """What the project reads of an SBX policy: its deterministic action and, for the
    neuralized PID without squashing, its linear layer (the compiled loop's weights)."""

    actor_state: Any
    actor: Any  # an ``Actor``

    def numpy_mean_action(self, observations: np.ndarray) -> np.ndarray:
        """The deterministic action on ``observations`` (B, n) [command], shape (B, 1)."""
        return np.asarray(BaseJaxPolicy.select_action(self.actor_state, observations))

    def linear_parameters(self) -> tuple[np.ndarray, float] | None:
        """(K, b) of a = K . f + b, when that is the deterministic action, else None."""
        if self.actor.net_arch or self.actor.squash:
            return None
        mean = self.actor_state.params["params"]["mean"]
        kernel = np.asarray(mean["kernel"], dtype=np.float64)
        return kernel.reshape(-1), float(np.asarray(mean["bias"]).reshape(()))

    def snapshot(self) -> dict[str, Any]:
        """The policy's train states (immutable pytrees): what keep-best keeps."""
        return {k: getattr(self, k) for k in vars(self) if k.endswith("_state")}

    def restore(self, snapshot: dict[str, Any]) -> None:
        for key, value in snapshot.items():
            setattr(self, key, value)


class PidPpoPolicy(MeanAction, PPOPolicy):
    """SBX's PPO policy with the project's actor (``Actor``) and SB3's gSDE."""

    def __init__(
        self,
        *args: Any,
        n_features: int = 0,
        mean_weights: Sequence[float] | None = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.n_features = n_features
        self.mean_weights = None if mean_weights is None else tuple(float(w) for w in mean_weights)

    def build(self, key: jax.Array, lr_schedule: Any, max_grad_norm: float) -> jax.Array:
        self.actor_class = _actor_factory(
            n_features=self.n_features,
            mean_weights=self.mean_weights,
            use_sde=self.use_sde,
            squash=False,
            learn_features=False,
        )
        return super().build(key, lr_schedule, max_grad_norm)

    def predict_all(self, observation: np.ndarray, key: jax.Array) -> Any:
        if self.use_sde:
            return _explore_all(self.actor_state, self.vf_state, observation, key)
        return super().predict_all(observation, key)

    def _predict(self, observation: np.ndarray, deterministic: bool = False) -> np.ndarray:  # type: ignore[override]
        if self.use_sde and not deterministic:
            return _explore(self.actor_state, observation, self.noise_key)
        return super()._predict(observation, deterministic)


class PidSacPolicy(MeanAction, SACPolicy):
    """SBX's SAC policy with the project's actor (``Actor``, squashed) and SB3's gSDE."""

    def __init__(
        self,
        *args: Any,
        n_features: int = 0,
        mean_weights: Sequence[float] | None = None,
        ortho_init: bool = False,
        **kwargs: Any,
    ) -> None:
        super().__init__(*args, **kwargs)
        self.n_features = n_features
        self.mean_weights = None if mean_weights is None else tuple(float(w) for w in mean_weights)
        self.log_std_init = kwargs.get("log_std_init", -3.0)
        self.ortho_init = ortho_init

    def build(self, key: jax.Array, lr_schedule: Any, qf_learning_rate: float) -> jax.Array:
        self.actor_class = _actor_factory(
            n_features=self.n_features,
            mean_weights=self.mean_weights,
            use_sde=self.use_sde,
            squash=True,
            learn_features=True,
            log_std_init=self.log_std_init,
            ortho_init=self.ortho_init,
        )
        return super().build(key, lr_schedule, qf_learning_rate)

    def _predict(self, observation: np.ndarray, deterministic: bool = False) -> np.ndarray:  # type: ignore[override]
        if self.use_sde and not deterministic:
            return _explore(self.actor_state, observation, self.noise_key)
        return super()._predict(observation, deterministic)


class _ActorFactory:
    """``Actor`` with the project's fields bound; SBX's policies call it with their own
    (``action_dim``, ``net_arch``, ...). A class, not a closure, so the pickled policy
    (SBX saves the whole policy object) loads again."""

    def __init__(self, **fields: Any) -> None:
        self.fields = fields

    def __call__(self, **kwargs: Any) -> Actor:
        return Actor(**{**kwargs, **self.fields})


def _actor_factory(**fields: Any) -> Any:
    return _ActorFactory(**fields)
