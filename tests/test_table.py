"""The table from made-up records whose answers are worked out by hand: means, pairing by
seed, the tests against the reference row, Holm, missing and failed seeds, rows of the
request (a record serving two rows), and the code versions a table may mix."""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from budgets import run_keys
from scipy import stats

from mu2e_ablate.experiment.record_sets import load_records
from mu2e_ablate.experiment.records import RECORD_SCHEMA_VERSION, RecordError
from mu2e_ablate.experiment.requests import RowRequest, TableRequest
from mu2e_ablate.report.table import SHOWN, aggregate, write_tables
from mu2e_ablate.util.provenance import code_fingerprint


def rid(label: str, seed: int) -> str:
    return hashlib.sha256(f"{label}/{seed}".encode()).hexdigest()[:12]


def write_record(results: Path, run_id: str, seed: int, vs_pid: float, **extra) -> None:
    """A done record with ``vs_pid`` given; every other figure derived from it."""
    sdf_pid = 0.8
    sdf_agent = sdf_pid * (1 + vs_pid / 100)
    record = {
        "run_id": run_id,
        "schema_version": RECORD_SCHEMA_VERSION,
        "code_fingerprint": code_fingerprint(),
        "status": "done",
        "seed": seed,
        "policy": "pid",
        "reward": "ema",
        "alpha": 0.5,
        "algo": "ppo",
        "state": "pid_act",
        "features": ["P", "I", "D", "Act"],
        "group_id": "g",
        "sdf_agent": sdf_agent,
        "sdf_pid": sdf_pid,
        "sdf_pidr": 0.85,
        "sdf_noise": 0.6,
        "sdf_ceiling": 0.9,
        "vs_pid": vs_pid,
        "vs_noise": 100 * (sdf_agent - 0.6) / 0.6,
        "vs_pidr": 100 * (sdf_agent - 0.85) / 0.85,
        "vs_ceiling": 100 * (sdf_agent - 0.9) / 0.9,
        "headroom": 0.1,
        "headroom_captured": (sdf_agent - sdf_pid) / 0.1,
        **run_keys(),
        "timesteps": 1000,
        "train_seconds": 1.0,
        "versions": {"git_commit": "c0ffee"},
        "created": "2026-12-17T00:00:00+00:00",
        **extra,
    }
    path = results / "runs" / run_id / "record.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(record))


def row(label: str, seeds) -> RowRequest:
    return RowRequest(label, tuple(seeds), tuple(rid(label, s) for s in seeds), label)


REF = [1.0, 2.0, 4.0, 3.0]
"""The reference row's vs_pid on seeds 0..3 [%]."""
SHIFT = [0.5, 0.5, 0.9, 0.3]
"""Row ``b`` minus the reference, per seed [%]."""


@pytest.fixture
def results(tmp_path) -> Path:
    # Written in a scrambled seed order: pairing must go by seed, not by file order.
    for seed in (2, 0, 3, 1):
        write_record(tmp_path, rid("ref", seed), seed, REF[seed])
        write_record(tmp_path, rid("b", seed), seed, REF[seed] + SHIFT[seed])
    for seed in (0, 1, 2):  # seed 3 of row c is missing
        write_record(tmp_path, rid("c", seed), seed, REF[seed] - 1.0)
    return tmp_path


def request(**kwargs) -> TableRequest:
    rows = (row("b", range(4)), row("ref", range(4)), row("c", range(4)))
    return TableRequest("made_up", rows, reference="ref", paper_rows=1, **kwargs)


