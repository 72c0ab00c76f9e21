"""Experiments: one run, its record, lock and ceiling; sweeps over runs (the plan, named
sweeps, the progress monitor, the launch); the Hydra application."""
