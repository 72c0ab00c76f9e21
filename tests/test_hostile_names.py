"""Outside text stays text (issue 35, items 2 and 8): row labels, a sweep's name, simulator,
machine and feature names come from the user and the records, and each table writer (CSV,
LaTeX, Markdown, JSON) escapes them for its format, so what it writes parses back with the
same rows and cells; ``figures`` on a record naming an unknown feature is one line."""

from __future__ import annotations

import csv
import hashlib
import io
import json
import re
import shutil
from pathlib import Path

import pandas as pd
import pytest
from budgets import TINY, compile_latex, fake_record

from mu2e_ablate.cli import EXIT_BAD_INPUT, main
from mu2e_ablate.experiment.requests import RowRequest, TableRequest
from mu2e_ablate.report.table import write_tables

HOSTILE = [
    "new\nline",
    "two\n\nlines",  # a blank line: a paragraph's end in LaTeX, a table's end in Markdown
    "bare\rreturn",  # Python < 3.11.9's csv writer leaves a lone CR unquoted
    "# hash",
    "*/ closes a C comment",
    "back\\slash",
    "a \"quote\" and an 'apostrophe'",
    "pipe | cell",
    "100% & $x^2_y$ {brace} ~tilde",
    "`tick` *em* _under_ [link](http://x) <b>html</b> &amp; ~~strike~~",
    "no_act",  # an ordinary label: stays as it was
]
"""Row labels a user may give (a sweep's ``overrides`` can hold any text)."""
SIM = "mach|ine`\nname"
CPU = "cpu | *fast*\nbox"


def _as_typed(text: str) -> str:
    """What a one-line format shows of ``text``: every control character a space."""
    return re.sub(r"[\x00-\x1f\x7f]", " ", text)


def _rid(label: str, seed: int) -> str:
    return hashlib.sha256(f"{label}/{seed}".encode()).hexdigest()[:12]


@pytest.fixture(scope="module")
def tables(tmp_path_factory) -> Path:
    """The four table files of a request whose every row label is hostile (the last row's
        second seed missing), its records naming a hostile simulator and machine (a record's feature names are refused
    unless they are the state features, ``records.DONE_KEYS``)."""
    results = tmp_path_factory.mktemp("hostile")
    rows = []
    for i, label in enumerate(HOSTILE):
        seeds = (0, 1)
        ids = tuple(_rid(label, s) for s in seeds)
        rows.append(RowRequest(label, seeds, ids, f"g{i}"))
        for seed, rid in zip(seeds, ids):
            if label == HOSTILE[-1] and seed == 1:
                continue  # a missing seed: its row is named in the page's last line
            fake_record(results, rid, seed, vs_pid=float(i + seed))
            path = results / "runs" / rid / "record.json"
            record = json.loads(path.read_text())
            record["group_id"] = f"g{i}"
            record["features"] = ["P", "Over1"]  # a record's features are only these names
            record["config"]["sim"]["name"] = SIM
            record["provenance"] = {"cpu": CPU, "cpus": 2}
            path.write_text(json.dumps(record))
    request = TableRequest("hostile`name", tuple(rows), reference=HOSTILE[3], paper_rows=4)
    write_tables(results, request)
    return results / "tables"


def test_the_csv_reads_back_with_the_same_cells(tables):
    with open(tables / "hostile`name.csv", newline="") as handle:
        rows = list(csv.reader(handle))
    header, body = rows[0], rows[1:]
    assert len(body) == len(HOSTILE)
    assert [line[header.index("row")] for line in body] == HOSTILE
    assert {len(line) for line in body} == {len(header)}
    assert [line[header.index("n_seeds")] for line in body] == ["2"] * (len(HOSTILE) - 1) + ["1"]


def test_the_json_provenance_reads_back_with_the_same_labels(tables):
    provenance = json.loads((tables / "hostile`name.json").read_text())
    assert provenance["rows"] == HOSTILE and provenance["reference"] == HOSTILE[3]
    assert provenance["simulators"] == [SIM]


def _inline(tokens, i: int) -> list:
    """The children of the inline token after the opening token at ``i``."""
    return tokens[i + 1].children