def test_means_pairing_by_seed_and_the_tests_against_the_reference(results):
    frame = aggregate(load_records(results, request()), request()).set_index("row")
    assert list(frame.index) == ["b", "ref", "c"]  # the request's order
    assert frame.loc["ref", "vs_pid_mean"] == pytest.approx(2.5)
    assert frame.loc["b", "vs_pid_mean"] == pytest.approx(2.5 + 0.55)
    assert frame.loc["b", "diff_vs_reference_mean"] == pytest.approx(0.55)
    assert frame.loc["b", "p_improve_vs_reference"] == 1.0
    # exact sign flip, n = 4, all differences positive: 2 of the 16 patterns reach |mean|
    assert frame.loc["b", "p_signflip_vs_reference"] == pytest.approx(2 / 16)
    # the textbook paired t: t = mean(d) / (sd(d) / sqrt(n)), n - 1 degrees of freedom
    d = np.array(SHIFT)
    t = d.mean() / (d.std(ddof=1) / math.sqrt(d.size))
    assert frame.loc["b", "p_vs_reference"] == pytest.approx(2 * stats.t.sf(t, d.size - 1))
    # row c: 1 % below the reference on each of the 3 seeds it has
    assert frame.loc["c", "diff_vs_reference_mean"] == pytest.approx(-1.0)
    assert frame.loc["c", "p_improve_vs_reference"] == 0.0
    assert frame.loc["c", "missing_seeds"] == "3" and frame.loc["c", "n_seeds"] == 3
    assert math.isnan(frame.loc["ref", "p_vs_reference"]) and bool(frame.loc["ref", "reference"])
    assert list(frame["beyond_paper"]) == [False, True, True]


def test_holm_over_the_rows_and_the_ci_of_a_row(results):
    frame = aggregate(load_records(results, request()), request()).set_index("row")
    p_b, p_c = frame.loc["b", "p_vs_reference"], frame.loc["c", "p_vs_reference"]
    low, high = sorted([p_b, p_c])
    # Holm with 2 tests: the smaller p times 2, the larger times 1 (but never below the first)
    adjusted = {low: min(1.0, 2 * low), high: min(1.0, max(2 * low, high))}
    assert frame.loc["b", "p_vs_reference_holm"] == pytest.approx(adjusted[p_b])
    assert frame.loc["c", "p_vs_reference_holm"] == pytest.approx(adjusted[p_c])
    # A 95 % CI of a mean of 4 seeds: around the mean, about +-1.96 sd / sqrt(n) wide
    values = np.array(REF) + np.array(SHIFT)
    half = 1.96 * values.std(ddof=1) / math.sqrt(values.size)
    lo, hi = frame.loc["b", "vs_pid_ci_low"], frame.loc["b", "vs_pid_ci_high"]
    assert lo < values.mean() < hi
    assert 0.5 * half < (hi - lo) / 2 < 2.0 * half


def test_a_failed_seed_is_named_and_a_record_may_serve_two_rows(results):
    failed = {"run_id": rid("c", 3), "schema_version": RECORD_SCHEMA_VERSION, "status": "failed"}
    path = results / "runs" / rid("c", 3) / "record.json"
    path.parent.mkdir(parents=True)
    path.write_text(json.dumps({**failed, "seed": 3, "error": "boom"}))
    twice = TableRequest(
        "made_up", (row("ref", range(4)), row("c", range(4)), row("ref", range(4))), "ref", 0
    )
    frame = aggregate(load_records(results, twice), twice)
    assert frame.loc[1, "failed_seeds"] == "3" and frame.loc[1, "missing_seeds"] == ""
    assert list(frame["n_seeds"]) == [4, 3, 4]


def test_records_of_two_code_versions_are_refused_unless_reuse_records(results, capsys):
    write_record(results, rid("c", 3), 3, 0.0, code_fingerprint="0123456789ab")
    with pytest.raises(RecordError, match="2 versions of the code.*reuse_records=true"):
        write_tables(results, request())
    assert not (results / "tables").exists()  # nothing written
    frame = write_tables(results, request(reuse_records=True))
    assert len(frame) == 3
    provenance = json.loads((results / "tables" / "made_up.json").read_text())
    assert set(provenance["code"]) == {code_fingerprint(), "0123456789ab"}
    assert provenance["reuse_records"] is True
    assert "mixes records of several code versions" in capsys.readouterr().out


