# @package _global_
# Table row "nn": NN policy, -EMA alpha=0.5, PPO, state P,I,D,Act
defaults:
  - override /policy: nn
  - override /reward: ema
  - override /algo: ppo
  - override /state: pid_act

reward:
  alpha: 0.5

row: nn             # the table row these runs belong to