def test_the_markdown_table_has_the_same_rows_and_cells_and_shows_each_label_as_typed(tables):
    """Parsed by a CommonMark parser with GitHub's tables: one table of one row per label,
    each of the header's ten cells; each label shown as typed (control characters as
    spaces), as plain text (bold for the reference row): no emphasis, code, link or HTML."""
    markdown_it = pytest.importorskip("markdown_it")
    md = markdown_it.MarkdownIt("commonmark").enable(["table", "strikethrough"])
    page = (tables / "hostile`name.md").read_text()
    tokens = md.parse(page)
    assert [t.type for t in tokens].count("table_open") == 1
    body = tokens[[t.type for t in tokens].index("tbody_open") :]
    cells_per_row, labels, kinds = [], [], set()
    for i, token in enumerate(body):
        if token.type == "tr_open":
            cells_per_row.append(0)
        elif token.type == "td_open":
            if cells_per_row[-1] == 0:
                children = _inline(body, i)
                kinds |= {c.type for c in children}
                labels.append("".join(c.content for c in children if c.type == "text"))
            cells_per_row[-1] += 1
        elif token.type == "tbody_close":
            break
    assert cells_per_row == [10] * len(HOSTILE)
    assert labels == [_as_typed(label).strip() for label in HOSTILE]
    assert kinds <= {"text", "strong_open", "strong_close"}, kinds
    heading = _inline(tokens, [t.type for t in tokens].index("heading_open"))
    codes = [c.content for c in heading if c.type == "code_inline"]
    assert codes == ["hostile`name", f"sim={_as_typed(SIM)}"]
    text = md.render(page)
    assert "<b>" not in text and "<a " not in text and "<em>" not in text
    paragraphs = [t.content for t in tokens if t.type == "inline"]
    assert any(f"made on {_as_typed(CPU)}, 2 cores" in p.replace("\\", "") for p in paragraphs)
    assert paragraphs[-1].startswith("Missing seeds: ")


_LATEX_TEXT = {
    r"\textbackslash{}": "\\",
    r"\textasciitilde{}": "~",
    r"\textasciicircum{}": "^",
    r"\textless{}": "<",
    r"\textgreater{}": ">",
    r"\textbar{}": "|",
    **{"\\" + c: c for c in "&%$#_{}"},
}


def _latex_text(cell: str) -> str:
    """The text an escaped cell prints; raises on a special character left unescaped."""
    out, i = [], 0
    while i < len(cell):
        command = next((c for c in _LATEX_TEXT if cell.startswith(c, i)), None)
        if command is not None:
            out.append(_LATEX_TEXT[command])
            i += len(command)
            continue
        assert cell[i] not in "\\&%$#_{}~^<>|", f"unescaped {cell[i]!r} in {cell!r}"
        out.append(cell[i])
        i += 1
    return "".join(out)


def _body_rows(tex: str) -> list[str]:
    lines = tex.splitlines()
    body = lines[lines.index(r"\midrule") + 1 : lines.index(r"\bottomrule")]
    return [line for line in body if line != r"\midrule"]


def test_the_latex_table_escapes_every_label_and_name(tables):
    """One line per row, ten cells each (no ``&`` or line break of a label's); the label
    cell prints the label as typed (control characters as spaces), the reference's in bold;
    the state column prints the records' feature names."""
    tex = (tables / "hostile`name.tex").read_text()
    rows = _body_rows(tex)
    assert len(rows) == len(HOSTILE)
    cells = [re.split(r"(?<!\\) & ", row.removesuffix(r" \\")) for row in rows]
    assert [len(c) for c in cells] == [10] * len(HOSTILE)
    labels = [c[0] for c in cells]
    labels[3] = labels[3].removeprefix(r"\textbf{").removesuffix("}")
    assert [_latex_text(label) for label in labels] == [_as_typed(label) for label in HOSTILE]
    assert {c[9].removeprefix(r"\textbf{").removesuffix("}") for c in cells} == {
        "P, Over-1"
    }  # the table's display name of the feature


def test_the_latex_table_compiles(tables, tmp_path):
    done = compile_latex((tables / "hostile`name.tex").read_text(), tmp_path)
    assert done.returncode == 0, done.stdout[-3000:]


# -------------------------------------------------- figures: a record's unknown feature

BPTT = ["experiment=bptt_headline", *TINY, "train.bptt_steps=1", "train.bptt_spills=2", "seed=0"]


@pytest.fixture(scope="module")
def bptt_run(tmp_path_factory, pid_results) -> Path:
    """A results dir with one done tiny BPTT run (its model loadable), trained once here
    (a single run, not ``-m``: its record is written whatever else changes meanwhile)."""
    results = tmp_path_factory.mktemp("bptt_run")
    shutil.copytree(pid_results / "pid", results / "pid")
    assert main([f"results_dir={results}", *BPTT]) == 0
    return results


