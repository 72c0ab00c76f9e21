# P, I, D and the previous action (the paper's headline state)
name: pid_act
features: [P, I, D, Act]
