"""Agents: neuralized-PID and MLP actors under every optimiser of ``agents.algorithms`` (PPO,
TRPO, SAC, ARS, and BPTT through the simulator)."""
