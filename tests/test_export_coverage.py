"""``mu2e-ablate export`` writes every controller it can and names each one it does not
(issue 35): an MLP agent and its MLP ceiling as ONNX, checked by onnxruntime and by
hls4ml's C simulation against the agent; SAC's squashed MLP as ONNX; an SBX linear agent as
C; a truncated model file and an unreadable record each one line naming them, exit 2.

Cost (measured on the 2 shared cores, beside other work): the tiny nn run and its export
13-27 s (two hls4ml compiles, g++ of the C simulation, 3.5-7 s each; more on a loaded
machine), the doctored export 11-20 s (one compile), the 18,8 comparison one compile more;
the whole file about 35 s of CPU."""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from budgets import SERIAL, TINY, TINY_PPO, TINY_SAC, TRAINED_ROWS, cli

NN = ["-m", "experiment=nn", "seed=0"]
ONNX_TOLERANCE = 1e-6  # issue 27's target, in units of the normalised command


def _main(*args: str) -> tuple[int, str, str]:
    """``mu2e-ablate ARGS`` in this process: (exit code, stdout, stderr)."""
    from mu2e_ablate.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(args))
    return code, out.getvalue(), err.getvalue()


def _agent(results: Path, rid: str):
    """The loaded model of run ``rid`` under ``results``, through the registry."""
    from mu2e_ablate.agents.algorithms import load_agent

    directory = results / "runs" / rid
    return load_agent(json.loads((directory / "record.json").read_text()), directory / "model.zip")


def _features(directory: Path) -> np.ndarray:
    return np.loadtxt(directory / "features.csv", delimiter=",", skiprows=1, ndmin=2)


# ------------------------------------------------------------- a tiny nn row: MLP agent and ceiling


@pytest.fixture(scope="module")
def nn_export(tmp_path_factory, pid_results):
    """A results dir with the tiny nn row of seed 0 (an MLP PPO agent, its MLP BPTT
    ceiling), exported: (results dir, run id, the export's exit code, stdout, stderr)."""
    results = tmp_path_factory.mktemp("nn_export") / "results"
    shutil.copytree(pid_results / "pid", results / "pid")
    proc = cli(*NN, f"results_dir={results}", *TINY, SERIAL)
    assert proc.returncode == 0, proc.stderr[-3000:]
    code, out, err = _main("export", *NN, f"results_dir={results}", *TINY)
    (rid,) = [p.name for p in (results / "exports").iterdir()]
    return results, rid, code, out, err


def test_an_mlp_agent_and_its_mlp_ceiling_are_exported_as_onnx_checked(nn_export):
    from mu2e_ablate.deploy.onnx_policy import onnx_actions, torch_actions

    results, rid, code, out, err = nn_export
    assert code == 0, err
    assert "export: 4 controllers of 1 records" in out
    assert "not written" not in err and "Traceback" not in err
    assert "Layer name" not in out  # hls4ml's chatter kept off the output
    record = json.loads((results / "runs" / rid / "record.json").read_text())
    exports = results / "exports" / rid
    for kind, source in (("agent", rid), ("ceiling", record["ceiling_run_id"])):
        directory = exports / kind
        doc = json.loads((directory / "controller.json").read_text())
        assert doc["format"] == "onnx" and doc["source_run_id"] == source
        assert doc["network"][-1].startswith("Linear(in_features=64, out_features=1")
        assert 0 < doc["max_abs_error_onnxruntime_vs_torch"] <= ONNX_TOLERANCE
        # The graph against the agent itself, on the features it wrote (independently).
        features = _features(directory)
        assert features.shape == (doc["trace_rows"], 4) and doc["trace_rows"] > 400
        agent = _agent(results, source).policy
        ours = torch_actions(agent, features)
        error = np.max(np.abs(onnx_actions(directory / "policy.onnx", features) - ours))
        assert error <= ONNX_TOLERANCE
        assert doc["max_abs_action"] == pytest.approx(float(np.max(np.abs(ours))), rel=1e-6)
    for kind in ("pid", "pidr"):
        assert (exports / kind / "controller.c").is_file()


