"""The ablation table's LaTeX compiles with pdflatex, whatever strings the records hold."""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

import pandas as pd
import pytest
from budgets import compile_latex

from mu2e_ablate.report.latex import latex_escape, to_latex

HOSTILE = r"a_b & c% $d \e #f {g} ~h ^i"
NAN = math.nan


def _row(row: str, group_id: str, **overrides: object) -> dict[str, object]:
    base: dict[str, object] = {
        "row": row,
        "group_id": group_id,
        "policy": "mlp",
        "reward": "sum",
        "alpha": NAN,
        "algo": "ppo",
        "state": "Over1",
        "n_seeds": 3,
        "vs_pid_mean": 1.5,
        "vs_pid_ci_low": 0.5,
        "vs_pid_ci_high": 2.5,
        "vs_pidr_mean": -0.25,
        "vs_pidr_ci_low": NAN,
        "vs_pidr_ci_high": NAN,
        "vs_ceiling_mean": NAN,
        "vs_ceiling_ci_low": NAN,
        "vs_ceiling_ci_high": NAN,
        "headroom_ci_low": NAN,
        "headroom_captured_mean": NAN,
        "vs_noise_mean": 3.0,
        "vs_noise_ci_low": 2.0,
        "vs_noise_ci_high": 4.0,
        "significant_vs_reference": False,
        "reference": False,
        "beyond_paper": False,
    }
    return {**base, **overrides}


def _frame() -> pd.DataFrame:
    """A paper row, the bold headline and a row beyond the paper, hostile strings throughout."""
    return pd.DataFrame(
        [
            _row("a_row & %1", "g1", policy=HOSTILE, significant_vs_reference=True),
            _row("headline", "g2", algo=HOSTILE, reward="ema", alpha=0.5, reference=True),
            _row(
                "beyond_#",
                "g3",
                policy="res_net",
                algo="bptt",
                state=HOSTILE,
                reward=None,
                vs_ceiling_mean=-2.0,
                vs_ceiling_ci_low=-3.0,
                vs_ceiling_ci_high=-1.0,
                headroom_ci_low=0.1,
                headroom_captured_mean=0.4,
                beyond_paper=True,
            ),
        ]
    )


FEATURES = {"g1": ["Over1", "Res", "x_y"], "g2": [HOSTILE, "Over1"]}


def _pdflatex() -> str:
    """The pdflatex binary; CI (``MU2E_REQUIRE_ENGINES=1``) fails without it, elsewhere skips."""
    found = shutil.which("pdflatex")
    if found is None:
        if os.environ.get("MU2E_REQUIRE_ENGINES") == "1":
            pytest.fail("pdflatex is required in CI (.ci/run installs texlive-latex-base)")
        pytest.skip("pdflatex is not installed (.ci/run installs texlive-latex-base)")
    return found


def test_latex_escape_each_special() -> None:
    assert latex_escape("\\") == r"\textbackslash{}"
    assert latex_escape("~^") == r"\textasciitilde{}\textasciicircum{}"
    assert latex_escape("&%$#_{}") == r"\&\%\$\#\_\{\}"
    assert latex_escape("plain Over-1") == "plain Over-1"
    assert latex_escape("<|>") == r"\textless{}\textbar{}\textgreater{}"  # OT1 misprints them
    # a line break, a blank line (a paragraph's end: an error in a cell), any control: a space
    assert latex_escape("a\nb\n\nc\r\x00d\te") == "a b  c  d e"


def test_table_escapes_record_strings() -> None:
    tex = to_latex(_frame(), FEATURES)
    escaped_upper = latex_escape(HOSTILE.upper())
    assert escaped_upper in tex  # policy of row 1 and algo of the headline
    assert latex_escape(HOSTILE) in tex  # feature name of g2 and the state of g3
    assert r"Over-1, R, x\_y" in tex
    assert r"\textbf{" + escaped_upper + "}" in tex  # the headline's algo, in bold
    assert "a_b" not in tex and "A_B" not in tex


