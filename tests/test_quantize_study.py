"""``mu2e-ablate quantize`` on trained records: a request's own tables (never the paper
table's), a loss without a CI, the coupled entries scored on the coupled program, a cache
that rescores when the build's rounding changes, and the figure's losses at or below zero.

The records are the ``trained_rows`` fixture's, copied (as tests/test_deploy.py does); one
record (the resonator row's seed 0) and one word length keep it cheap."""

from __future__ import annotations

import contextlib
import io
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from budgets import TINY

from mu2e_ablate.report.quantization import (
    FLOOR_LABEL,
    LOSS_FLOOR_PCT,
    NO_CI,
    REQUEST_FILES,
    loss_plot,
)
from mu2e_ablate.studies.quantize import cache_path

REQUEST = ["-m", "experiment=resonator", "seed=0"]
"""One record with resonators (agent, ceiling and PID+R in both realisations), one seed."""
BITS = "deploy.word_bits=[10]"
"""Ten bits: where the direct and the coupled form differ most (docs/deployment.md)."""
PAPER = {
    "tables/quantization.md": "the paper table's\n",
    "tables/quantization.csv": "row\npaper\n",
    "figures/quantization.png": "not a png: the paper's figure\n",
}
"""The paper table's files, as a results dir would hold them beside a request's."""


def _quantize(results: Path, capsys, *extra: str) -> str:
    """``quantize`` of ``REQUEST`` in ``results``; its standard output."""
    from mu2e_ablate.cli import main

    assert main(["quantize", *REQUEST, f"results_dir={results}", *TINY, BITS, *extra]) == 0
    return capsys.readouterr().out


@pytest.fixture(scope="module")
def quantized(trained_rows, tmp_path_factory) -> Path:
    """A copy of ``trained_rows`` with the paper's files in place, and ``REQUEST`` quantized."""
    root = tmp_path_factory.mktemp("quantize") / "results"
    shutil.copytree(trained_rows, root)
    for name, text in PAPER.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    from mu2e_ablate.cli import main

    out = io.StringIO()  # capsys is the tests' own: a module fixture captures by hand
    with contextlib.redirect_stdout(out):
        code = main(["quantize", *REQUEST, f"results_dir={root}", *TINY, BITS])
    assert code == 0, out.getvalue()[-2000:]
    assert "1 to score" in out.getvalue()
    return root


def _subject(results: Path):
    """The request's one subject, and its PID+R (as ``quantize`` finds them)."""
    from mu2e_ablate.experiment.named_sweeps import requested_plan
    from mu2e_ablate.studies.robustness import _pidr_of, subjects_of

    request, plan = requested_plan([*REQUEST, f"results_dir={results}", *TINY, BITS])
    (subject,) = subjects_of(request, plan.distinct, str(results))
    return subject, _pidr_of([subject], False)[subject.run_id]["controller"]


def test_a_multirun_writes_its_own_tables_and_leaves_the_paper_tables_alone(quantized):
    for name, text in PAPER.items():
        assert (quantized / name).read_text() == text, name  # untouched
    for suffix in ("csv", "md", "tex", "json"):
        assert (quantized / "tables" / f"multirun_quantization.{suffix}").is_file()
    assert (quantized / "figures" / "multirun" / "quantization.png").is_file()
    provenance = json.loads((quantized / "tables" / "multirun_quantization.json").read_text())
    assert provenance["request"] == "multirun" and provenance["stem"] == "multirun_quantization"
    md = (quantized / "tables" / "multirun_quantization.md").read_text()
    assert f"Every word length: `tables/multirun_quantization.csv`. {REQUEST_FILES}" in md
    # docs/quantization.md is the paper's page as the generator writes it: the same note
    assert REQUEST_FILES in (Path(__file__).parents[1] / "docs" / "quantization.md").read_text()


def test_a_loss_of_one_seed_has_no_ci_and_says_so(quantized):
    md = (quantized / "tables" / "multirun_quantization.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| resonator |")]
    assert len(rows) == 7  # agent, ceiling, PID+R in two realisations; the PID in one
    assert "nan" not in md.lower()
    frame = pd.read_csv(quantized / "tables" / "multirun_quantization.csv")
    assert (frame["n_seeds"] == 1).all() and frame["loss_pct_ci_low"].isna().all()
    # 18 bits is not in the study: that column is "--" (nothing scored), not a CI
    assert all(row.split(" | ")[4] == "--" for row in rows), rows
    from mu2e_ablate.report.quantization import _loss_text

    assert _loss_text(0.0123, math.nan, math.nan) == f"+0.012 {NO_CI}"
    assert _loss_text(0.0123, 0.001, 0.02) == "+0.012 [+0.001, +0.020]"
    assert _loss_text(math.nan, math.nan, math.nan) == "--"


def test_a_one_seed_table_at_18_bits_prints_no_nan(quantized, capsys):
    """The table's own column at 18 bits, where the issue saw ``[+nan, +nan]``."""
    results = quantized.parent / "at18"
    shutil.copytree(quantized, results)
    out = _quantize(results, capsys, "deploy.word_bits=[18]")
    assert "nan" not in out.lower() and NO_CI in out  # the printed summary too
    md = (results / "tables" / "multirun_quantization.md").read_text()
    rows = [line for line in md.splitlines() if line.startswith("| resonator |")]
    assert len(rows) == 7 and "nan" not in md.lower()
    assert all(row.split(" | ")[4].endswith(f" {NO_CI}") for row in rows), rows


