"""SAC on the resonator actor, seed 0: the learning curve (curve spills, every 4,300
env-steps) around the actor's first updates (docs/sac-experiments.md).

Usage: .venv/bin/python tools/sac_probe.py LABEL [overrides...]   (prints one JSON line)
"""

from __future__ import annotations

import json
import sys

import torch

from mu2e_ablate.agents.training import start_training
from mu2e_ablate.config.compose import compose_run
from mu2e_ablate.controllers.gains import tuned_gains


def main(label: str, extra: list[str]) -> None:
    torch.set_num_threads(1)  # two probes side by side on two cores
    _, run = compose_run(
        [
            "experiment=resonator_sac",
            "seed=0",
            "results_dir=/tmp/sac-probe",
            "train.progress_bar=false",
            "train.curve_every=4300",
            *extra,
        ]
    )
    session = start_training(run, tuned_gains(run, show_progress=False))
    session.learn(run.train.timesteps)
    points = session.curve.points
    curve = [(t, round(v, 4)) for t, v in points]
    print(json.dumps({"label": label, "extra": extra, "start": points[0][1], "curve": curve}))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
