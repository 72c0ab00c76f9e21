# @package _global_
# Table row "ema01": PID policy, -EMA alpha=0.1, PPO, state P,I,D,Act
defaults:
  - override /policy: pid
  - override /reward: ema
  - override /algo: ppo
  - override /state: pid_act

reward:
  alpha: 0.1

row: ema01             # the table row these runs belong to
