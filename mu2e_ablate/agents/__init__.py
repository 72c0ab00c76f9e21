"""RL agents: stable-baselines3 PPO and SAC with neuralized-PID or MLP actors."""
