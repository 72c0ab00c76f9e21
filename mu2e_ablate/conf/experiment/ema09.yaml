# @package _global_
# Table row "ema09": PID policy, -EMA alpha=0.9, PPO, state P,I,D,Act
defaults:
  - override /policy: pid
  - override /reward: ema
  - override /algo: ppo
  - override /state: pid_act

reward:
  alpha: 0.9

row: ema09             # the table row these runs belong to