def test_figures_draw_row_labels_as_typed(results, tmp_path, monkeypatch):
    """The forest plot's row labels, read back from the figure it saves: each row's label as
    typed with its seed count, top to bottom in the request's order beside that row's
    points. A ``$`` in a label would start matplotlib's mathtext (and crash on a lone one)."""
    from matplotlib import cbook

    from mu2e_ablate.report import figures

    saved = []
    real_save = figures.save_figure
    monkeypatch.setattr(
        figures, "save_figure", lambda fig, path: saved.append(fig) or real_save(fig, path)
    )
    typed = ["a$b_{c}", r"$\nope{x}$", "plain"]
    hostile = TableRequest(
        "made_up",
        tuple(
            RowRequest(label, tuple(range(4)), tuple(rid(src, s) for s in range(4)), "g")
            for label, src in zip(typed, ("ref", "b", "c"))
        ),
        reference="a$b_{c}",
        paper_rows=0,
    )
    frame = aggregate(load_records(results, hostile), hostile)
    written = figures.forest(frame, tmp_path / "figures" / "forest")
    assert any(p.suffix == ".png" and p.stat().st_size > 1000 for p in written)
    (fig,) = saved
    pid_axes, noise_axes = fig.axes
    assert pid_axes.get_xlabel() == "v.s. PID [%]" and noise_axes.get_xlabel() == "v.s. Noise [%]"
    ticks = sorted(zip(pid_axes.get_yticks(), pid_axes.get_yticklabels()), key=lambda t: -t[0])
    shown = [label.get_text() for _, label in ticks]  # top to bottom
    # drawn as plain text (no mathtext), which shows an escaped \$ as $: the label as typed
    assert not any(cbook.is_math_text(text) for text in shown)
    assert [text.replace(r"\$", "$") for text in shown] == [
        f"{t} (n={n})" for t, n in zip(typed, (4, 4, 3))
    ]
    # each label beside its own row's point: the mean vs_pid at the label's height
    points = {}
    for container in pid_axes.containers:  # one errorbar per row: its data line, then its caps
        x, y = container.lines[0].get_xdata(), container.lines[0].get_ydata()
        points[float(y[0])] = float(x[0])
    assert len(points) == len(typed)
    for (y, _), mean in zip(ticks, frame["vs_pid_mean"]):
        assert points[float(y)] == pytest.approx(mean)


def test_the_markdown_page_has_the_rows_in_order_and_says_where_it_came_from(results):
    write_tables(results, request())
    page = (results / "tables" / "made_up.md").read_text()
    rows = [line.split(" | ")[0].strip("| ") for line in page.splitlines() if line.startswith("| ")]
    assert rows == ["row", "b", "**ref**", "c"]  # the header, then the request's order
    assert "`c0ffee`" in page and code_fingerprint() in page  # the commit and code it came from
    # and the simulator its records were made on (the made-up records' config: the default's)
    assert page.splitlines()[0] == "# `made_up` on `sim=mu2e`: held-out SDF over setting seeds"
    assert "Missing seeds: c (3)." in page


MIXED = {0: 0.6, 1: -0.2, 2: 0.9, 3: 0.4}
"""Row ``m`` minus the reference, per seed [%]: of mixed sign, so P(improve) is 3/4."""


def test_the_paired_statistics_pair_by_seed_whatever_the_order_and_the_gaps(tmp_path):
    """Row ``m``'s seeds come in another order than the reference's, one of them (seed 5) the
    reference lacks, and the reference lacks nothing of ``m`` but row ``g`` misses seed 1:
    pairing by position would give other differences (and other statistics)."""
    for seed in range(4):
        write_record(tmp_path, rid("ref", seed), seed, REF[seed])
        write_record(tmp_path, rid("m", seed), seed, REF[seed] + MIXED[seed])
    write_record(tmp_path, rid("m", 5), 5, 50.0)  # no reference for seed 5: left out
    for seed in (0, 2, 3):  # seed 1 of row g is missing: its seeds 2 and 3 shift by position
        write_record(tmp_path, rid("g", seed), seed, REF[seed] + MIXED[seed])
    rows = (row("ref", range(4)), row("m", (3, 5, 1, 0, 2)), row("g", range(4)))
    req = TableRequest("made_up", rows, reference="ref", paper_rows=1)
    frame = aggregate(load_records(tmp_path, req), req).set_index("row")
    by_hand = {"m": [0, 1, 2, 3], "g": [0, 2, 3]}
    for label, seeds in by_hand.items():
        d = np.array([MIXED[s] for s in seeds])
        line = frame.loc[label]
        assert line["diff_vs_reference_mean"] == pytest.approx(d.mean())
        assert line["p_improve_vs_reference"] == pytest.approx(np.mean(d > 0))
        # the exact sign flip, counted by hand over the 2^n sign patterns
        patterns = [np.array(s) for s in itertools.product((-1.0, 1.0), repeat=d.size)]
        reach = sum(abs((s * d).mean()) >= abs(d.mean()) - 1e-12 for s in patterns)
        assert line["p_signflip_vs_reference"] == pytest.approx(reach / len(patterns))
        t = d.mean() / (d.std(ddof=1) / math.sqrt(d.size))
        assert line["p_vs_reference"] == pytest.approx(2 * stats.t.sf(abs(t), d.size - 1))
        # the difference's CI is the bootstrap of these differences: inside their range,
        # around their mean
        low, high = line["diff_vs_reference_ci_low"], line["diff_vs_reference_ci_high"]
        assert d.min() - 1e-9 <= low < d.mean() < high <= d.max() + 1e-9
    assert frame.loc["m", "p_improve_vs_reference"] == 0.75  # 3 of the 4 shared seeds
    assert frame.loc["g", "n_seeds"] == 3 and frame.loc["g", "missing_seeds"] == "1"


