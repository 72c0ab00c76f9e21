description: the loop one control step slower (sim.latency_steps + 1)
add: {latency_steps: 1}
