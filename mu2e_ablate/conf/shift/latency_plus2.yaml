description: the loop two control steps slower (sim.latency_steps + 2)
add: {latency_steps: 2}
