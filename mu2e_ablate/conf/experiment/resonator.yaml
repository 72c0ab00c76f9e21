# @package _global_
# Beyond the paper: the neuralized PID over P, I, D, Act and resonators at the mains
# harmonics, -EMA alpha=0.5, PPO, PID init (resonator weights 0)
defaults:
  - override /policy: pid
  - override /reward: ema
  - override /algo: ppo
  - override /state: pid_act_res

reward:
  alpha: 0.5
policy:
  # gSDE noise redrawn every step, not once per spill (docs/experiments.md: why)
  sde_sample_freq: 1

row: resonator             # the table row these runs belong to
