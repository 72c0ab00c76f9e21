"""A multirun over experiments with a key only their option's schema has (``algo.keep_best``
is ARS's): Hydra composes a sweep's master config on the defaults (``algo=ppo``) before its
jobs, so such a sweep is launched once per experiment."""

import json

from budgets import SERIAL, TINY

from mu2e_ablate.experiment.planning import composable_launches


def test_a_sweep_whose_master_config_does_not_compose_is_launched_per_experiment(
    tmp_path, pid_results, capsys
):
    """The launches planned, then the sweep in this process (``cli.main``, as the console
    script calls it) on tuned PID gains (``pid_results``): its two ARS runs trained."""
    import shutil

    from mu2e_ablate.cli import main

    args = ["experiment=ars_headline,ars_resonator", "algo.keep_best=true", "seed=0"]
    assert composable_launches(args) == [
        ["experiment=ars_headline", "algo.keep_best=true", "seed=0"],
        ["experiment=ars_resonator", "algo.keep_best=true", "seed=0"],
    ]
    composable = ["experiment=headline,sum", "seed=0,1"]
    assert composable_launches(composable) == [composable]  # one launch where Hydra can
    shutil.copytree(pid_results / "pid", tmp_path / "pid")
    capsys.readouterr()
    assert main(["-m", *args, f"results_dir={tmp_path}", *TINY, SERIAL]) == 0
    assert "2 done (2 trained" in capsys.readouterr().out
    records = [json.loads(p.read_text()) for p in tmp_path.glob("runs/*/record.json")]
    ars = [r for r in records if r["algo"] == "ars"]
    assert len(ars) == 2 and all(r["config"]["algo"]["keep_best"] for r in ars)


def test_two_sweeps_in_one_process_each_count_what_they_trained(tmp_path, pid_results, capsys):
    """The sweep's id reaches its jobs in their config, not the environment: joblib's workers
    outlive a sweep, and a second sweep in the same process must still count its own runs."""
    import shutil

    from mu2e_ablate.cli import main

    for name in ("first", "second"):
        results = tmp_path / name
        shutil.copytree(pid_results / "pid", results / "pid")
        code = main(["-m", "experiment=bptt_headline", "seed=0", f"results_dir={results}", *TINY])
        out = capsys.readouterr().out
        assert code == 0
        assert "1 done (1 trained, 0 skipped)" in out, out[-2000:]
        records = [json.loads(p.read_text()) for p in results.glob("runs/*/record.json")]
        assert len({r["provenance"]["sweep"] for r in records}) == 1


def _overrides_composed(monkeypatch, method: str, argument: str) -> list[list[str]]:
    """The overrides of every call of Hydra's ``ConfigLoaderImpl.<method>`` from now on (its
    ``argument``), the call itself unchanged."""
    import inspect

    from hydra._internal.config_loader_impl import ConfigLoaderImpl

    calls: list[list[str]] = []
    compose = getattr(ConfigLoaderImpl, method)
    signature = inspect.signature(compose)

    def counted(*args, **kwargs):
        calls.append(list(signature.bind(*args, **kwargs).arguments[argument]))
        return compose(*args, **kwargs)

    monkeypatch.setattr(ConfigLoaderImpl, method, counted)
    return calls


def test_hydra_composes_each_job_of_a_sweep_once(tmp_path, pid_results, monkeypatch):
    """The sweep composed and checked every job before its launch (``plan_sweep``), so
    Hydra's sweeper does not compose them all again before a batch: a job is composed once
    per launch, by the launcher that runs it (in this process: ``SERIAL``); the sweeper's
    check is back after the sweep. A BPTT row is in two launches: the BPTT runs first (they
    are ceilings too), then the rows' (which finds it done)."""
    import shutil

    from hydra._internal.core_plugins.basic_sweeper import BasicSweeper
    from hydra.plugins.sweeper import Sweeper

    from mu2e_ablate.cli import main

    jobs_composed = _overrides_composed(monkeypatch, "load_sweep_config", "sweep_overrides")
    shutil.copytree(pid_results / "pid", tmp_path / "pid")
    args = ["-m", "experiment=bptt_headline", "seed=0,1", f"results_dir={tmp_path}"]
    assert main([*args, *TINY, SERIAL]) == 0
    seeds = sorted(o for job in jobs_composed for o in job if o.startswith("seed="))
    assert seeds == ["seed=0", "seed=0", "seed=1", "seed=1"], jobs_composed
    assert BasicSweeper.validate_batch_is_legal is Sweeper.validate_batch_is_legal


def test_a_single_run_is_composed_by_hydra_once(tmp_path, pid_results, monkeypatch):
    """Hydra's app composes a run to run it, not a second time to read ``hydra.mode`` first
    (no conf sets it); ``Hydra.get_mode`` is back after the launch."""
    import shutil

    from hydra._internal.hydra import Hydra

    from mu2e_ablate.cli import main

    own_get_mode = Hydra.get_mode
    shutil.copytree(pid_results / "pid", tmp_path / "pid")
    run = ["experiment=bptt_headline", "seed=0", f"results_dir={tmp_path}", *TINY]
    assert main(run) == 0  # trained: the second call below only finds it done
    composed = _overrides_composed(monkeypatch, "load_configuration", "overrides")
    assert main(run) == 0
    by_hydra = [o for o in composed if any(x.startswith("hydra.mode=") for x in o)]
    assert len(by_hydra) == 1 and len(composed) == 2, composed  # the run's, compose_run's check
    assert Hydra.get_mode is own_get_mode
