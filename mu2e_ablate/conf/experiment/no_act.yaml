# @package _global_
# Table row "no_act": PID policy, -EMA alpha=0.5, PPO, state P,I,D
defaults:
  - override /policy: pid
  - override /reward: ema
  - override /algo: ppo
  - override /state: pid

reward:
  alpha: 0.5

row: no_act             # the table row these runs belong to
