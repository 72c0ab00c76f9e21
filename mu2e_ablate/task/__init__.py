"""The spill-regulation task: features, rewards, metrics, the one closed loop, held-out evaluation."""
