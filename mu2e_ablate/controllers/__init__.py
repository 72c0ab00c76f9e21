"""Spill regulators that are not learned by RL: the discrete PID baseline."""
