# reward minus the running sum of |e_t|
defaults:
  - sum_schema   # the typed schema of this option (config/schema.py)
  - _self_
kind: sum
