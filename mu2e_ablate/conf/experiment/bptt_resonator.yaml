# @package _global_
# Beyond the paper: the resonator actor trained by gradient ascent of the SDF through the
# simulator: the ceiling of that structure
defaults:
  - override /policy: pid
  - override /algo: bptt
  - override /state: pid_act_res

row: bptt_resonator             # the table row these runs belong to
