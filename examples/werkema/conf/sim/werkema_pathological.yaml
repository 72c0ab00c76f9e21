# mu2e-ablate calibrate: werkema_pathological, fitted to 1 unregulated spill(s) (converged)
# command: mu2e-ablate calibrate ../shared/data/werkema-spills/Pathological.txt --name werkema_pathological --bins 430 results_dir=/tmp/wkres --force
# sources (sha256):
#   dce9c359138ecfecef2f0e45f2196bead9743bd01ace4ae30132994f57061c26  ../shared/data/werkema-spills/Pathological.txt
# keys not fitted are the base preset's (mu2e); the method: docs/calibration.md
# fit: chi2 15.99 for 10 degrees of freedom, 310 simulations of 256 spills, 3 s
# residuals (statistic: measured, fitted, (fitted - measured) / standard error):
#   log line power 420 Hz: -3.355, -1.982, +1.28
#   log line power 960 Hz: -4.256, -3.202, +0.89
#   log noise floor 47-94 Hz: -3.823, -3.547, +0.45
#   log noise floor 118-188 Hz: -3.566, -3.713, -0.25
#   log noise floor 212-400 Hz: -4.24, -4.425, -0.55
#   log noise floor 424-800 Hz: -5.127, -5.599, -1.56
#   log noise floor 824-1600 Hz: -6.804, -6.873, -0.27
#   log noise floor 1624-3200 Hz: -8.878, -8.867, +0.05
#   log noise floor 3224-4988 Hz: -11.31, -10.92, +1.76
#   band share 0-100 Hz: 0.2042, 0.2174, +1.34
#   band share 100-200 Hz: 0.2319, 0.2153, -1.58
#   band share 200-500 Hz: 0.3491, 0.353, +0.42
#   band share 500-1000 Hz: 0.1516, 0.1485, -0.75
#   band share >1000 Hz: 0.06318, 0.06574, +1.47
#   median SDF: 0.4939, 0.4968, +0.48
# envelope, not fitted (the ramp keys stay the base preset's): relative slope of the rate over the spill, measured +0.544, fitted -0.060
# harmonics absent (removing each cost less than the line threshold): 60, 120, 180, 240, 300, 360, 480, 540, 600, 660, 720, 780, 840, 900 Hz
# the resonator rows on this machine's lines: 'state.resonator_hz=[420.0,960.0]' (the state presets sit at the mains harmonics; docs/calibration.md, the study on a fitted machine)
# fixed at the base preset's values:
#   episode_amplitude_jitter: spill-to-spill jitter of one setting is not told apart from the spread between settings by spills whose setting is unknown (--one-setting: spills of one setting, whose spread is the jitter)
#   episode_phase_jitter: the same: it needs several spills of one setting, synchronised
#   episode_timing_jitter_ms: the same as the phase jitter
#   initial_circulating: the extracted fraction and the initial circulating fraction set the ramp; a rate normalised to its mean does not fix them (the envelope's slope is reported as a residual instead)
#   extracted_fraction: as initial_circulating
#   ripple_line_sigma: 1 spill(s): a spread between settings needs at least 8
#   ripple_overall_sigma: 1 spill(s): a spread between settings needs at least 8
name: werkema_pathological
backend: reduced
n_steps: 430  # the spills' length in control steps
step_ms: 0.1
substeps: 10
initial_circulating: 0.999
extracted_fraction: 0.95
triangle_factor: 372.0
ripple_hz: [420.0, 960.0]  # the harmonics found present
ripple_tune: [2.70759e-05, 7.77323e-06]  # fitted, +- [4.7e-06, 1.4e-06]
ripple_line_sigma: 0.35
ripple_overall_sigma: 0.3
episode_amplitude_jitter: 0.1
episode_phase_jitter: 0.2
episode_timing_jitter_ms: 0.05
noise_tune_rms: 0.00022806  # fitted, +- 1e-05
noise_tau_ms: 1.60547  # fitted, +- 0.054
actuator_gain: 0.0008
screening_cutoff_hz: 2000.0
latency_steps: 1
transit_delay_ms: 0.15
transit_tail_ms: 0.07
monitor_noise: 1.03021e-05  # fitted, +- 2.6
fill_bins: 5
dtype: float32
revolution_us: 1.695
tracking_particles: 20000
sextupole_strength: 0.042
septum_sigma: 8.0
tracking_prep_turns: 600
