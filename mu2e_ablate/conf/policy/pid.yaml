# Neuralized PID: the actor is one linear layer over the state features, a = K . f + b,
# initialised from the tuned PID gains (policy.init=zero starts from K = 0, b = 0).
defaults:
  - pid_schema   # the typed schema of this option (config/schema.py)
  - _self_
kind: pid
init: pid
critic_hidden: [64, 64]
log_std_init: -4.0
sde: true             # exploration noise on the gains (gSDE), redrawn every spill
sde_sample_freq: -1
