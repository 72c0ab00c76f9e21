# TRPO (sb3-contrib): PPO's actor-critic, the policy step bounded by a KL trust region.
defaults:
  - trpo_schema   # the typed schema of this option (config/algo_schema.py)
  - _self_
name: trpo
learning_rate: 1.0e-3   # the critic's (the actor's step is set by target_kl)
gamma: 0.99
n_steps: 430
batch_size: 1720
gae_lambda: 0.95
target_kl: 0.01
n_critic_updates: 10
cg_max_steps: 15
cg_damping: 0.1
