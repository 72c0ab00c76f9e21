# @package _global_
# Table row "headline": the paper's headline: PID policy, -EMA alpha=0.5, PPO, state P,I,D,Act
defaults:
  - override /policy: pid
  - override /reward: ema
  - override /algo: ppo
  - override /state: pid_act

reward:
  alpha: 0.5

row: headline             # the table row these runs belong to
