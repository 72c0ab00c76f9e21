# Neuralized PID: the actor is one linear layer over the state features, a = K . f + b,
# initialised from the tuned PID gains (policy.init=zero starts from K = 0, b = 0).
kind: pid
init: pid
actor_hidden: []
critic_hidden: [64, 64]
log_std_init: -4.0
sde: true             # exploration noise on the gains (gSDE), redrawn every spill
sde_sample_freq: -1
