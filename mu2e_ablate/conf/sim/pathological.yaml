# A pathological setting, resembling the bad Mu2e reference spill (SDF ~0.5): a weaker
# 60 Hz line but strong 120-360 Hz lines and more broadband noise, so most of the spill's
# variance sits above 100 Hz (band shares fitted to the reference spill: <100 Hz 0.21,
# 100-200 Hz 0.23, 200-500 Hz 0.34, 500-1000 Hz 0.15, >1 kHz 0.07; `make baseline
# OVERRIDES=sim=pathological` prints this preset's).
defaults:
  - mu2e
  - _self_
name: pathological
ripple_tune: [1.6e-4, 5.5e-5, 6.0e-5, 5.5e-5, 1.1e-5]    # [unit tune]
noise_tune_rms: 2.5e-5                                   # [unit tune]
