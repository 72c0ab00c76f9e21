"""The ablation table as LaTeX (booktabs), in the paper's layout plus the row's label and the
PID+R, ceiling and headroom columns.

The label column names each row as the table request does (the experiment, or the overrides
that differ): two rows whose axes are the same (a config edit between two runs of one
experiment, ARS from the PID and from zero) are told apart by it. Every option of an axis is
named by one rule: its name in capitals, the reward's parameter in parentheses and a minus
sign where the reward is minus a penalty (``_reward_name``)."""

from __future__ import annotations

import json
import math

import pandas as pd

# LaTeX's special characters in text mode and what prints each one literally. Applied in one
# pass (str.translate), so the backslashes and braces of a replacement are not escaped again.
# A line break or any other control character is a space: two newlines would end the
# paragraph inside a tabular cell (an error), and the default font encoding (OT1) prints
# < > | as other glyphs, so they are named.
_LATEX_SPECIALS = str.maketrans(
    {
        "\\": r"\textbackslash{}",
        "~": r"\textasciitilde{}",
        "^": r"\textasciicircum{}",
        "<": r"\textless{}",
        ">": r"\textgreater{}",
        "|": r"\textbar{}",
        **{c: "\\" + c for c in "&%$#_{}"},
        **{chr(c): " " for c in (*range(0x20), 0x7F)},
    }
)


def latex_escape(text: str) -> str:
    """``text`` as LaTeX that prints it literally: a policy, algorithm or feature name from the
    records can hold any character, and one ``_`` or ``&`` would break the whole table."""
    return str(text).translate(_LATEX_SPECIALS)


def ci_cell(mean: float, low: float, high: float, bold: bool) -> str:
    if not math.isfinite(mean):
        return "--"
    value = f"{mean:+.2f}"
    ci = f"[{low:+.2f}, {high:+.2f}]" if math.isfinite(low) and math.isfinite(high) else ""
    body = rf"\textbf{{{value}}}" if bold else value
    return f"${body}$" + (rf" {{\scriptsize ${ci}$}}" if ci else "")


def _captured(captured: float, headroom_ci_low: float, beats_ceiling: bool = False) -> str:
    """Headroom captured in %, or ``--`` where it means nothing: no ceiling, or a headroom
    whose CI reaches 0 or below (a ratio over ~0 or a negative headroom). An agent above
    its ceiling is marked (``*``): that ceiling has not converged."""
    if not (math.isfinite(captured) and math.isfinite(headroom_ci_low)) or headroom_ci_low <= 0:
        return "--"
    return f"${100 * captured:.0f}\\%" + ("^{*}$" if beats_ceiling else "$")


def _state_name(features: str | list[str]) -> str:
    """Display name of a state: its features, ``Over1`` as the paper's Over-1, ``Res`` as R."""
    names = json.loads(features) if isinstance(features, str) else features
    return ", ".join(latex_escape({"Over1": "Over-1", "Res": "R"}.get(n, n)) for n in names)


PENALTY_REWARDS = ("ema", "sum")
"""The rewards that are minus a penalty (``task.rewards``: -EMA_t, minus the running sum of
|e|); the others (``sdf``, the spill's SDF) are the quantity itself."""


def _reward_name(reward: object, alpha: object) -> str:
    """A reward by the rule of every option: its name in capitals, ``$-$`` before it where it
    is minus a penalty, its weight alpha in parentheses where it has one: ``-EMA(alpha=0.5)``,
    ``-SUM``, ``SDF``; ``--`` for none (BPTT rows)."""
    if reward is None or (isinstance(reward, float) and math.isnan(reward)):
        return "--"
    sign = "$-$" if reward in PENALTY_REWARDS else ""
    weight = ""
    if isinstance(alpha, int | float) and not isinstance(alpha, bool) and math.isfinite(alpha):
        weight = rf"($\alpha={alpha:g}$)"
    return sign + latex_escape(str(reward).upper()) + weight


def _significant(r: pd.Series) -> bool:
    """The row's dagger flag (Holm-adjusted test against the reference row); a missing or
    NaN flag is no dagger."""
    flag = r.get("significant_vs_reference", False)
    return False if pd.isna(flag) else bool(flag)


def to_latex(frame: pd.DataFrame, features: dict[str, list[str]] | None = None) -> str:
    """Booktabs table in the paper's layout plus the row's label and the PID+R, ceiling and
    headroom columns; the reference row (the paper's headline) in bold; rows beyond the paper
    after a midrule (none when every row is: a ``-m`` table); dagger = Holm-adjusted paired
    t-test against the reference row, p < 0.05."""
    features = features or {}
    lines = [
        r"\begin{tabular}{llllllllll}",
        r"\toprule",
        r"Row & v.s. PID (\%) & v.s. PID+R (\%) & v.s. ceiling (\%) & headroom captured & "
        r"v.s. Noise (\%) & Policy Network & Reward Func. & Algorithm & State \\",
        r"\midrule",
    ]
    beyond_started, second_rule, body = False, False, 0
    for _, r in frame.iterrows():
        if bool(r.get("beyond_paper", False)) and not beyond_started:
            if body:  # below paper rows; right under the header it would be a second rule
                lines.append(r"\midrule")
                second_rule = True
            beyond_started = True
        body += 1
        bold = bool(r.get("reference", False))
        reward = _reward_name(r["reward"], r["alpha"])
        dagger = r"$^\dagger$" if _significant(r) else ""
        captured = r["headroom_captured_mean"]
        cells = [
            latex_escape(str(r["row"])),
            ci_cell(r["vs_pid_mean"], r["vs_pid_ci_low"], r["vs_pid_ci_high"], bold) + dagger,
            ci_cell(r["vs_pidr_mean"], r["vs_pidr_ci_low"], r["vs_pidr_ci_high"], bold),
            ci_cell(r["vs_ceiling_mean"], r["vs_ceiling_ci_low"], r["vs_ceiling_ci_high"], bold),
            _captured(captured, r["headroom_ci_low"], bool(r.get("beats_ceiling", False))),
            ci_cell(r["vs_noise_mean"], r["vs_noise_ci_low"], r["vs_noise_ci_high"], bold),
            latex_escape(str(r["policy"]).upper()),
            reward,
            latex_escape(str(r["algo"]).upper()),
            _state_name(features.get(r["group_id"], [str(r["state"])])),
        ]
        if bold:
            cells[0] = rf"\textbf{{{cells[0]}}}"
            cells[6:] = [rf"\textbf{{{c}}}" for c in cells[6:]]
        lines.append(" & ".join(cells) + r" \\")
    n = int(frame["n_seeds"].max()) if len(frame) else 0
    lines += [
        r"\bottomrule",
        r"\end{tabular}",
        rf"% mean over up to {n} setting seeds, 95\% bootstrap CI in brackets; ceiling = BPTT on the",
        r"% row's own actor and seed; headroom captured = (SDF_agent - SDF_PID) / (SDF_ceiling - SDF_PID),",
        r"% -- where the headroom's CI reaches 0 or below; * an agent above its ceiling (not converged).",
        r"% $^\dagger$: paired t-test against the reference row (bold), Holm-adjusted p < 0.05.",
    ]
    if second_rule:
        lines.append(
            r"% Rows below the second midrule go beyond the paper (resonator actor, BPTT ceilings)."
        )
    return "\n".join(lines) + "\n"