ABOVE = [14.0, 11.0, 15.0, 13.0]
"""vs_pid per seed [%] of a row above its ceiling (SDF 0.9, vs_pid 12.5 %) in the mean over
seeds, though one seed (11 %) is below it."""
BELOW = [12.0, 10.0, 13.0, 11.0]
"""... and of a row below it in the mean, though one seed (13 %) is above."""


def test_a_row_above_its_ceiling_is_flagged_from_its_records_and_marked(tmp_path):
    for seed in range(4):
        write_record(tmp_path, rid("above", seed), seed, ABOVE[seed])
        write_record(tmp_path, rid("below", seed), seed, BELOW[seed])
    req = TableRequest(
        "made_up", (row("below", range(4)), row("above", range(4))), "below", paper_rows=2
    )
    frame = write_tables(tmp_path, req).set_index("row")
    # from the records: each one's vs_ceiling = 100 (SDF_agent - SDF_ceiling) / SDF_ceiling
    records = {r["run_id"]: r for r in load_records(tmp_path, req).done.values()}
    for label in ("above", "below"):
        vs_ceiling = [records[rid(label, s)]["vs_ceiling"] for s in range(4)]
        assert min(vs_ceiling) < 0 < max(vs_ceiling)  # seeds on both sides of the ceiling
        assert frame.loc[label, "vs_ceiling_mean"] == pytest.approx(np.mean(vs_ceiling))
        assert bool(frame.loc[label, "beats_ceiling"]) is bool(np.mean(vs_ceiling) > 0)
    assert bool(frame.loc["above", "beats_ceiling"]) and not frame.loc["below", "beats_ceiling"]
    # the mark on the headroom captured, in the Markdown and LaTeX tables: the row above only
    md = {
        line.split(" | ")[0].strip("| *"): line
        for line in (tmp_path / "tables" / "made_up.md").read_text().splitlines()
        if line.startswith("| ")
    }
    assert " * |" in md["above"] and " * |" not in md["below"]
    tex = (tmp_path / "tables" / "made_up.tex").read_text()
    assert tex.count(r"\%^{*}$") == 1


