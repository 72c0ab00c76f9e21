# PID baseline with the gains of the Optuna study (make tune / python -m mu2e_ablate.studies.optuna).
defaults:
  - gradient
  - _self_
gains_file: ${results_dir}/tune/pid/best.yaml
