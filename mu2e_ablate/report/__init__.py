"""Reports from run records: the ablation table and the figures."""
