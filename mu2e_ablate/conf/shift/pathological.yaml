description: the pathological preset's ripple and noise (conf/sim/pathological.yaml)
from_preset:
  preset: pathological
  keys: [ripple_hz, ripple_tune, noise_tune_rms]
