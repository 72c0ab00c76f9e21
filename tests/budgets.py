"""Tiny training budgets shared by the tests that train agents (seconds per run).

``TINY`` holds only keys every algorithm reads (a sweep applies it to PPO, SAC and BPTT
rows alike, and each option's schema refuses keys it does not read); BPTT's budget,
``train.bptt_*``, is among them, so the bptt rows and every RL run's ceiling are tiny too.
``TINY_SAC`` adds SAC's own.
"""

TINY = [
    "train.timesteps=3440",
    "train.spills=8",
    "train.curve_every=1720",
    "train.curve_episodes=2",
    "train.progress_bar=false",
    "eval.episodes=4",
    "pid.tune_iterations=3",
    "pid.tune_episodes=1",
    "pid.pidr_iterations=3",
    "train.bptt_steps=2",
    "train.bptt_spills=4",
]
TINY_PPO = [*TINY, "algo.batch_size=430", "algo.n_epochs=2"]
TINY_SAC = [
    *TINY,
    "algo.batch_size=430",
    "algo.learning_starts=860",
    "algo.buffer_size=10000",
    "algo.gradient_steps=1",
]
