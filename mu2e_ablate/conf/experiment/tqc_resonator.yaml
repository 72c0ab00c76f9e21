# @package _global_
# Beyond the paper: the resonator actor trained by TQC (the settings of resonator_sac)
defaults:
  - override /policy: pid
  - override /reward: ema
  - override /algo: tqc
  - override /state: pid_act_res

reward:
  alpha: 0.5
train:
  timesteps: 88064     # as resonator_sac: an env-step of TQC costs several of PPO
  actor_warmup: 44032  # the critic learns alone for the first half

row: tqc_resonator             # the table row these runs belong to
