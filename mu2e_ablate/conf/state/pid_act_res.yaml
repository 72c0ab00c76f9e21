# P, I, D, the previous action and damped resonators on the error at the mains harmonics:
# the token Res expands to 2 columns per frequency, R<f>a = r_t(f) and R<f>b = r_{t-1}(f)
# (scaled to order 1 on a PID-regulated spill; see mu2e_ablate/features.py).
name: pid_act_res
features: [P, I, D, Act, Res]
resonator_hz: [60.0, 120.0, 180.0, 360.0, 720.0]   # [Hz]
resonator_pole: 0.995                               # decay time 0.1 ms / (1 - rho) = 20 ms
resonator_scale: 1.0                                # extra divisor of the taps (1 = documented scale)
