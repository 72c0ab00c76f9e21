# Back-propagation through time: Adam on the actor, maximising the mean SDF of training
# spills through the differentiable simulator (each actor structure's ceiling).
defaults:
  - bptt_schema   # the typed schema of this option (config/schema.py)
  - _self_
name: bptt
learning_rate: 5.0e-3   # Adam, cosine decay to 0
iterations: 20          # Adam steps (each costs the same at B = 32 or 128: per-step overhead dominates)
spills: 128             # fresh training spills per step
grad_clip: 1.0          # largest gradient norm of a step
curve_every: 4          # steps between curve points; the best on the curve spills is kept
