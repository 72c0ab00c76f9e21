# Reduced resonant-extraction model, calibrated so the unregulated spill over setting
# seeds 0..8 has a median SDF near 0.6 and its variance by frequency band matches the
# "normal" Mu2e reference spill (reference: <100 Hz 0.66, 100-200 Hz 0.12, 200-500 Hz
# 0.13, 500-1000 Hz 0.07, >1 kHz 0.03). `make baseline` prints this preset's shares and
# writes them to results/tables/band_shares.csv.
# Units and meaning of every key: mu2e_ablate/config/schema.py, class SimConfig.
name: mu2e
backend: reduced
n_steps: 430                  # control steps per spill (43 ms)
step_ms: 0.1                  # [ms] control step = spill-rate bin (10 kHz loop)
substeps: 10                  # integration sub-steps per control step
initial_circulating: 0.999    # F0: triangle starts at 3.7 sigma
extracted_fraction: 0.95      # the ramp extracts 95 % of the beam, linearly in time
triangle_factor: 372.0        # c [sigma per unit tune]: R = c |delta|
ripple_hz: [60.0, 120.0, 180.0, 360.0, 720.0]            # [Hz] mains harmonics
ripple_tune: [2.6e-4, 3.5e-5, 2.0e-5, 1.5e-5, 5.0e-6]    # [unit tune] median line amplitudes
ripple_line_sigma: 0.35       # log-normal spread per line between setting seeds
ripple_overall_sigma: 0.30    # log-normal spread common to all lines
episode_amplitude_jitter: 0.10    # relative, spill to spill
episode_phase_jitter: 0.2         # [rad], spill to spill
episode_timing_jitter_ms: 0.05    # [ms] spill start vs mains phase
noise_tune_rms: 1.7e-5        # [unit tune] coloured noise rms
noise_tau_ms: 0.5             # [ms] its correlation time (OU, then a low-pass)
actuator_gain: 8.0e-4         # g [unit tune per unit command]
screening_cutoff_hz: 2000.0   # f_c [Hz] eddy-current screening of the beam pipe
latency_steps: 1              # L [control steps]
transit_delay_ms: 0.15        # [ms] septum to monitor
transit_tail_ms: 0.07         # [ms] exponential tail of the transit kernel
monitor_noise: 0.02           # [nominal rate] counting and electronics
fill_bins: 5                  # first bins excluded from SDF and error signal
dtype: float32
# Tracking backend (sim.backend=tracking): macro-particles through a Henon-type map.
revolution_us: 1.695          # [us] one Delivery Ring turn: 25,369 turns per 43 ms spill
tracking_particles: 20000     # macro-particles per spill
sextupole_strength: 0.042     # S [1/sigma]: p <- p + S x^2; gives triangle_factor ~372 (see sim/tracking.py)
septum_sigma: 8.0             # [sigma] septum position in x
tracking_prep_turns: 600      # turns at the initial tune before the spill starts
