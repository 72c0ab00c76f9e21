# @package _global_
# Beyond the paper: the headline's actor (neuralized PID over P, I, D, Act) trained by
# gradient ascent of the SDF through the simulator: the ceiling of that structure
defaults:
  - override /policy: pid
  - override /algo: bptt
  - override /state: pid_act

row: bptt_headline             # the table row these runs belong to
