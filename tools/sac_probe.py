"""SAC on the resonator actor, seed 0: the curve (curve spills, every 4,300 env-steps) around the actor's first updates.

Usage: .venv/bin/python tools/sac_probe.py LABEL [overrides...]   (prints one JSON line)
"""
import sys, json, torch
torch.set_num_threads(1)
from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.controllers.gains import tuned_gains
from mu2e_ablate.agents.training import start_training
label, extra = sys.argv[1], sys.argv[2:]
_, run = compose_run(["experiment=resonator_sac", "seed=0", "results_dir=/tmp/sacx", "train.progress_bar=false", "train.curve_every=4300", *extra])
s = start_training(run, tuned_gains(run, show_progress=False))
s.learn(run.train.timesteps)
pts = s.curve.points
print(json.dumps({"label": label, "extra": extra, "start": pts[0][1], "curve": [(t, round(v, 4)) for t, v in pts]}))