def test_write_tables_writes_four_files_and_prints_the_table_its_code_and_gaps(tmp_path, capsys):
    from mu2e_ablate.report.latex import to_latex

    machines = [{"cpu": "CPU B", "cpus": 2}, {"cpu": "CPU A"}, {"cpus": 4}, None]
    for seed in range(2):
        write_record(
            tmp_path, rid("ref", seed), seed, REF[seed], provenance=machines[0], group_id="ref"
        )
        write_record(
            tmp_path, rid("b", seed), seed, REF[seed] + SHIFT[seed], group_id="b",
            provenance=machines[1 + seed], versions={"git_commit": ["c0ffee", "beef"][seed]},
            features=["P", "I", "D", "Res"],
        )  # fmt: skip
    # row c: seed 0 of other code and no provenance, 1 failed, 2 unreadable, 3 failed silently
    write_record(tmp_path, rid("c", 0), 0, 0.25, code_fingerprint="0ld", provenance=None)
    for seed, error in ((1, {"error": "boom"}), (3, {})):
        failed = {"run_id": rid("c", seed), "schema_version": RECORD_SCHEMA_VERSION}
        path = tmp_path / "runs" / rid("c", seed) / "record.json"
        path.parent.mkdir(parents=True)
        path.write_text(json.dumps({**failed, "status": "failed", "seed": seed, **error}))
    (tmp_path / "runs" / rid("c", 2)).mkdir()
    (tmp_path / "runs" / rid("c", 2) / "record.json").write_text("{")
    rows = (row("b", range(2)), row("ref", range(2)), row("c", range(4)))
    # one code version, mixing allowed: nothing mixed to say
    write_tables(tmp_path, TableRequest("two", rows[:2], "ref", 1, reuse_records=True))
    assert "mixes" not in capsys.readouterr().out
    req = TableRequest("made_up", rows, reference="ref", paper_rows=1, reuse_records=True)
    frame = write_tables(tmp_path, req)
    out = tmp_path / "tables"
    csv = pd.read_csv(out / "made_up.csv", keep_default_na=False)
    assert list(csv.columns) == list(frame.columns)  # no index column
    assert list(csv["row"]) == ["b", "ref", "c"]
    tex = (out / "made_up.tex").read_text()
    features = {"b": ["P", "I", "D", "Res"], "ref": ["P", "I", "D", "Act"]}
    assert tex == to_latex(frame, features) and "P, I, D, R" in tex  # the records' features
    text = (out / "made_up.json").read_text()
    provenance = json.loads(text)
    assert text == json.dumps(provenance, indent=2) + "\n"
    assert provenance["request"] == "made_up" and provenance["reference"] == "ref"
    assert provenance["rows"] == ["b", "ref", "c"] and provenance["reuse_records"] is True
    assert provenance["current_code"] == code_fingerprint()
    assert provenance["code"] == {
        code_fingerprint(): {"commits": ["c0ffee", "beef"], "runs": 4},
        "0ld": {"commits": ["c0ffee"], "runs": 1},
    }
    # each machine once, '?' for what its record does not say; none without provenance
    assert provenance["machines"] == ["?, 4 cores", "CPU A, ? cores", "CPU B, 2 cores"]
    printed = capsys.readouterr().out.splitlines()
    header = printed[0].split()
    assert header == list(SHOWN)  # the shown columns, no index before them
    ref_line = printed[2].split()
    assert ref_line[:3] == ["ref", "2", f"{np.mean(REF[:2]):.3f}"]  # 3 decimals
    current = f"code {code_fingerprint()} (the current code): 4 runs, commit c0ffee, beef"
    assert current in printed and "code 0ld: 1 runs, commit c0ffee" in printed
    assert "reuse_records=true: this table mixes records of several code versions" in printed
    assert "missing: row c seeds 2" in printed
    unreadable = [line for line in printed if line.startswith("unreadable (counts as missing): ")]
    assert len(unreadable) == 1 and rid("c", 2) in unreadable[0]
    assert f"failed: run {rid('c', 1)} seed 1: boom" in printed
    assert f"failed: run {rid('c', 3)} seed 3: ?" in printed
    assert printed[-1] == f"wrote {out / 'made_up'}.{{csv,tex,json,md}}"


def _described(results: Path) -> TableRequest:
    """Rows ``d`` (seeds 0, 2, 3 done of 0..5; 1 and 5 failed, 4 missing) and ``empty``."""
    for seed, vs in ((0, 0.5), (2, 0.0), (3, -0.2)):
        write_record(
            results, rid("d", seed), seed, REF[seed] + vs,
            policy="nn", reward="sum", alpha=None, algo="sac", state="pid_res",
            sdf_pidr=0.8 + 0.01 * seed, sdf_ceiling=0.9 + 0.02 * seed,
        )  # fmt: skip
    for seed in (1, 5):
        failed = results / "runs" / rid("d", seed) / "record.json"
        failed.parent.mkdir(parents=True)
        failed.write_text(
            json.dumps(
                {
                    "run_id": rid("d", seed),
                    "schema_version": RECORD_SCHEMA_VERSION,
                    "status": "failed",
                }
            )
        )
    rows = (row("d", range(6)), row("ref", range(4)), row("empty", range(2)))
    return TableRequest("made_up", rows, reference="ref", paper_rows=1)


