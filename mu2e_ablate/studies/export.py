"""``mu2e-ablate export [SWEEP] [overrides] [--run ID ...]``: every done record's exportable
controllers (``studies.deployment``) as directories a firmware engineer can take:
``<results_dir>/exports/<run_id>/<agent|ceiling|pid|pidr>/`` (``deploy.bundle``), built
with the ``deploy`` config's word lengths and realisation, each with the trace of the
record's first held-out spill in the loop with the fixed-point build.
"""

from __future__ import annotations

import io
import json
import re
import shutil
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from mu2e_ablate.experiment.records import RecordError
from mu2e_ablate.studies.robustness import Subject

RUN_ID = re.compile(r"[0-9a-f]{12}")
ONNX_TOLERANCE = 1e-6
"""The largest |onnxruntime - torch| an exported ONNX policy may have [command]."""


def split_runs(args: Sequence[str]) -> tuple[list[str], list[str]]:
    """(the request's arguments, the run ids of ``--run ID`` / ``--run=ID``), each id checked.

    Raises:
        RecordError: ``--run`` without an id, or an id that is not 12 hex digits.
    """
    rest, runs = [], []
    items = list(args)
    while items:
        arg = items.pop(0)
        if arg == "--run" or arg.startswith("--run="):
            value = arg.partition("=")[2] if "=" in arg else (items.pop(0) if items else "")
            if not RUN_ID.fullmatch(value):
                raise RecordError(
                    f"--run {value!r} is invalid: accepted a run id of 12 hex digits "
                    "(a record's run_id, as the table's records list them)"
                )
            runs.append(value)
        else:
            rest.append(arg)
    return rest, runs


def chosen(subjects: list[Subject], runs: list[str], planned: set[str]) -> list[Subject]:
    """The subjects of ``runs`` (all when empty).

    Raises:
        RecordError: a run id that has no done record in the request.
    """
    if not runs:
        return subjects
    by_id = {s.run_id: s for s in subjects}
    for rid in runs:
        if rid not in by_id:
            where = (
                "is planned but has no done record" if rid in planned else "is not in the request"
            )
            raise RecordError(
                f"run {rid} {where}: accepted the done runs {', '.join(sorted(by_id)) or '(none)'}"
            )
    return [by_id[r] for r in dict.fromkeys(runs)]


def export(args: Sequence[str]) -> list[Path]:
    """Write the exports of the request's done records; the directories written."""
    from mu2e_ablate.deploy.bundle import MARKER, write_bundle
    from mu2e_ablate.deploy.emulate import FixedStep, closed_loop
    from mu2e_ablate.errors import ExportError
    from mu2e_ablate.experiment.named_sweeps import requested_plan
    from mu2e_ablate.experiment.run import evaluation_sim
    from mu2e_ablate.sim import draw_disturbance
    from mu2e_ablate.studies.deployment import ranged, record_specs, word_lengths
    from mu2e_ablate.studies.robustness import _pidr_of, subjects_of
    from mu2e_ablate.task.evaluate import heldout_episodes
    from mu2e_ablate.util.progress import progress_bar
    from mu2e_ablate.util.provenance import code_fingerprint, utc_now, versions

    start = time.perf_counter()
    request_args, runs = split_runs(args)
    request, plan = requested_plan(request_args)
    results_dir = plan.runs[0].results_dir
    planned = {rid for row in request.rows for rid in row.run_ids}
    subjects = chosen(subjects_of(request, plan.distinct, results_dir), runs, planned)
    root = Path(results_dir) / "exports"
    # Refuse before any work: a directory in the way that export did not write.
    for s in subjects:
        for kind in ("agent", "ceiling", "pid", "pidr"):
            d = root / s.run_id / kind
            if d.exists() and not (d / MARKER).is_file():
                raise ExportError(
                    f"{d} exists and was not written by mu2e-ablate export: accepted a new "
                    "path or an earlier export's directory (move it away first)"
                )
    show = plan.runs[0].train.progress_bar
    pidr = _pidr_of(subjects, show)
    written: list[Path] = []
    fingerprint = code_fingerprint()
    with progress_bar(len(subjects), "export", show) as bar:
        for s in subjects:
            deploy = s.run.deploy
            sim = evaluation_sim(s.run)
            words = word_lengths(deploy)
            spill = draw_disturbance(sim, heldout_episodes([s.seed], 1))
            specs = record_specs(results_dir, s, pidr[s.run_id]["controller"])
            if "agent" not in specs:
                onnx_dir = _export_onnx(root / s.run_id / "agent", results_dir, s, sim, spill)
                if onnx_dir is not None:
                    written.append(onnx_dir)
            for kind, spec in specs.items():
                fixed = ranged(spec, deploy.realisation, sim, s.seed, deploy.range_spills).plan(
                    words
                )
                trace = closed_loop(sim, spill, FixedStep(fixed))
                assert trace.sample_codes is not None and trace.command_codes is not None
                meta = {
                    "run_id": s.run_id,
                    "controller": kind,
                    "row": s.record.get("config", {}).get("row", ""),
                    "seed": s.seed,
                    "algo": s.record["algo"] if kind == "agent" else None,
                    "source_run_id": s.ceiling["run_id"] if kind == "ceiling" else s.run_id,
                    "code_fingerprint": fingerprint,
                    "record_code_fingerprint": s.record["code_fingerprint"],
                    "deploy": asdict(deploy),
                    "trace_spill": {"setting_seed": s.seed, "purpose": "eval", "index": 0},
                    "versions": versions(),
                    "created": utc_now(),
                }
                written.append(
                    write_bundle(
                        root / s.run_id / kind,
                        fixed,
                        meta,
                        trace.sample_codes[0],
                        trace.command_codes[0],
                    )
                )
            bar.update(1)
    print(
        f"export: {len(written)} controllers of {len(subjects)} records -> {root} "
        f"in {time.perf_counter() - start:.0f} s",
        flush=True,
    )
    return written