def _copy(bptt_run: Path, tmp_path: Path) -> tuple[Path, list[str]]:
    """A copy of ``bptt_run`` to edit, and the ``figures`` arguments of its table."""
    results = tmp_path / "results"
    shutil.copytree(bptt_run, results)
    return results, ["-m", f"results_dir={results}", *BPTT]


@pytest.mark.parametrize("where", ["features", "config.state.features"])
def test_figures_on_a_record_with_an_unknown_feature_is_one_line(bptt_run, tmp_path, capsys, where):
    """A done record (a real tiny BPTT run, its model loadable) edited to name a feature no
    policy reads, in the run's ``features`` or its config's state: ``figures`` says so in
    one line naming the record file, the feature and the accepted names, exit 2, and writes
    no figure (it was the policy's ``KeyError`` traceback)."""
    results, args = _copy(bptt_run, tmp_path)
    (path,) = (results / "runs").glob("*/record.json")
    record = json.loads(path.read_text())
    holder = record if where == "features" else record["config"]["state"]
    holder["features"] = ["P", "I", "D", "Bogus"]
    path.write_text(json.dumps(record))
    capsys.readouterr()
    assert main(["figures", *args]) == EXIT_BAD_INPUT
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mu2e-ablate: error: "), lines
    assert f"run record {path}" in lines[0] and "'Bogus'" in lines[0], lines[0]
    assert all(name in lines[0] for name in ("P", "I", "D", "Act", "CD", "Over1", "Res"))
    assert not (results / "figures").exists()


def test_a_sound_record_still_draws_its_figures(bptt_run, tmp_path, capsys):
    """The check passes the records it should: the same tiny run draws its figures."""
    results, args = _copy(bptt_run, tmp_path)
    assert main(["figures", *args]) == 0, capsys.readouterr().err
    assert (results / "figures" / "spill_agent.png").stat().st_size > 1000


def test_write_tables_csv_is_unchanged_for_ordinary_labels(tmp_path):
    """Ordinary labels: the CSV is byte for byte pandas' own (the tables of before)."""
    import pandas as pd

    from mu2e_ablate.report.table import to_csv

    frame = pd.DataFrame({"row": ["no_act", "reward.alpha=0.5", "a, b"], "x": [0.1, 2.0, None]})
    assert to_csv(frame) == frame.to_csv(index=False)
    assert list(csv.reader(io.StringIO(to_csv(frame), newline="")))[3] == ["a, b", ""]


# ------------------------------------- the quantize tables: the same labels, the same rules


def _quantization_frame() -> pd.DataFrame:
    """One controller per hostile row label, scored at 12 and 18 bits (as ``quantize`` gives)."""
    rows = []
    for label in HOSTILE:
        for bits in (12, 18):
            rows.append(
                {
                    "row": label, "controller": "agent", "realisation": "direct",
                    "word_bits": bits, "min_bits": 12.0, "multiplies": 14, "state_words": 4,
                    "pipelined_ns": 40.0, "loss_pct_mean": 0.01, "loss_pct_ci_low": 0.0,
                    "loss_pct_ci_high": 0.02,
                }
            )  # fmt: skip
    return pd.DataFrame(rows)


def test_the_quantize_markdown_and_latex_keep_every_label_in_its_cell():
    """The quantize page's table has one row of eight cells per label, and its LaTeX one line
    of six cells: a label's ``|``, newline, ``&`` or ``%`` is escaped as the ablation table's."""
    from mu2e_ablate.report.quantization import quantization_latex, quantization_markdown

    frame = _quantization_frame()
    provenance = {
        "code": {"abc": {"commits": ["c0ffee"]}},
        "created": "now",
        "word_bits": [12, 18],
        "stem": "quantization",
    }
    page = quantization_markdown(frame, provenance).splitlines()
    start = page.index("|---|---|---|---|---|---|---|---|") + 1
    body = page[start : start + len(HOSTILE)]
    assert all(line.startswith("| ") for line in body) and page[start + len(HOSTILE)] == ""
    assert [len(re.split(r"(?<!\\)\|", line)) - 2 for line in body] == [8] * len(HOSTILE)
    tex = quantization_latex(frame).splitlines()
    lines = tex[tex.index(r"\midrule") + 1 : tex.index(r"\bottomrule")]
    assert len(lines) == len(HOSTILE)
    assert [len(re.split(r"(?<!\\)&", line)) for line in lines] == [6] * len(HOSTILE)
    labels = [re.split(r"(?<!\\)&", line)[0] for line in lines]
    assert not any(re.search(r"(?<!\\)[%#$_]", label) for label in labels), labels
