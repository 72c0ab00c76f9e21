# reward: the spill's SDF, given once at its last step (0 before): the table's objective
defaults:
  - sdf_schema   # the typed schema of this option (config/schema.py)
  - _self_
kind: sdf
