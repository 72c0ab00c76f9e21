# PPO (stable-baselines3). One rollout = one spill of each of the train.spills envs.
defaults:
  - ppo_schema   # the typed schema of this option (config/algo_schema.py)
  - _self_
name: ppo
learning_rate: 1.0e-4
gamma: 0.99
n_steps: 430
batch_size: 1720
n_epochs: 10
gae_lambda: 0.95
clip_range: 0.2
ent_coef: 0.0
