description: >-
  The SB3 twins of sweeps/backend.yaml: the same four rows (headline, resonator, sac,
  resonator_sac) through stable-baselines3, the backend sweep's reference (the same runs as
  paper_table's rows: the same run ids), for timing the two implementations side by side.
experiments: [headline, resonator, sac, resonator_sac]
seeds: [0, 1, 2, 3, 4, 5, 6, 7, 8]
overrides: []
reference: headline   # this sweep's own table tests its rows against its headline; each
                      # row against its twin: report/backend.py (docs/backend.md)