class _Recording:
    """A controller that records the policy's input at every step (the features of a spill)."""

    def __init__(self, controller: Any) -> None:
        self.controller, self.resonators = controller, controller.resonators
        self.rows: list[Any] = []

    def __call__(self, state: Any) -> Any:
        self.rows.append(self.controller.observation(state).numpy().copy())
        return self.controller(state)


def _export_onnx(
    directory: Path, results_dir: str, s: Subject, sim: Any, spill: Any
) -> Path | None:
    """An MLP agent (the ``nn`` row) as ``policy.onnx`` with its features along the trace
    spill, checked by onnxruntime against torch; None for an actor ONNX does not hold here
    (SAC's squashed mean)."""
    import numpy as np
    from stable_baselines3.common.policies import ActorCriticPolicy

    from mu2e_ablate.agents.controller import PolicyController
    from mu2e_ablate.deploy.bundle import MARKER, write_directory
    from mu2e_ablate.deploy.onnx_policy import export_policy_onnx, max_onnx_error
    from mu2e_ablate.errors import ExportError
    from mu2e_ablate.experiment.records import record_file
    from mu2e_ablate.sim import make_model
    from mu2e_ablate.studies.robustness import _policy
    from mu2e_ablate.task.closed_loop import run_closed_loop
    from mu2e_ablate.task.features import feature_columns, resonator_bank
    from mu2e_ablate.util.provenance import code_fingerprint

    path = record_file(results_dir, s.record, "model.zip")
    backend = str(s.record.get("backend", "sb3"))
    policy = _policy(str(path), str(s.record["algo"]), str(s.record["created"]), backend)
    if not isinstance(policy, ActorCriticPolicy):
        return None
    bank = resonator_bank(s.run.state, s.run.sim)
    recording = _Recording(PolicyController(policy, s.record["features"], bank))
    run_closed_loop(make_model(sim), spill, recording)
    features = np.concatenate(recording.rows, axis=0)
    work = Path(tempfile.mkdtemp(prefix=".onnx.", dir=Path(results_dir)))
    try:
        export_policy_onnx(policy, features.shape[1], work / "policy.onnx")
        error = max_onnx_error(policy, work / "policy.onnx", features)
        onnx_bytes = (work / "policy.onnx").read_bytes()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if not error <= ONNX_TOLERANCE:
        raise ExportError(
            f"run {s.run_id}'s ONNX policy differs from torch by {error:.2e} on its trace "
            f"features: accepted at most {ONNX_TOLERANCE:g}; nothing written"
        )
    columns = feature_columns(s.record["features"], bank)
    table = io.StringIO()
    np.savetxt(table, features, delimiter=",", header=",".join(columns), comments="")
    doc = {
        "run_id": s.run_id,
        "controller": "agent",
        "format": "onnx",
        "input": "features (batch, n) float32: the scaled state features, computed outside the graph",
        "output": "action (batch, 1) float32, unclipped: clip to [-1, 1] outside the graph",
        "columns": columns,
        "max_abs_error_onnxruntime_vs_torch": error,
        "trace_rows": int(features.shape[0]),
        "code_fingerprint": code_fingerprint(),
    }
    return write_directory(
        directory,
        {
            "policy.onnx": onnx_bytes,
            "features.csv": table.getvalue(),
            "controller.json": json.dumps(doc, indent=2) + "\n",
            MARKER: json.dumps({"run_id": s.run_id, "controller": "agent"}) + "\n",
        },
    )
