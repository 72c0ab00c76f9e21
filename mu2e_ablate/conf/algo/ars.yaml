# ARS (sb3-contrib, Mania, Guy & Recht 2018): antithetic random search over the actor's
# weights, each candidate scored by its return over whole spills; all candidates of an
# iteration on the batched env at once.
defaults:
  - ars_schema   # the typed schema of this option (config/algo_schema.py)
  - _self_
name: ars
n_delta: 8            # directions per iteration (16 candidates)
n_top: 4              # best directions that make the step
delta_std: 0.005      # rms perturbation of each weight
learning_rate: 0.005  # step, divided by n_top x the std of the top returns
n_eval_episodes: 1    # spills per candidate per iteration
common_spills: true   # both members of a pair regulate the same spill
keep_best: true       # end with the best curve point's actor (curve spills, as BPTT)
