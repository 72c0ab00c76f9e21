# @package _global_
# Beyond the paper: the resonator actor trained by TRPO (sb3-contrib): PPO's actor-critic
# and reward (-EMA alpha=0.5), the policy step bounded by a KL trust region
defaults:
  - override /policy: pid
  - override /reward: ema
  - override /algo: trpo
  - override /state: pid_act_res

reward:
  alpha: 0.5
policy:
  sde_sample_freq: 1   # as the resonator PPO row: gSDE noise redrawn every step

row: trpo_resonator             # the label kept in the run's saved config
