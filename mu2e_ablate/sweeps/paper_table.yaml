description: >-
  The 8 rows of the paper's ablation table, then the rows beyond the paper (the resonator
  actor with PPO and SAC, BPTT through the simulator on the headline's and the resonator's
  actor: their ceilings; the optimiser axis: ARS, TRPO and PPO on the whole-spill SDF
  reward), 9 setting seeds each.
experiments: [ema01, nn, ema09, sum, no_act, cd_over1, sac, headline, resonator, resonator_sac, bptt_headline, bptt_resonator, ars_resonator, ars_resonator_zero, ars_headline, trpo_resonator, ppo_resonator_sdf]
reference: headline    # the row every other row is tested against (paired by seed)
paper_rows: 8          # the first 8 experiments are the paper's table; the rest are set apart
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8]
overrides: []
