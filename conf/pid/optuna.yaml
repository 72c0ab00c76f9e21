# PID baseline with the gains of the Optuna study (make tune / python -m mu2e_ablate.tune).
defaults:
  - gradient
  - _self_
gains_file: ${results_dir}/tune/pid/best.yaml