def test_the_coupled_entries_are_the_coupled_programs(quantized):
    """Each coupled entry is what a freshly built coupled plan scores on the record's
    held-out spills, and its cost is that plan's (two more multiplies per resonator than
    the direct form, docs/deployment.md): not the direct program under another name."""
    from mu2e_ablate.deploy.cost import step_cost
    from mu2e_ablate.deploy.emulate import FixedStep, closed_loop
    from mu2e_ablate.experiment.run import evaluation_sim
    from mu2e_ablate.sim import draw_disturbance
    from mu2e_ablate.studies.deployment import ranged, record_specs, word_lengths
    from mu2e_ablate.task.evaluate import heldout_episodes

    subject, pidr = _subject(quantized)
    deploy, sim = subject.run.deploy, evaluation_sim(subject.run)
    spec = record_specs(str(quantized), subject, pidr)["agent"]
    entry = json.loads(cache_path(quantized, subject.run_id, "agent").read_text())
    spills = draw_disturbance(
        sim, heldout_episodes([subject.seed], subject.record["eval_episodes"])
    )
    fresh = {}
    for realisation in ("direct", "coupled"):
        program = ranged(spec, realisation, sim, subject.seed, deploy.range_spills)
        trace = closed_loop(sim, spills, FixedStep(program.plan(word_lengths(deploy, 10))))
        fresh[realisation] = float(np.mean(trace.sdf(sim.fill_bins)))
        assert entry["cost"][realisation] == step_cost(program.plan(word_lengths(deploy))).to_json()
    assert entry["entries"]["coupled/10"] == fresh["coupled"]
    assert entry["entries"]["direct/10"] == fresh["direct"]
    assert fresh["coupled"] != fresh["direct"]  # the two forms round differently at 10 bits
    n_res = len(spec.to_json()["resonator_hz"])
    assert (
        entry["cost"]["coupled"]["multiplies"] == entry["cost"]["direct"]["multiplies"] + 2 * n_res
    )


def test_another_rounding_rescores_instead_of_serving_the_cached_entries(quantized, capsys):
    results = quantized.parent / "truncate"
    shutil.copytree(quantized, results)
    subject, _ = _subject(results)
    before = {
        kind: json.loads(cache_path(results, subject.run_id, kind).read_text())
        for kind in ("agent", "ceiling", "pid", "pidr")
    }
    out = _quantize(results, capsys, "deploy.rounding=truncate")
    assert "0 records scored before, 1 to score" in out
    assert all(e["key"]["settings"].get("rounding") == "half_up" for e in before.values())
    after = {
        kind: json.loads(cache_path(results, subject.run_id, kind).read_text()) for kind in before
    }
    assert all(e["key"]["settings"].get("rounding") == "truncate" for e in after.values())
    changed = [
        (kind, name)
        for kind in before
        for name, sdf in before[kind]["entries"].items()
        if after[kind]["entries"][name] != sdf
    ]
    assert changed, "every entry scored as before: truncation was never built"
    # and back: the entries of round-half-up are scored again, to the same numbers
    assert "1 to score" in _quantize(results, capsys)
    again = {
        kind: json.loads(cache_path(results, subject.run_id, kind).read_text())["entries"]
        for kind in before
    }
    assert again == {kind: e["entries"] for kind, e in before.items()}


def test_the_figure_marks_losses_at_or_below_zero():
    frame = pd.DataFrame(
        {
            "row": "r",
            "controller": "PID",
            "realisation": "direct",
            "word_bits": [10, 12, 14, 16],
            "loss_pct_mean": [0.5, 0.02, 0.0, -0.003],
            "loss_pct_ci_low": [0.4, 0.01, -0.001, -0.004],
            "loss_pct_ci_high": [0.6, 0.03, 0.001, -0.002],
        }
    )
    fig = loss_plot(frame)
    (ax,) = fig.axes
    marked = [ln for ln in ax.get_lines() if ln.get_marker() == "v" and len(ln.get_xdata())]
    assert len(marked) == 1
    assert list(marked[0].get_xdata()) == [14, 16]  # the zero and the negative loss
    assert list(marked[0].get_ydata()) == [LOSS_FLOOR_PCT] * 2
    (curve,) = [ln for ln in ax.get_lines() if ln.get_label() == "r (direct)"]
    assert curve.get_markevery() == [0, 1]  # round markers only on the losses above zero
    assert FLOOR_LABEL in [t.get_text() for t in ax.get_legend().get_texts()]
    assert "at or below 0" in FLOOR_LABEL
    # a panel whose losses are all above zero names no floor
    fig = loss_plot(frame.assign(loss_pct_mean=[0.5, 0.02, 0.01, 0.001]))
    texts = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert FLOOR_LABEL not in texts


def test_each_request_has_its_own_files():
    from mu2e_ablate.experiment.requests import PAPER_TABLE, TableRequest
    from mu2e_ablate.report.quantization import quantization_stem

    def stem(name: str) -> tuple[str, str | None]:
        return quantization_stem(TableRequest(name, (), None, 0))

    assert stem(PAPER_TABLE) == ("quantization", None)  # tables/quantization.*, figures/
    assert stem("alpha") == ("alpha_quantization", "alpha")  # as robustness names its own
    assert stem("multirun") == ("multirun_quantization", "multirun")  # -m: not the paper's
