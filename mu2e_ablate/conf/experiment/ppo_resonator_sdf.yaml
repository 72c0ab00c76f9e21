# @package _global_
# Beyond the paper: the resonator PPO row with the whole-spill SDF reward (0 until the
# spill's last step, then its SDF) instead of -EMA
defaults:
  - override /policy: pid
  - override /reward: sdf
  - override /algo: ppo
  - override /state: pid_act_res

policy:
  sde_sample_freq: 1   # as the resonator PPO row: gSDE noise redrawn every step

row: ppo_resonator_sdf             # the label kept in the run's saved config
