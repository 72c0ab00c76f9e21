# @package _global_
# Beyond the paper: ARS on the resonator actor from zero weights (no PID prior), scored by each spill's SDF
defaults:
  - override /policy: pid
  - override /reward: sdf
  - override /algo: ars
  - override /state: pid_act_res

policy:
  init: zero
  sde: false       # ARS explores by perturbing the weights, not the actions

row: ars_resonator_zero             # the label kept in the run's saved config