def test_each_line_describes_its_row_and_its_seeds_from_its_records(results):
    req = _described(results)
    with warnings.catch_warnings():  # a row of no record is NaN, not a numpy warning
        warnings.simplefilter("error")
        frame = aggregate(load_records(results, req), req).set_index("row")
    d, empty = frame.loc["d"], frame.loc["empty"]
    assert (d["policy"], d["reward"], d["algo"], d["state"]) == ("nn", "sum", "sac", "pid_res")
    assert pd.isna(d["alpha"])
    assert frame.loc["ref", "policy"] == "pid" and frame.loc["ref", "alpha"] == 0.5
    assert (d["seeds"], d["failed_seeds"], d["missing_seeds"]) == ("0 2 3", "1 5", "4")
    assert (empty["seeds"], empty["missing_seeds"], empty["n_seeds"]) == ("", "0 1", 0)
    assert pd.isna(empty["policy"]) and empty["timesteps"] == 0
    assert d["timesteps"] == 1000  # the records' mean
    assert d["p_vs_reference_holm"] > 0.05 and not d["significant_vs_reference"]
    assert d["run_ids"] == " ".join(rid("d", s) for s in (0, 2, 3))
    # the row's SDFs averaged over its seeds, the IQM of its vs_pid (3 values: the middle
    # half is the median's neighbourhood, scipy's trim_mean cuts none of 3 at 25 %)
    assert d["sdf_pidr_mean"] == pytest.approx(0.8 + 0.01 * (0 + 2 + 3) / 3)
    assert d["sdf_ceiling_mean"] == pytest.approx(0.9 + 0.02 * (0 + 2 + 3) / 3)
    assert d["sdf_pid_mean"] == pytest.approx(0.8) and d["sdf_noise_mean"] == pytest.approx(0.6)
    vs = [REF[0] + 0.5, REF[2], REF[3] - 0.2]
    assert d["vs_pid_iqm"] == pytest.approx(stats.trim_mean(vs, 0.25))
    assert d["sdf_agent_mean"] == pytest.approx(np.mean([0.8 * (1 + v / 100) for v in vs]))
    assert all(math.isnan(empty[f"{k}_mean"]) for k in ("sdf_agent", "vs_pid", "headroom"))
    # P(improve) counts a seed equal to the reference's as no improvement: 1 of 3
    assert d["p_improve_vs_reference"] == pytest.approx(1 / 3)
    # every column is one of the table's, none left out or misnamed (the CSV's header)
    from mu2e_ablate.experiment.records import COMPARISON_KEYS, SDF_KEYS

    described = ["row", "policy", "reward", "alpha", "algo", "state", "n_seeds"]
    metrics = [f"{m}_{s}" for m in COMPARISON_KEYS for s in ("mean", "ci_low", "ci_high")]
    versus = [
        "p_vs_reference", "p_vs_reference_holm", "significant_vs_reference",
        "diff_vs_reference_mean", "diff_vs_reference_ci_low", "diff_vs_reference_ci_high",
        "p_signflip_vs_reference", "p_improve_vs_reference",
    ]  # fmt: skip
    rest = ["seeds", "missing_seeds", "failed_seeds", "beats_ceiling", "timesteps"]
    rest += ["group_id", "reference", "beyond_paper", "run_ids", "vs_pid_iqm"]
    columns = described + metrics + [f"{k}_mean" for k in SDF_KEYS] + versus + rest
    assert sorted(frame.reset_index().columns) == sorted(columns)
    assert frame.loc["ref", ["diff_vs_reference_mean", "p_signflip_vs_reference"]].isna().all()


