# PID baseline with gains tuned by gradient descent through the simulator (tuned on first
# use and cached under <results_dir>/pid/, one file per simulator configuration).
kp: 0.0               # untuned start [command / unit error]
ki: 0.005             # [command / unit error / step]
kd: 0.0               # [command * step / unit error]
gains_file: auto
tune_iterations: 80
tune_episodes: 12
tune_lr: 0.1
pidr_iterations: 80   # PID+R baseline: PID plus resonators (state preset pid_act_res), one gain set
pidr_lr: 2.0e-3
