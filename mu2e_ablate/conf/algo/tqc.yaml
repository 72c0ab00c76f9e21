# TQC (sb3-contrib): SAC's actor and entropy tuning, truncated quantile critics.
defaults:
  - tqc_schema   # the typed schema of this option (config/algo_schema.py)
  - _self_
name: tqc
learning_rate: 1.0e-4
gamma: 0.9          # as SAC's: the critic of a 430-step spill learns far faster
batch_size: 256
buffer_size: 300000
learning_starts: 4300
tau: 0.005
train_freq: 1
gradient_steps: 4
target_entropy: -4.0
ent_coef: 0.001      # initial value of the auto-tuned entropy coefficient
top_quantiles_to_drop_per_net: 2
n_quantiles: 25
n_critics: 2
