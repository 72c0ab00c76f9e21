"""A multirun over experiments with a key only their option's schema has (``algo.keep_best``
is ARS's): Hydra composes a sweep's master config on the defaults (``algo=ppo``) before its
jobs, so such a sweep is launched once per experiment."""

import json

from budgets import TINY, cli

from mu2e_ablate.experiment.sweep import composable_launches


def test_a_sweep_whose_master_config_does_not_compose_is_launched_per_experiment(tmp_path):
    args = ["experiment=ars_headline,ars_resonator", "algo.keep_best=true", "seed=0"]
    assert composable_launches(args) == [
        ["experiment=ars_headline", "algo.keep_best=true", "seed=0"],
        ["experiment=ars_resonator", "algo.keep_best=true", "seed=0"],
    ]
    composable = ["experiment=headline,sum", "seed=0,1"]
    assert composable_launches(composable) == [composable]  # one launch where Hydra can
    proc = cli("-m", *args, f"results_dir={tmp_path}", *TINY)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "2 done (2 trained" in proc.stdout
    records = [json.loads(p.read_text()) for p in tmp_path.glob("runs/*/record.json")]
    ars = [r for r in records if r["algo"] == "ars"]
    assert len(ars) == 2 and all(r["config"]["algo"]["keep_best"] for r in ars)
