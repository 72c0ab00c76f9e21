"""Reports from finished run records, written without training anything: the ablation
table and its statistics, the figures, the baseline, the robustness table and the
validation's figure (outside the code fingerprint: a new figure must not retrain a table)."""
