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
  # gSDE noise redrawn every step, not once per spill: one draw held on 14 gains for a whole
  # spill biases PPO's per-step likelihood ratio, and the curve fell from the PID start on
  # every seed even at lr 1e-5 (seeds 0/4/8 at the default budget: -14.2/-18.9/-11.4 % vs
  # PID per spill, +4.2/+2.0/+2.7 % per step). The headline's 4 gains do not need it: per
  # step there gave -5.0/+0.3/-1.9 % against -0.5/+0.1/-1.0 % per spill.
  sde_sample_freq: 1

row: resonator             # the table row these runs belong to
