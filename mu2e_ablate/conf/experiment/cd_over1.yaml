# @package _global_
# Table row "cd_over1": PID policy, -EMA alpha=0.5, PPO, state CD,Over-1,P,Act
defaults:
  - override /policy: pid
  - override /reward: ema
  - override /algo: ppo
  - override /state: cd_over1

reward:
  alpha: 0.5

row: cd_over1             # the table row these runs belong to
