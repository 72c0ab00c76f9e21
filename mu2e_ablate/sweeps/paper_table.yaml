description: The 8 rows of the paper's ablation table, 9 setting seeds each.
experiments: [ema01, nn, ema09, sum, no_act, cd_over1, sac, headline]
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8]
overrides: []
