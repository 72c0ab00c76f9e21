"""Tiny training budgets shared by the tests that train agents (seconds per run)."""

TINY = [
    "train.timesteps=3440", "train.spills=8", "train.curve_every=1720", "train.curve_episodes=2",
    "train.progress_bar=false", "eval.episodes=4", "algo.n_steps=430", "algo.batch_size=430",
    "algo.n_epochs=2", "algo.learning_starts=860", "algo.buffer_size=10000", "algo.gradient_steps=1",
    "pid.tune_iterations=3", "pid.tune_episodes=1",
]
