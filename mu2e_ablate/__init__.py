"""mu2e-ablate: differentiable Mu2e spill simulator, spill regulators, ablation studies.

Importing the package registers the gymnasium environment ``Mu2eSpill-v0``.
"""

from importlib.metadata import PackageNotFoundError, version

import gymnasium as gym

try:
    __version__ = version("mu2e-ablate")
except PackageNotFoundError:  # running from a checkout without installation
    __version__ = "0.0.0+unknown"

if "Mu2eSpill-v0" not in gym.registry:
    # No max_episode_steps: the env truncates itself after sim.n_steps, whatever that is.
    gym.register(id="Mu2eSpill-v0", entry_point="mu2e_ablate.envs.spill_env:Mu2eSpillEnv")
