# corrected-spill difference, share of steps over 1, P and previous action
name: cd_over1
features: [CD, Over1, P, Act]
