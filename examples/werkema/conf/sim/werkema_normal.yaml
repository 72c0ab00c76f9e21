# mu2e-ablate calibrate: werkema_normal, fitted to 1 unregulated spill(s) (converged)
# command: mu2e-ablate calibrate ../shared/data/werkema-spills/Normal.txt --name werkema_normal --bins 430 results_dir=/tmp/wkres --force
# sources (sha256):
#   69ad06a68ef0cfd85b1b3b161cf8bf41b94d92c2fa63b978887f8f850407d0c3  ../shared/data/werkema-spills/Normal.txt
# keys not fitted are the base preset's (mu2e); the method: docs/calibration.md
# fit: chi2 37.25 for 10 degrees of freedom, 244 simulations of 256 spills, 4 s
# residuals (statistic: measured, fitted, (fitted - measured) / standard error):
#   log line power 60 Hz: -3.174, -0.2425, +3.54
#   log noise floor 47-94 Hz: -3.292, -5.347, -2.89
#   log noise floor 118-188 Hz: -4.597, -4.682, -0.11
#   log noise floor 212-400 Hz: -5.68, -5.623, +0.14
#   log noise floor 424-800 Hz: -6.266, -6.821, -1.71
#   log noise floor 824-1600 Hz: -8.222, -8.278, -0.21
#   log noise floor 1624-3200 Hz: -10.37, -10.14, +1.04
#   log noise floor 3224-4988 Hz: -12.33, -12.05, +0.91
#   band share 0-100 Hz: 0.6562, 0.6541, -0.15
#   band share 100-200 Hz: 0.1227, 0.1255, +0.43
#   band share 200-500 Hz: 0.1328, 0.1379, +0.65
#   band share 500-1000 Hz: 0.06284, 0.05441, -2.67
#   band share >1000 Hz: 0.02545, 0.02813, +1.78
#   median SDF: 0.5999, 0.611, +0.73
# envelope, not fitted (the ramp keys stay the base preset's): relative slope of the rate over the spill, measured -0.286, fitted -0.098
# harmonics absent (removing each cost less than the line threshold): 120, 180, 240, 300, 360, 420, 480, 540, 600, 660, 720, 780, 840, 900, 960 Hz
# the resonator rows on this machine's lines: 'state.resonator_hz=[60.0]' (the state presets sit at the mains harmonics; docs/calibration.md, the study on a fitted machine)
# fixed at the base preset's values:
#   episode_amplitude_jitter: spill-to-spill jitter of one setting is not told apart from the spread between settings by spills whose setting is unknown (--one-setting: spills of one setting, whose spread is the jitter)
#   episode_phase_jitter: the same: it needs several spills of one setting, synchronised
#   episode_timing_jitter_ms: the same as the phase jitter
#   initial_circulating: the extracted fraction and the initial circulating fraction set the ramp; a rate normalised to its mean does not fix them (the envelope's slope is reported as a residual instead)
#   extracted_fraction: as initial_circulating
#   ripple_line_sigma: 1 spill(s): a spread between settings needs at least 8
#   ripple_overall_sigma: 1 spill(s): a spread between settings needs at least 8
name: werkema_normal
backend: reduced
n_steps: 430  # the spills' length in control steps
step_ms: 0.1
substeps: 10
initial_circulating: 0.999
extracted_fraction: 0.95
triangle_factor: 372.0
ripple_hz: [60.0]  # the harmonics found present
ripple_tune: [0.000316928]  # fitted, +- [2.4e-05]
ripple_line_sigma: 0.35
ripple_overall_sigma: 0.3
episode_amplitude_jitter: 0.1
episode_phase_jitter: 0.2
episode_timing_jitter_ms: 0.05
noise_tune_rms: 8.77728e-05  # fitted, +- 7.8e-06
noise_tau_ms: 1.32509  # fitted, +- 0.11
actuator_gain: 0.0008
screening_cutoff_hz: 2000.0
latency_steps: 1
transit_delay_ms: 0.15
transit_tail_ms: 0.07
monitor_noise: 1.01565e-05  # fitted, +- 0.35
fill_bins: 5
dtype: float32
revolution_us: 1.695
tracking_particles: 20000
sextupole_strength: 0.042
septum_sigma: 8.0
tracking_prep_turns: 600