def test_the_hls_error_is_recorded_and_within_one_percent_of_the_largest_action(nn_export):
    """hls4ml's C simulation at the per-layer words: its error is in controller.json and
    within 1 % of the largest action (issue 35's target for the nn row), every word 18 bits."""
    results, rid, code, _, err = nn_export
    assert code == 0, err
    for kind in ("agent", "ceiling"):
        doc = json.loads((results / "exports" / rid / kind / "controller.json").read_text())
        hls = doc["hls"]
        assert hls["max_abs_action"] == pytest.approx(doc["max_abs_action"], rel=1e-9)
        assert 0 < hls["max_abs_error"] <= 0.01 * hls["max_abs_action"], hls
        assert hls["tolerance"] == pytest.approx(0.01 * hls["max_abs_action"])
        words = [w for layer in hls["precisions"].values() for w in layer.values()]
        assert words and all(w.startswith("ap_fixed<18,") for w in words)
        assert hls["compile_seconds"] > 0 and hls["rows"] == doc["trace_rows"]
        assert hls["table_size"] == 16384


def test_hls4ml_default_words_miss_the_target_the_chosen_ones_meet(nn_export):
    """The choice matters: the same network at hls4ml's default ap_fixed<18,8> everywhere
    (its step 9.8e-4 above the output layer's weights) is refused by the same tolerance."""
    from mu2e_ablate.deploy.hls_policy import hls_check

    results, rid, _, _, _ = nn_export
    directory = results / "exports" / rid / "agent"
    features = _features(directory)

    def default_words(config):
        for layer in config["LayerName"].values():
            for key in layer["Precision"]:
                if key != "accum":
                    layer["Precision"][key] = "ap_fixed<18,8>"
            if "TableSize" in layer:
                layer["TableSize"] = 1024

    check = hls_check(_agent(results, rid).policy, features, adjust=default_words)
    assert check.table_size == 1024
    assert not check.ok and check.max_abs_error > 5 * check.tolerance


def test_an_onnx_graph_off_the_agent_by_1e_5_is_refused_and_nothing_written(
    nn_export, tmp_path, monkeypatch
):
    """The onnxruntime check is what refuses a wrong graph: one whose action is 1e-5 off."""
    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.deploy import onnx_policy
    from mu2e_ablate.studies import export
    from mu2e_ablate.studies.robustness import Subject

    results, rid, _, _, _ = nn_export
    record = json.loads((results / "runs" / rid / "record.json").read_text())
    policy = _agent(results, rid).policy
    features = _features(results / "exports" / rid / "agent")
    real = onnx_policy.mean_action_network

    def shifted(p):
        network = real(p)
        with torch.no_grad():
            network[-1].bias += 1e-5
        return network

    monkeypatch.setattr(onnx_policy, "mean_action_network", shifted)
    _, run = compose_run(["experiment=nn", f"results_dir={results}", *TINY, "seed=0"])
    subject = Subject(run, record, record)
    target = tmp_path / "agent"
    why = export._export_onnx(target, str(tmp_path), subject, "agent", record, policy, features)
    assert isinstance(why, str) and "its ONNX policy differs from the agent by 1.0" in why
    assert "accepted at most 1e-06" in why
    assert not target.exists() and list(tmp_path.iterdir()) == []


# ------------------------------------- SAC's MLP, an SBX linear agent, a truncated model, a bad record


def _rows(results: Path) -> dict[tuple[str, int], dict]:
    """The request's row records by (row, seed)."""
    out = {}
    for path in sorted((results / "runs").glob("*/record.json")):
        record = json.loads(path.read_text())
        if record["algo"] == "ppo":
            out[(record["config"]["row"], record["seed"])] = record
    return out


def _rewrite(results: Path, record: dict, **changes) -> None:
    path = results / "runs" / record["run_id"] / "record.json"
    path.write_text(json.dumps({**record, **changes}))


def _sbx_linear(results: Path, record: dict) -> tuple[np.ndarray, float]:
    """Make ``record``'s agent an SBX PPO neuralized PID with weights of its own (not the
    PID's): its (kernel, bias)."""
    from mu2e_ablate.agents.algorithms import build_model
    from mu2e_ablate.agents.training import make_training_env
    from mu2e_ablate.config.compose import compose_run
    from mu2e_ablate.controllers.pid import PidGains

    overrides = ["experiment=headline", "algo.backend=sbx", f"results_dir={results}"]
    _, run = compose_run([*overrides, *TINY_PPO, f"seed={record['seed']}"])
    model = build_model(run, make_training_env(run), PidGains(**record["pid_gains"]))
    state = model.policy.actor_state
    params = state.params
    mean = params["params"]["mean"]
    kernel = np.random.default_rng(3).normal(0.0, 0.2, np.shape(mean["kernel"])).astype(np.float32)
    new = {**params["params"], "mean": {"kernel": kernel, "bias": np.full((1,), 0.05, np.float32)}}
    model.policy.actor_state = state.replace(params={**params, "params": new})
    model.save(results / "runs" / record["run_id"] / "model.zip")
    _rewrite(results, record, backend="sbx")
    return kernel.reshape(-1).astype(np.float64), float(np.float32(0.05))


