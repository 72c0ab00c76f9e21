# MLP actor (64x64; tanh units with PPO, ReLU with SAC, as SB3 builds them) over the same state features; critic 64x64.
defaults:
  - nn_schema   # the typed schema of this option (config/schema.py)
  - _self_
kind: nn
actor_hidden: [64, 64]
critic_hidden: [64, 64]
log_std_init: -4.0
sde: true             # exploration noise on the gains (gSDE), redrawn every spill
sde_sample_freq: -1
