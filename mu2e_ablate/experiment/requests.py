"""What a table is asked for: its rows, in the sweep's order, each with its runs (one per
setting seed) and a label that says how it differs from the other rows.

Rows belong to the request, not to the records: a record is found by its ``run_id`` and
may serve several rows (``bptt_headline`` is also the headline's ceiling), and no row
vanishes because its records were first trained under another name.

A row's label is what differs between the rows: the experiment's name when only
``experiment=`` varies (the paper's table), else the varying overrides
(``reward.alpha=0.1``). The reference row, against which the table tests every other
row, is declared by the sweep file (``reference:``) as one of these labels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.schema import RunConfig
from mu2e_ablate.experiment.records import group_id, run_id

PAPER_TABLE = "paper_table"
"""The sweep of ``make table``; its table is ``tables/ablation.*``, every other named
sweep's is ``tables/<name>.*``."""


@dataclass(frozen=True)
class RowRequest:
    """One row of a table: its label and its runs, one per setting seed, in seed order."""

    label: str
    seeds: tuple[int, ...]
    run_ids: tuple[str, ...]
    group_id: str
    """The row's config without its seed (the same for every run of the row)."""


@dataclass(frozen=True)
class TableRequest:
    """The rows a table is asked for, in order, with its reference row."""

    name: str
    """The sweep's name (``paper_table``, ``alpha``) or ``multirun``."""
    rows: tuple[RowRequest, ...]
    reference: str | None
    """Label of the row every other row is compared with (paired by seed); None: no test."""
    paper_rows: int
    """How many of the first rows are the paper's table (set apart from the rest)."""
    reuse_records: bool = False
    """``reuse_records=true`` was given: the table may aggregate records of other code."""

    @property
    def stem(self) -> str:
        """File name stem of the table and the folder of its figures."""
        return "ablation" if self.name in (PAPER_TABLE, "multirun") else self.name

    def row(self, label: str) -> RowRequest:
        return next(r for r in self.rows if r.label == label)


def _key_values(overrides: Sequence[str]) -> dict[str, str]:
    """``key=value`` overrides as a dict (the key without Hydra's ``+``/``~`` prefix)."""
    out = {}
    for override in overrides:
        key, _, value = override.partition("=")
        out[key.lstrip("+~")] = value
    return out


def _label(values: dict[str, str], varied: list[str]) -> str:
    parts = [
        values.get(k, "-") if k == "experiment" else f"{k}={values.get(k, '-')}" for k in varied
    ]
    if parts:
        return ", ".join(parts)
    return values.get("experiment") or ", ".join(f"{k}={v}" for k, v in values.items()) or "run"


def table_request(
    overrides: Sequence[Sequence[str]],
    runs: Sequence[RunConfig],
    name: str,
    reference: str | None = None,
    paper_rows: int = 0,
) -> TableRequest:
    """The table of a planned sweep (``SweepPlan.overrides`` and ``.runs``): one row per
    distinct set of overrides without ``seed=``, in first-seen order.

    Raises:
        ConfigError: ``reference`` names no row (the message lists the labels).
    """
    keyed: dict[tuple[str, ...], list[RunConfig]] = {}
    for over, run in zip(overrides, runs):
        key = tuple(o for o in over if o.partition("=")[0].lstrip("+~") != "seed")
        keyed.setdefault(key, []).append(run)
    values = {key: _key_values(key) for key in keyed}
    names = sorted({k for v in values.values() for k in v})
    varied = [k for k in names if len({v.get(k) for v in values.values()}) > 1]
    # experiment first, then the other keys in the order the sweep gives them
    order = list(dict.fromkeys(k for key in keyed for k in _key_values(key)))
    varied.sort(key=lambda k: (k != "experiment", order.index(k) if k in order else len(order)))
    rows = []
    for key, group in keyed.items():
        group = sorted(group, key=lambda r: r.seed)
        rows.append(
            RowRequest(
                label=_label(values[key], varied),
                seeds=tuple(r.seed for r in group),
                run_ids=tuple(run_id(r) for r in group),
                group_id=group_id(group[0]),
            )
        )
    labels = [r.label for r in rows]
    if reference is not None and reference not in labels:
        raise ConfigError(
            f"reference row {reference!r} is not a row of sweep {name}: accepted one of {labels}"
        )
    return TableRequest(
        name=name,
        rows=tuple(rows),
        reference=reference,
        paper_rows=paper_rows,
        reuse_records=any(r.reuse_records for r in runs),
    )
