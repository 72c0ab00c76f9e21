description: >-
  The implementation as an ablation axis: the table's PPO and SAC rows on the headline's and
  the resonator actor (headline, resonator, sac, resonator_sac), trained through SBX (JAX)
  instead of stable-baselines3, 9 setting seeds each. Each row's reference is its SB3 twin,
  the same row of paper_table (docs/backend.md: python -m mu2e_ablate.report.backend).
experiments: [headline, resonator, sac, resonator_sac]
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8]
overrides: ["algo.backend=sbx"]
reference: headline   # this sweep's own table tests its rows against its headline; each
                      # row against its twin: report/backend.py (docs/backend.md)
