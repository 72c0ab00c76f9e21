# mu2e-ablate: one run. Every key is typed and documented in mu2e_ablate/config/schema.py.
defaults:
  - run_schema          # the typed schema (ConfigStore): unknown keys fail at compose time
  - sim: mu2e           # simulator preset: mu2e | pathological
  - state: pid_act      # controller state features: pid_act | pid | cd_over1 | pid_act_res
  - reward: ema         # reward: ema | sum | sdf (the spill's SDF at its end)
  - policy: pid         # actor: pid (neuralized PID, one linear layer) | nn (MLP)
  - algo: ppo           # optimiser: ppo | trpo | sac | ars | bptt (agents/algorithms.py)
  - pid: gradient       # PID baseline gains: gradient (tuned through the simulator) | optuna
  - deploy: fpga18      # fixed-point builds of exported controllers (export, quantize): fpga18
  - experiment: null            # a table row: conf/experiment/*.yaml (mu2e-ablate --help lists them)
  - override hydra/launcher: joblib   # multirun: one job per core (hydra.launcher.n_jobs=N); submitit_slurm for SLURM
  # Hydra configures no logging of its own: no log file, Python's default (warnings to stderr).
  # (Overriding hydra.job_logging keys would merge into Hydra's default, whose file handler
  # would survive and write <cwd>/<job>.log.)
  - override hydra/job_logging: none
  - override hydra/hydra_logging: none
  - _self_

seed: 0                 # setting seed of the run (ripple spectrum) and training seed
results_dir: results    # everything a run writes goes below this directory
logger: none            # none | tensorboard

# Hydra writes nothing of its own into the working directory: no output dir, no working-dir change.
hydra:
  run:
    dir: .
  sweep:
    dir: ${results_dir}/multirun
    subdir: ${hydra.job.num}
  output_subdir: null
  job:
    chdir: false
