# A pathological setting, resembling the bad Mu2e reference spill (SDF ~0.5): the higher
# harmonics are larger, so more of the spill's variance sits above 200 Hz.
defaults:
  - mu2e
  - _self_
name: pathological
ripple_tune: [2.1e-4, 8.0e-5, 8.0e-5, 3.5e-5, 1.1e-5]    # [unit tune]
