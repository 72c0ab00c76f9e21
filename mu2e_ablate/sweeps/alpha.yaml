description: SDF against the EMA weight alpha (neuralized PID, PPO, state P,I,D,Act).
experiments: [headline]
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8]
overrides: ["reward.alpha=0.1,0.3,0.5,0.7,0.9"]
reference: reward.alpha=0.5   # the headline's alpha; rows are named by what differs
