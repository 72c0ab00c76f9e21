"""``Mu2eSpill-v0``: regulate one Mu2e spill with the tune-ramp quadrupoles.

## Description
Third-integer resonant slow extraction from the Delivery Ring over a 43 ms spill, as
simulated by ``mu2e_ablate.sim`` (``sim.backend``: reduced model or tracking). Power-supply ripple at harmonics of
60 Hz and coloured tune noise modulate the extracted rate; the agent shifts the tune
every 0.1 ms to keep the spill rate at its nominal value.

## Action space
``Box(-1, 1, (1,), float32)``: the normalised quad-current command a_t, held for one
0.1 ms step, applied after ``sim.latency_steps`` steps, low-passed by the beam-pipe
screening, and scaled by ``sim.actuator_gain`` [unit tune]. Positive slows the spill.

## Observation space
``Box(-inf, inf, (n,), float32)``: the chosen state features, scaled as documented in
``mu2e_ablate.task.features`` (P, I, D, Act, CD, Over1 and the resonator taps of Res; default P, I, D, Act).

## Rewards
``reward="ema"``: -EMA_t with ``EMA_t = alpha |e_t| + (1 - alpha) EMA_{t-1}``;
``reward="sum"``: minus the running sum of |e_t|. ``e_t = x_t - 1`` (0 during fill-up).

## Episode end
Truncated after ``sim.n_steps`` = 430 steps (the spill is over); never terminated.

## Info
``info["spill_rate"]``: x_t, the observed normalised spill rate of the step just taken;
``info["delivered_rate"]``: the same without monitor noise.

## Arguments
``setting_seed`` (ripple spectrum), ``preset`` (``conf/sim/<preset>.yaml``), ``state``
(a ``conf/state`` name or a list of features), ``reward`` (``ema`` or ``sum``), ``alpha``
(``ema`` only; default 0.5),
``sim_overrides`` (dict of ``SimConfig`` fields), ``purpose`` (episode stream).

## Seeding
``reset(seed=s)`` seeds ``self.np_random``, from which the episode index is drawn; or pass
``options={"episode": k}`` to run episode k of the stream. Same seed, same spill.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.presets import load_sim_config, resolve_state
from mu2e_ablate.config.schema import EmaReward, RewardConfig, StateConfig, SumReward
from mu2e_ablate.sim import Episode
from mu2e_ablate.sim.seeding import Purpose
from mu2e_ablate.task.spill_task import SpillTask


def _count(value: Any, name: str) -> int:
    """``value`` as an integer >= 0, refusing what int() would silently change (1.7, True, "3")."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 0:
        raise ConfigError(f"{name}={value!r} is invalid: accepted an integer >= 0")
    return int(value)


def reward_config(reward: str, alpha: float | None) -> RewardConfig:
    """The reward schema of the env's ``reward`` and ``alpha`` arguments: ``alpha`` belongs
    to ``ema`` only (None there means its default, 0.5), as on the command line."""
    if reward == "ema":
        return EmaReward() if alpha is None else EmaReward(alpha=float(alpha))
    if reward == "sum":
        if alpha is not None:
            raise ConfigError(
                f"alpha={alpha!r} is invalid with reward='sum': the -SUM reward has no alpha; "
                "accepted alpha=None (or reward='ema')"
            )
        return SumReward()
    raise ConfigError(f"reward={reward!r} is invalid: accepted one of: ema, sum")


class Mu2eSpillEnv(gym.Env):
    """One spill, one step per 0.1 ms control tick (see module docstring)."""

    metadata = {"render_modes": []}

    def __init__(
        self,
        setting_seed: int = 0,
        preset: str = "mu2e",
        state: str | list[str] = "pid_act",
        reward: str = "ema",
        alpha: float | None = None,
        sim_overrides: dict[str, Any] | None = None,
        purpose: Purpose | int = Purpose.TRAIN,
    ) -> None:
        super().__init__()
        self.setting_seed = _count(setting_seed, "setting_seed")
        if int(purpose) not in {p.value for p in Purpose}:
            raise ConfigError(
                f"purpose={purpose!r} is invalid: accepted one of {[p.name for p in Purpose]}"
            )
        self.purpose = Purpose(purpose)
        sim_cfg = load_sim_config(preset, **(sim_overrides or {}))
        state_cfg: StateConfig = resolve_state(state)
        self.task = SpillTask(sim_cfg, state_cfg, reward_config(reward, alpha))
        self.observation_space = spaces.Box(-np.inf, np.inf, (self.task.n_features,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.episode: Episode | None = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if options and "episode" in options:
            index = _count(options["episode"], "options['episode']")
        else:
            index = int(self.np_random.integers(0, 2**31 - 1))
        self.episode = Episode(self.setting_seed, self.purpose, index)
        obs = self.task.reset([self.episode])
        return obs[0].numpy().astype(np.float32), {"episode": index}

    def step(self, action):
        try:
            if action is None:
                raise TypeError
            values = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(
                f"action={action!r} is invalid: accepted a number or an array of shape (1,)"
            ) from None
        if values.size != 1:
            raise ValueError(
                f"action of shape {values.shape} is invalid: accepted a number or an array of shape (1,)"
            )
        command = torch.as_tensor(values.reshape(1))
        result = self.task.step(command)
        info = {
            "spill_rate": float(result.spill_rate[0]),
            "delivered_rate": float(result.delivered_rate[0]),
        }
        obs = result.observation[0].numpy().astype(np.float32)
        return obs, float(result.reward[0]), False, result.truncated, info