def test_a_table_of_no_done_record_says_what_was_found(results):
    req = _described(results)
    nothing = TableRequest("made_up", (row("empty", range(2)),), reference=None, paper_rows=1)
    with pytest.raises(RecordError) as err:
        aggregate(load_records(results, nothing), nothing)
    assert str(err.value) == (
        "no done run records of made_up to aggregate (0 failed): run the sweep first "
        "(mu2e-ablate sweep made_up)"
    )
    (results / "runs" / rid("empty", 0)).mkdir()
    (results / "runs" / rid("empty", 0) / "record.json").write_text("{not json")
    records = load_records(results, nothing)
    assert len(records.corrupt) == 1
    with pytest.raises(RecordError) as err:
        aggregate(records, nothing)
    assert f"(0 failed; unreadable: {records.corrupt[0]}): run the sweep" in str(err.value)
    (results / "runs" / rid("empty", 1)).mkdir()
    (results / "runs" / rid("empty", 1) / "record.json").write_text("[]")
    records = load_records(results, nothing)
    with pytest.raises(RecordError) as err:
        aggregate(records, nothing)
    assert f"unreadable: {records.corrupt[0]} | {records.corrupt[1]})" in str(err.value)
    # a -m table's request is named multirun: rerun the command, there is no sweep file
    multirun = TableRequest("multirun", (row("empty", range(2)),), reference=None, paper_rows=1)
    with pytest.raises(RecordError) as err:
        aggregate(load_records(results, multirun), multirun)
    assert str(err.value).endswith("): rerun the same -m command")
    assert req.rows  # the other rows' records are there, just not in this request


def test_a_row_at_its_ceiling_is_not_above_it(tmp_path):
    for seed in range(2):  # vs_ceiling exactly 0 on both seeds: level with it, not above
        write_record(tmp_path, rid("at", seed), seed, 1.0, vs_ceiling=0.0)
        write_record(tmp_path, rid("above", seed), seed, 1.0, vs_ceiling=0.5 * seed)
    req = TableRequest("ceil", (row("at", range(2)), row("above", range(2))), None, 2)
    frame = aggregate(load_records(tmp_path, req), req).set_index("row")
    assert frame.loc["at", "vs_ceiling_mean"] == 0.0
    assert not frame.loc["at", "beats_ceiling"] and frame.loc["above", "beats_ceiling"]


def test_holm_and_significance_stand_right_after_the_row_test(results):
    frame = aggregate(load_records(results, request()), request())
    columns = list(frame.columns)
    at = columns.index("p_vs_reference")
    assert columns[at + 1 : at + 3] == ["p_vs_reference_holm", "significant_vs_reference"]
    by_row = frame.set_index("row")
    # b: p = 0.02 (t = 4.4 on 3 dof), c: 1 % below on every seed (p = 0); Holm keeps both
    # under 0.05; the reference row has no test
    assert by_row["p_vs_reference_holm"]["b"] < 0.05 and by_row["p_vs_reference_holm"]["c"] < 0.05
    assert by_row["significant_vs_reference"].to_dict() == {"b": True, "ref": False, "c": True}


CSV_HEADER = [
    "row", "policy", "reward", "alpha", "algo", "state", "n_seeds",
    "vs_pid_mean", "vs_pid_ci_low", "vs_pid_ci_high",
    "vs_noise_mean", "vs_noise_ci_low", "vs_noise_ci_high",
    "vs_pidr_mean", "vs_pidr_ci_low", "vs_pidr_ci_high",
    "vs_ceiling_mean", "vs_ceiling_ci_low", "vs_ceiling_ci_high",
    "headroom_mean", "headroom_ci_low", "headroom_ci_high",
    "headroom_captured_mean", "headroom_captured_ci_low", "headroom_captured_ci_high",
    "vs_pid_iqm",
    "sdf_agent_mean", "sdf_pid_mean", "sdf_pidr_mean", "sdf_noise_mean", "sdf_ceiling_mean",
    "p_vs_reference", "p_vs_reference_holm", "significant_vs_reference",
    "diff_vs_reference_mean", "diff_vs_reference_ci_low", "diff_vs_reference_ci_high",
    "p_signflip_vs_reference", "p_improve_vs_reference",
    "seeds", "missing_seeds", "failed_seeds",
    "beats_ceiling", "timesteps", "group_id", "reference", "beyond_paper", "run_ids",
]  # fmt: skip
"""The CSV's columns in their order: what a script reading ``tables/<stem>.csv`` by position
(or a spreadsheet) relies on. A new column goes here on purpose, never by accident."""


