# @package _global_
# Table row "sac": PID policy, -EMA alpha=0.5, SAC, state P,I,D,Act
defaults:
  - override /policy: pid
  - override /reward: ema
  - override /algo: sac
  - override /state: pid_act

reward:
  alpha: 0.5
train:
  timesteps: 88064     # an env-step of SAC costs several of PPO (4 gradient steps per 64 transitions)
  actor_warmup: 44032  # the critic learns alone for the first half: an untrained critic wrecks the PID init

row: sac             # the table row these runs belong to