def test_only_the_reference_row_is_bold_and_the_dagger_marks_significant_rows() -> None:
    tex = to_latex(_frame(), FEATURES)
    body = [line for line in tex.splitlines() if line.endswith(r"\\") and "&" in line][1:]
    assert [r"\textbf" in line for line in body] == [False, True, False]
    assert tex.count(r"$^\dagger$") == 1 + 1  # one row + the footnote


def test_table_compiles_with_pdflatex(tmp_path: Path) -> None:
    done = compile_latex(to_latex(_frame(), FEATURES), tmp_path)
    assert done.returncode == 0, done.stdout[-3000:]
    assert (tmp_path / "table.pdf").stat().st_size > 0


def _body(tex: str) -> list[str]:
    """The table's lines between the header and the bottom rule, rules included."""
    lines = tex.splitlines()
    return lines[lines.index(r"\midrule") : lines.index(r"\bottomrule")]


def test_rows_labelled_by_overrides_are_told_apart_and_ruled_once() -> None:
    """A ``-m`` table of one experiment run under two configs (every row beyond the paper):
    the rows' axes are the same, so only the label column tells them apart; no second
    ``\\midrule`` under the header's."""
    frame = pd.DataFrame(
        [_row(f"train.timesteps={n}", "g1", beyond_paper=True) for n in (1000, 2000)]
    )
    tex = to_latex(frame, FEATURES)
    body = _body(tex)
    assert body.count(r"\midrule") == 1 and body[0] == r"\midrule", body
    rows = body[1:]
    assert [row.split(" & ")[0] for row in rows] == ["train.timesteps=1000", "train.timesteps=2000"]
    assert rows[0].split(" & ", 1)[1] == rows[1].split(" & ", 1)[1]  # the label alone differs
    assert "second midrule" not in tex
    header = tex.splitlines()[2]
    assert header.startswith("Row & v.s. PID") and header.count("&") == rows[1].count("&")


def test_paper_rows_then_rows_beyond_it_have_one_rule_between() -> None:
    body = _body(to_latex(_frame(), FEATURES))
    assert [i for i, line in enumerate(body) if line == r"\midrule"] == [0, 3]
    assert body[4].startswith(r"beyond\_\# & ")
    assert "second midrule" in to_latex(_frame(), FEATURES)


def test_a_table_of_rows_labelled_by_overrides_has_its_labels(tmp_path: Path) -> None:
    """End to end: the table of a ``-m`` sweep over a config key, from its records."""
    from budgets import fake_record

    from mu2e_ablate.experiment.named_sweeps import requested_table
    from mu2e_ablate.report.table import write_tables

    args = ["-m", "experiment=headline", "seed=0", "eval.episodes=4,8", f"results_dir={tmp_path}"]
    request, _ = requested_table(args)
    for row in request.rows:
        fake_record(tmp_path, row.run_ids[0], 0)
    write_tables(tmp_path, request)
    body = _body((tmp_path / "tables" / "ablation.tex").read_text())
    assert body.count(r"\midrule") == 1
    assert [line.split(" & ")[0] for line in body[1:]] == ["eval.episodes=4", "eval.episodes=8"]


def _reward_cells(tex: str) -> list[str]:
    """The Reward Func. column of each body row."""
    return [line.split(" & ")[7] for line in _body(tex) if " & " in line]


def test_every_reward_is_named_by_one_rule() -> None:
    """Its name in capitals, a minus where it is minus a penalty, its alpha in parentheses:
    the SDF reward (ARS, PPO-SDF) reads SDF, not ``sdf``, beside -EMA(alpha) and -SUM."""
    rewards = [("ema", 0.5), ("sum", NAN), ("sdf", None), (None, None), ("new_one", NAN)]
    frame = pd.DataFrame(
        [_row(f"r{i}", "g1", reward=r, alpha=a) for i, (r, a) in enumerate(rewards)]
    )
    assert _reward_cells(to_latex(frame, FEATURES)) == [
        r"$-$EMA($\alpha=0.5$)",
        r"$-$SUM",
        "SDF",
        "--",
        r"NEW\_ONE",
    ]
