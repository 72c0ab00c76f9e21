# @package _global_
# Beyond the paper: ARS on the headline's actor (P, I, D, Act), PID init, scored by each spill's SDF
defaults:
  - override /policy: pid
  - override /reward: sdf
  - override /algo: ars
  - override /state: pid_act

policy:
  init: pid
  sde: false       # ARS explores by perturbing the weights, not the actions

row: ars_headline             # the label kept in the run's saved config
