# @package _global_
# Table row "sum": PID policy, -SUM, PPO, state P,I,D,Act
defaults:
  - override /policy: pid
  - override /reward: sum
  - override /algo: ppo
  - override /state: pid_act

row: sum             # the table row these runs belong to
