# Back-propagation through time: Adam on the actor, maximising the mean SDF of training
# spills through the differentiable simulator (each actor structure's ceiling). Its budget
# is train.bptt_steps x train.bptt_spills (a key of every run, so a sweep sets it for the
# bptt rows and the RL rows' ceilings alike).
defaults:
  - bptt_schema   # the typed schema of this option (config/algo_schema.py)
  - _self_
name: bptt
learning_rate: 1.0e-2   # Adam on the neuralized PID: linear warm-up, then halved on each plateau
mlp_learning_rate: 1.0e-3   # the same for the MLP actor (docs/experiments.md)
grad_clip: 1.0          # largest gradient norm of a step
warmup: 15              # steps of linear warm-up (docs/experiments.md: why 15)
curve_every: 5          # steps between curve points; the best on the curve spills is kept
patience: 4             # curve points without a gain of min_improvement before the lr halves
min_improvement: 2.0e-4 # [SDF]
lr_reductions: 2        # halvings; the plateau after the last one stops (train.bptt_steps is the most)
