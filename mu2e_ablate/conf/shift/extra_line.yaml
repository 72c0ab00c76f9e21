# Drawn from a stream of its own, so every other draw of the spill stays as it was.
description: one more ripple line at 90 Hz, off the mains harmonics, at the 120 Hz line's median amplitude
extra_lines:
  - {hz: 90.0, tune: 3.5e-5}    # [Hz], [unit tune] (conf/sim/mu2e.yaml's 120 Hz line)
