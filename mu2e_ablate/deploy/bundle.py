"""One export directory: ``controller.json``, ``controller.h``/``.c``, ``trace.csv``,
``check.c`` and a ``README``, written into a temporary directory and renamed into place:
a kill leaves the old directory or the new one, never half of one (between the two renames
of a replacement, the old one sits beside the path as ``.NAME.old`` and the path is free: a
rerun writes it again).

A directory is replaced only when it holds this module's ``MARKER`` (written by
``export``); anything else at that path is refused. The trace is replayed through the
emulation before anything is written (``check_trace``): a bundle whose trace.csv is not the
emulation's own is never written. Outside text (the run id, the controller's name, the
fingerprint) reaches the README only inside a code span (``markdown_code``) and the C only
through ``c_source.comment_text``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from mu2e_ablate.deploy import c_source
from mu2e_ablate.deploy.cost import step_cost
from mu2e_ablate.deploy.emulate import FixedStep, FloatStep
from mu2e_ablate.deploy.plan import FixedPlan, step_section
from mu2e_ablate.errors import ExportError
from mu2e_ablate.util.text import code_span

MARKER = ".mu2e-export"
"""The file that says a directory was written by ``export``."""
SCHEMA = 2
"""Version of controller.json (2: the ``step`` section)."""


def trace_csv(plan: FixedPlan, sample_codes: np.ndarray, command_codes: np.ndarray) -> str:
    """The trace of one spill: per step its command word (issued before the step's sample),
    the sample, the sample's word, and the float build's command on the same samples."""
    samples = plan.formats["x"].value(sample_codes)
    float_step = FloatStep(plan.program)
    float_step.reset(1)
    rows = ["step,sample,sample_code,command_code,command_float"]
    for t in range(len(sample_codes)):
        if t:
            float_step.observe(np.array([samples[t - 1]]))
        command = float(float_step.command()[0])
        rows.append(
            f"{t},{float(samples[t])!r},{int(sample_codes[t])},{int(command_codes[t])},{command!r}"
        )
    return "\n".join(rows) + "\n"


def check_trace(plan: FixedPlan, sample_codes: np.ndarray, command_codes: np.ndarray) -> None:
    """The emulation replayed open loop on the trace's samples gives its commands (a trace
    the C is checked against must be the emulation's own)."""
    step = FixedStep(plan)
    step.reset(1)
    for t in range(len(sample_codes)):
        if t:
            step.observe(np.array([sample_codes[t - 1]]))
        got = int(step.command()[0])
        if got != int(command_codes[t]):
            raise AssertionError(
                f"trace step {t}: replay gives {got}, loop gave {command_codes[t]}"
            )


def markdown_code(text: object) -> str:
    """``text`` as one Markdown code span, shown literally whatever it holds: on one line
    (control characters, the backslash and non-ASCII as Python's escapes) between backtick
    fences longer than any run of backticks inside (CommonMark's rule), padded by a space."""
    # padded on both sides always (CommonMark strips one space of each): the README's form
    return code_span(" " + str(text).encode("unicode_escape").decode("ascii") + " ")


def readme(meta: dict[str, Any]) -> str:
    run, controller = markdown_code(meta["run_id"]), markdown_code(meta["controller"])
    return f"""# Exported spill regulator: run {run}, {controller}

Written by `mu2e-ablate export` (code fingerprint {markdown_code(meta["code_fingerprint"])}).

- `controller.json`: every number of the step with its unit, the formats, the cost, and
  `step`: the fixed-point step operation by operation, in order, enough to reimplement it
  bit for bit (docs/deployment.md of mu2e-ablate, "The step section").
- `controller.h`, `controller.c`: C99, no dynamic memory; the fixed-point build by default,
  the float build with `-DMU2E_CTL_FLOAT`.
- `trace.csv`: one held-out spill of the emulation in the loop, per step (columns `step,
  sample, sample_code, command_code, command_float`): the monitor's sample after the step
  and its word, the command word issued before it, and the float build's command on the
  same samples.

Check the C against the emulation, bit for bit:

    {c_source.CHECK_COMMAND}

and the float build: add `-DMU2E_CTL_FLOAT` after `-Wall`.
"""


def write_bundle(
    directory: Path,
    plan: FixedPlan,
    meta: dict[str, Any],
    sample_codes: np.ndarray,
    command_codes: np.ndarray,
) -> Path:
    """Write the export of ``plan`` to ``directory`` atomically (see module docstring).

    Raises:
        ExportError: ``directory`` exists and was not written by ``export``.
    """
    if directory.exists() and not (directory / MARKER).is_file():
        raise ExportError(
            f"{directory} exists and was not written by mu2e-ablate export: accepted a new "
            "path or an earlier export's directory (move it away first)"
        )
    check_trace(plan, sample_codes, command_codes)
    banner = f"mu2e-ablate export: run {meta['run_id']}, {meta['controller']}"
    cost = step_cost(plan)
    document = {
        "schema_version": SCHEMA,
        **meta,
        "spec": plan.program.spec.to_json(),
        "units": {
            "sample": "monitor rate x [nominal rate]",
            "command": "[full actuator range], clipped to [-clip, clip]",
            "divisors": "a column's scale: feature = raw value / divisor",
            "weights": "command per unit scaled feature",
            "resonator_hz": "Hz",
            "step_ms": "ms",
        },
        "realisation": plan.program.realisation,
        "state_words": list(plan.program.state_words),
        "fixed_point": plan.describe(),
        "step": step_section(plan),
        "cost": cost.to_json(),
    }
    files: dict[str, str | bytes] = {
        "controller.json": json.dumps(document, indent=2) + "\n",
        "controller.h": c_source.header(plan, banner),
        "controller.c": c_source.source(plan, banner),
        "check.c": c_source.CHECK_C,
        "trace.csv": trace_csv(plan, sample_codes, command_codes),
        "README.md": readme(meta),
        MARKER: json.dumps({"run_id": meta["run_id"], "controller": meta["controller"]}) + "\n",
    }
    return write_directory(directory, files)


def write_directory(directory: Path, files: dict[str, str | bytes]) -> Path:
    """``files`` (name -> text or bytes) as the directory ``directory``, atomically (see the
    module docstring); an earlier export's directory there is replaced whole."""
    directory.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.", dir=directory.parent))
    try:
        for name, content in files.items():
            if isinstance(content, bytes):
                (tmp / name).write_bytes(content)
            else:
                (tmp / name).write_text(content)
        if directory.exists():
            old = directory.with_name(f".{directory.name}.old")
            shutil.rmtree(old, ignore_errors=True)
            os.replace(directory, old)
            os.replace(tmp, directory)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, directory)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return directory
