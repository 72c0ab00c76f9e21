description: the spill monitor twice as noisy (sim.monitor_noise x2)
scale: {monitor_noise: 2.0}