@pytest.fixture(scope="module")
def doctored(trained_rows, tmp_path_factory):
    """``trained_rows`` with: headline seed 0's agent a SAC MLP, headline seed 1's an SBX
    linear agent, resonator seed 0's ceiling model truncated, resonator seed 1's record not
    JSON; exported: (results, the row records, the SBX weights, code, stdout, stderr)."""
    from mu2e_ablate.agents.algorithms import build_model
    from mu2e_ablate.agents.training import make_training_env
    from mu2e_ablate.config.compose import compose_run

    results = tmp_path_factory.mktemp("doctored") / "results"
    shutil.copytree(trained_rows, results)
    rows = _rows(results)
    sac = rows[("headline", 0)]
    _, run = compose_run(
        ["experiment=headline", "algo=sac", "policy=nn", f"results_dir={results}", *TINY_SAC]
    )
    build_model(run, make_training_env(run), None).save(
        results / "runs" / sac["run_id"] / "model.zip"
    )
    _rewrite(results, sac, algo="sac")
    sbx = _sbx_linear(results, rows[("headline", 1)])
    truncated = results / "runs" / rows[("resonator", 0)]["ceiling_run_id"] / "model.zip"
    truncated.write_bytes(truncated.read_bytes()[: truncated.stat().st_size // 2])
    (results / "runs" / rows[("resonator", 1)]["run_id"] / "record.json").write_text("{not json")
    # without hls4ml's g++ builds: the nn row's export and test_onnx_policy's SAC actor hold them
    code, out, err = _main(
        "export", *TRAINED_ROWS, f"results_dir={results}", *TINY, "deploy.hls_check=false"
    )
    return results, rows, sbx, code, out, err


def _lines(err: str) -> list[str]:
    """The export's lines of what it did not write and its error (not its notes)."""
    return [
        line
        for line in err.splitlines()
        if line.startswith("mu2e-ablate:") and "hls4ml not checked" not in line
    ]


def test_a_truncated_model_and_an_unreadable_record_are_each_one_line_and_exit_2(doctored):
    results, rows, _, code, out, err = doctored
    assert code == 2 and "Traceback" not in err
    bad_model = rows[("resonator", 0)]
    model = results / "runs" / bad_model["ceiling_run_id"] / "model.zip"
    named = [line for line in _lines(err) if str(model) in line]
    assert len(named) == 1, err
    assert named[0].startswith(
        f"mu2e-ablate: export: run {bad_model['run_id']} ceiling not written"
    )
    # the reason is agents.model_file's (its wording is that module's to test)
    assert f"model file {model} " in named[0] and "rerun its sweep" in named[0], named[0]
    bad = rows[("resonator", 1)]["run_id"]
    record = [line for line in _lines(err) if f"run {bad} record not written" in line]
    assert len(record) == 1 and "unreadable" in record[0] and "not JSON" in record[0], err
    # Each named once, then the summary: exit 2 after writing every other controller.
    assert _lines(err)[-1].startswith(
        "mu2e-ablate: error: 2 controllers of 2 requested records were not written"
    )
    assert len(_lines(err)) == 3, err
    exports = results / "exports"
    assert sorted(p.name for p in (exports / bad_model["run_id"]).iterdir()) == [
        "agent",
        "pid",
        "pidr",
    ]
    assert not (exports / bad).exists()
    assert "export: 11 controllers of 3 records" in out


def test_sac_mlp_agent_is_exported_as_onnx_with_its_squash_in_the_graph(doctored):
    import onnx

    from mu2e_ablate.deploy.onnx_policy import onnx_actions, torch_actions

    results, rows, _, _, _, err = doctored
    rid = rows[("headline", 0)]["run_id"]
    directory = results / "exports" / rid / "agent"
    assert (directory / "policy.onnx").is_file(), err
    doc = json.loads((directory / "controller.json").read_text())
    assert doc["algo"] == "sac" and doc["network"][-1] == "Tanh()"
    assert "Hardtanh(min_val=-2.0, max_val=2.0)" in doc["network"]  # gSDE's clip of the mean
    ops = [node.op_type for node in onnx.load(directory / "policy.onnx").graph.node]
    assert ops[-1] == "Tanh" and "Clip" in ops
    features = _features(directory)
    agent = _agent(results, rid).policy
    assert (
        np.max(
            np.abs(
                onnx_actions(directory / "policy.onnx", features) - torch_actions(agent, features)
            )
        )
        <= ONNX_TOLERANCE
    )
    assert doc["max_abs_error_onnxruntime_vs_torch"] <= ONNX_TOLERANCE
    assert doc["hls"] == {"skipped": "not asked for (deploy.hls_check=false)"}  # the fixture's
    # its ceiling (a linear BPTT actor) stays C
    assert (results / "exports" / rid / "ceiling" / "controller.c").is_file()


def test_an_sbx_linear_agent_is_exported_as_c_with_its_flax_weights(doctored):
    from mu2e_ablate.deploy.onnx_policy import torch_actions

    results, rows, (kernel, bias), _, _, err = doctored
    rid = rows[("headline", 1)]["run_id"]
    assert (results / "exports" / rid / "agent" / "controller.c").is_file(), err
    doc = json.loads((results / "exports" / rid / "agent" / "controller.json").read_text())
    assert doc["backend"] == "sbx" and doc["algo"] == "ppo"
    assert doc["spec"]["weights"] == pytest.approx(kernel.tolist(), abs=0, rel=0)
    assert doc["spec"]["bias"] == bias
    assert doc["max_abs_error_spec_vs_agent"] <= 1e-6
    # The spec against the agent's own (JAX) deterministic action, off its trace too.
    features = np.random.default_rng(0).normal(0.0, 1.0, (256, len(kernel)))
    agent = _agent(results, rid).policy
    spec = features @ np.asarray(doc["spec"]["weights"]) + doc["spec"]["bias"]
    assert np.max(np.abs(spec - torch_actions(agent, features)[:, 0])) <= 1e-5


def test_records_not_done_names_a_run_not_run_and_a_failed_one(tmp_path):
    from mu2e_ablate.studies.export import records_not_done

    failed = tmp_path / "runs" / "bbbbbbbbbbbb"
    failed.mkdir(parents=True)
    from mu2e_ablate.experiment.records import RECORD_SCHEMA_VERSION

    failed.joinpath("record.json").write_text(
        json.dumps(
            {
                "run_id": "bbbbbbbbbbbb",
                "status": "failed",
                "error": "NonFiniteError: nan at step 3\nmore",
                "schema_version": RECORD_SCHEMA_VERSION,
            }
        )
    )
    out = records_not_done(
        str(tmp_path), ["aaaaaaaaaaaa", "bbbbbbbbbbbb", "cccccccccccc"], {"cccccccccccc"}
    )
    assert [(s.run_id, s.kind) for s in out] == [
        ("aaaaaaaaaaaa", "record"),
        ("bbbbbbbbbbbb", "record"),
    ]
    assert "has not run yet" in out[0].why and out[0].pending and not out[1].pending
    assert "failed (NonFiniteError: nan at step 3)" in out[1].why
    assert out[1].line().startswith("mu2e-ablate: export: run bbbbbbbbbbbb record not written: ")


def test_without_the_hls_check_the_mlp_is_exported_checked_by_onnxruntime_alone(
    nn_export, tmp_path
):
    """``deploy.hls_check=false``: no g++ build; the ONNX policy is written and checked as
    before, and its controller.json says the hls check was not asked for."""
    results, rid, *_ = nn_export
    copy = tmp_path / "results"
    shutil.copytree(results, copy)
    code, _, err = _main("export", *NN, f"results_dir={copy}", *TINY, "deploy.hls_check=false")
    assert code == 0, err
    for kind in ("agent", "ceiling"):
        doc = json.loads((copy / "exports" / rid / kind / "controller.json").read_text())
        assert doc["hls"] == {"skipped": "not asked for (deploy.hls_check=false)"}, doc["hls"]
        assert doc["max_abs_error_onnxruntime_vs_torch"] <= ONNX_TOLERANCE
    assert "hls4ml not checked: not asked for" in err
