"""Gymnasium and stable-baselines3 environments of the spill-regulation task."""

from mu2e_ablate.envs.spill_env import Mu2eSpillEnv
from mu2e_ablate.envs.vec_env import Mu2eSpillVecEnv
from mu2e_ablate.task.spill_task import NonFiniteError, SpillTask

__all__ = ["Mu2eSpillEnv", "Mu2eSpillVecEnv", "NonFiniteError", "SpillTask"]
