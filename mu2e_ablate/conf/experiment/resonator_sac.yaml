# @package _global_
# Beyond the paper: the resonator actor trained by SAC (settings of the sac row)
defaults:
  - override /policy: pid
  - override /reward: ema
  - override /algo: sac
  - override /state: pid_act_res

reward:
  alpha: 0.5
train:
  timesteps: 88064     # as the sac row: an env-step of SAC costs several of PPO
  actor_warmup: 44032  # the critic learns alone for the first half

row: resonator_sac             # the table row these runs belong to
