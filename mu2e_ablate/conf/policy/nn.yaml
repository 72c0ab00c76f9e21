# MLP actor (64x64, tanh) over the same state features; critic 64x64.
kind: nn
init: zero
actor_hidden: [64, 64]
critic_hidden: [64, 64]
log_std_init: -4.0
sde: true             # exploration noise on the gains (gSDE), redrawn every spill
sde_sample_freq: -1
