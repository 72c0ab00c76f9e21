"""Experiments: one run, its record and lock, sweeps over runs, the Hydra application."""
