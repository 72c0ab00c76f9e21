# SAC (stable-baselines3), entropy coefficient tuned automatically.
defaults:
  - sac_schema   # the typed schema of this option (config/algo_schema.py)
  - _self_
name: sac
learning_rate: 1.0e-4
gamma: 0.9          # shorter horizon: the critic of a 430-step spill learns far faster (docs/experiments.md)
batch_size: 256
buffer_size: 300000
learning_starts: 4300
tau: 0.005
train_freq: 1
gradient_steps: 4
target_entropy: -4.0
ent_coef: 0.001      # initial value of the auto-tuned entropy coefficient
