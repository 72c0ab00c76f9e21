"""Studies around the runs: Optuna searches, tracking validation, the benchmark."""