def _csv_lines(path: Path) -> tuple[list[str], dict[str, dict[str, str]]]:
    """The header of a table's CSV and its lines by row label, as ``csv.reader`` reads them."""
    import csv

    with open(path, newline="") as handle:
        header, *lines = list(csv.reader(handle))
    return header, {line[0]: dict(zip(header, line)) for line in lines}


def test_the_csv_columns_are_pinned_and_each_ci_is_its_low_then_its_high_bound(results):
    """The header row, exactly; and per row and metric whose seeds differ (every comparison
    but the constant headroom, the paired difference of row b), the CI columns hold the
    lower bound, then the upper one, around the mean: low < mean < high."""
    write_tables(results, request())
    header, lines = _csv_lines(results / "tables" / "made_up.csv")
    assert header == CSV_HEADER
    varying = ["vs_pid", "vs_noise", "vs_pidr", "vs_ceiling", "headroom_captured"]
    checked = [(label, metric) for label in ("b", "ref", "c") for metric in varying]
    for label, metric in [*checked, ("b", "diff_vs_reference")]:
        low, mean, high = (
            float(lines[label][f"{metric}_{k}"]) for k in ("ci_low", "mean", "ci_high")
        )
        assert low < mean < high, (label, metric, low, mean, high)
    for label in ("b", "ref", "c"):  # the same headroom on every seed: a CI of no width
        assert float(lines[label]["headroom_ci_low"]) == pytest.approx(0.1)
        assert float(lines[label]["headroom_ci_high"]) == pytest.approx(0.1)


def test_a_record_without_headroom_captured_is_left_out_of_its_mean(tmp_path):
    """A run with no ceiling headroom to capture (``headroom_captured: null``) is dropped from
    that column's mean and CI, not counted as 0; the other columns still count its seed."""
    captured = {0: 0.2, 1: 0.4, 2: None}
    for seed, value in captured.items():
        write_record(tmp_path, rid("r", seed), seed, REF[seed], headroom_captured=value)
    req = TableRequest("captured", (row("r", range(3)),), reference=None, paper_rows=0)
    write_tables(tmp_path, req)
    _, lines = _csv_lines(tmp_path / "tables" / "captured.csv")
    line = lines["r"]
    assert line["n_seeds"] == "3" and float(line["vs_pid_mean"]) == pytest.approx(np.mean(REF[:3]))
    assert float(line["headroom_captured_mean"]) == pytest.approx(0.3)
    low, high = float(line["headroom_captured_ci_low"]), float(line["headroom_captured_ci_high"])
    assert 0.2 <= low < 0.3 < high <= 0.4  # a bootstrap over the two values it has


@pytest.mark.parametrize("content", ["", "# a sweep of nothing yet\n\n# (comments only)\n"])
def test_a_blank_sweep_file_labels_its_row_by_the_sweep_s_name(tmp_path, content):
    """A blank named sweep (empty, or comments only) runs one row of the command line's
    overrides: its label is the sweep's name, not the whole override list with
    ``results_dir``; a ``reference:`` may name it, and any other is refused naming it."""
    from budgets import TINY, fake_record

    from mu2e_ablate.config.bounds import ConfigError
    from mu2e_ablate.experiment.named_sweeps import requested_table

    sweep = tmp_path / "mine.yaml"
    sweep.write_text(content)
    results = tmp_path / "results"
    args = [str(sweep), f"results_dir={results}", "seed=0,1", *TINY]
    req, _ = requested_table(args)
    assert [r.label for r in req.rows] == ["mine"] and req.rows[0].seeds == (0, 1)
    for seed, run in zip(req.rows[0].seeds, req.rows[0].run_ids):
        fake_record(results, run, seed)
    write_tables(results, req)
    _, lines = _csv_lines(results / "tables" / "mine.csv")
    assert list(lines) == ["mine"]
    for suffix in ("csv", "tex", "md", "json"):
        assert str(results) not in (results / "tables" / f"mine.{suffix}").read_text()
    sweep.write_text(content + "reference: mine\n")
    assert requested_table(args)[0].reference == "mine"
    sweep.write_text(content + "reference: other\n")
    with pytest.raises(ConfigError, match=r"reference row 'other' is not a row .*\['mine'\]"):
        requested_table(args)
