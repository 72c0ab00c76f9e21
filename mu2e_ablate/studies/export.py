"""``mu2e-ablate export [SWEEP] [overrides] [--run ID ...]``: every done record's controllers
as directories a firmware engineer can take: ``<results_dir>/exports/<run_id>/<agent|ceiling|
pid|pidr>/``.

- Linear ones (the PID, PID+R, an agent or ceiling whose deterministic action is
  ``w . f + b``: SB3's or SBX's neuralized PID, ARS's linear policy, BPTT's): C99 fixed point
  (``deploy.bundle``), built with the ``deploy`` config's word lengths and realisation, with
  the trace of the record's first held-out spill in the loop with the fixed-point build. An
  actor's weights are checked against its own action on its trace features (``LINEAR_TOLERANCE``).
- Any other actor (an MLP; SAC's and TQC's tanh-squashed mean): ``policy.onnx``
  (``deploy.onnx_policy``), checked by onnxruntime against the agent (``ONNX_TOLERANCE``) and,
  with the ``hls`` extra, by hls4ml's C simulation at per-layer 18-bit words
  (``deploy.hls_policy``: within 1 % of its largest action), both errors in its
  ``controller.json``.

Nothing is skipped in silence: each controller of the request that is not written (a run
without a readable done record, a model file that cannot be loaded, a network refused by
its check) is one line on stderr as it is met, the others are written, and the command then
fails in one line (exit 2).
"""

from __future__ import annotations

import io
import json
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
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


@dataclass(frozen=True)
class Skipped:
    """A controller (or a whole record) of the request that ``export`` did not write."""

    run_id: str
    kind: str
    """``agent``, ``ceiling``, ``pid``, ``pidr``, or ``record`` (no done record to read)."""
    why: str
    pending: bool = False
    """The run has not run yet: named, as a table names its missing seeds, but no failure
    (a partial table exports what it has, exit 0)."""

    def line(self) -> str:
        """Its one line on stderr: run id, kind, why."""
        return f"mu2e-ablate: export: run {self.run_id} {self.kind} not written: {self.why}"


def _skip(skipped: list[Skipped], run_id: str, kind: str, why: str, pending: bool = False) -> None:
    """Name a controller that is not written, on stderr, as soon as it is known."""
    item = Skipped(run_id, kind, why, pending)
    skipped.append(item)
    print(item.line(), file=sys.stderr, flush=True)


def records_not_done(results_dir: str, planned: list[str], done: set[str]) -> list[Skipped]:
    """The request's runs (``planned``, the rows' run ids) without a readable done record:
    why each is not exported (not run yet, failed, or its record unreadable)."""
    from mu2e_ablate.experiment.records import RECORD, inside_runs, read_record

    out = []
    for rid in dict.fromkeys(planned):
        if rid in done:
            continue
        path = inside_runs(Path(results_dir) / "runs" / rid) / RECORD
        if not path.is_file():
            out.append(
                Skipped(rid, "record", f"no record at {path}: the run has not run yet", True)
            )
            continue
        try:
            record = read_record(path)
        except RecordError as err:
            out.append(Skipped(rid, "record", f"unreadable: {err}"))
            continue
        error = str(record.get("error", "?")).splitlines()[0][:200] if record.get("error") else "?"
        out.append(Skipped(rid, "record", f"its run {record['status']} ({error}): rerun it"))
    return out


def export(args: Sequence[str]) -> list[Path]:
    """Write the exports of the request's done records; the directories written.

    Every controller that is not written is named on stderr as it is met (``Skipped``):
    a run without a readable done record, a model file that cannot be loaded, a network
    ONNX or hls4ml does not hold within its tolerance.

    Raises:
        ExportError: after writing all the others, when any controller of a record that
            has run was not written (each named above it; a run not run yet is named but no
            failure), or before any work, a directory in the way.
    """
    from mu2e_ablate.deploy.bundle import MARKER
    from mu2e_ablate.errors import ExportError
    from mu2e_ablate.experiment.named_sweeps import requested_plan
    from mu2e_ablate.studies.robustness import _pidr_of, subjects_of
    from mu2e_ablate.util.progress import progress_bar
    from mu2e_ablate.util.provenance import code_fingerprint

    start = time.perf_counter()
    request_args, runs = split_runs(args)
    request, plan = requested_plan(request_args)
    results_dir = plan.runs[0].results_dir
    planned = [rid for row in request.rows for rid in row.run_ids]
    subjects = chosen(subjects_of(request, plan.distinct, results_dir), runs, set(planned))
    root = Path(results_dir) / "exports"
    # Refuse before any work: a directory in the way that export did not write.
    for s in subjects:
        for kind in KINDS:
            d = root / s.run_id / kind
            if d.exists() and not (d / MARKER).is_file():
                raise ExportError(
                    f"{d} exists and was not written by mu2e-ablate export: accepted a new "
                    "path or an earlier export's directory (move it away first)"
                )
    skipped: list[Skipped] = []
    if not runs:  # --run names done records only (``chosen`` refuses the others)
        for item in records_not_done(results_dir, planned, {s.run_id for s in subjects}):
            _skip(skipped, item.run_id, item.kind, item.why, item.pending)
    show = plan.runs[0].train.progress_bar
    pidr = _pidr_of(subjects, show)
    written: list[Path] = []
    fingerprint = code_fingerprint()
    with progress_bar(len(subjects), "export", show) as bar:
        for s in subjects:
            written += _export_subject(root, results_dir, s, pidr[s.run_id], fingerprint, skipped)
            bar.update(1)
    print(
        f"export: {len(written)} controllers of {len(subjects)} records -> {root} "
        f"in {time.perf_counter() - start:.0f} s",
        flush=True,
    )
    failed = [item for item in skipped if not item.pending]
    if failed:
        records = len({item.run_id for item in failed})
        raise ExportError(
            f"{len(failed)} controllers of {records} requested records were not written (each "
            f"named above), {len(written)} were (in {root}): accepted records whose controllers "
            "all export (fix, retrain or leave out those named)"
        )
    return written


KINDS = ("agent", "ceiling", "pid", "pidr")
"""The controllers of a record, in the order of the export's directories."""
LINEAR_TOLERANCE = 1e-6
"""The largest |w . f + b - agent| a linear agent's spec may have on its trace features
[command], beside float32's rounding (``LINEAR_ULPS``): the spec is the agent's own
deterministic action (float64 against float32)."""
LINEAR_ULPS = 16
"""float32 ulps of the largest sum of |w_i f_i| the agent's own float32 dot product may be
off the spec's float64 one by (a sum of a few tens of terms rounds by a few ulps)."""


def _export_subject(
    root: Path,
    results_dir: str,
    s: Subject,
    pidr: dict[str, Any],
    fingerprint: str,
    skipped: list[Skipped],
) -> list[Path]:
    """Every controller of one record that exports; each one that does not, named in
    ``skipped`` (and on stderr)."""
    from mu2e_ablate.controllers.pid import PidGains
    from mu2e_ablate.deploy.spec import linear_spec, pid_spec
    from mu2e_ablate.experiment.run import evaluation_sim
    from mu2e_ablate.sim import draw_disturbance
    from mu2e_ablate.task.evaluate import heldout_episodes

    sim = evaluation_sim(s.run)
    spill = draw_disturbance(sim, heldout_episodes([s.seed], 1))
    common: dict[str, Any] = {
        "step_ms": sim.step_ms,
        "fill_bins": sim.fill_bins,
        "latency_steps": sim.latency_steps,
    }
    written: list[Path] = []
    for kind, record in (("agent", s.record), ("ceiling", s.ceiling)):
        outcome = _export_actor(root / s.run_id / kind, results_dir, s, kind, record, sim, spill)
        if isinstance(outcome, str):
            _skip(skipped, s.run_id, kind, outcome)
        elif isinstance(outcome, Path):
            written.append(outcome)
        else:
            spec, extra = outcome
            written.append(_write_c(root, s, kind, record, spec, sim, spill, fingerprint, extra))
    controller = pidr["controller"]
    specs = {
        "pid": pid_spec(PidGains(**s.record["pid_gains"]), **common),
        "pidr": linear_spec(
            controller.weights.detach().double().tolist(),
            float(controller.bias),
            controller.feature_names,
            controller.resonators,
            **common,
        ),
    }
    for kind, spec in specs.items():
        written.append(_write_c(root, s, kind, s.record, spec, sim, spill, fingerprint, {}))
    return written


def _write_c(
    root: Path,
    s: Subject,
    kind: str,
    record: dict[str, Any],
    spec: Any,
    sim: Any,
    spill: Any,
    fingerprint: str,
    extra: dict[str, Any],
) -> Path:
    """The C bundle (``deploy.bundle``) of a linear controller, its trace in the loop with
    the fixed-point build; ``extra``: more entries of its ``controller.json``."""
    from mu2e_ablate.deploy.bundle import write_bundle
    from mu2e_ablate.deploy.emulate import FixedStep, closed_loop
    from mu2e_ablate.studies.deployment import ranged, word_lengths
    from mu2e_ablate.util.provenance import utc_now, versions

    deploy = s.run.deploy
    fixed = ranged(spec, deploy.realisation, sim, s.seed, deploy.range_spills).plan(
        word_lengths(deploy)
    )
    trace = closed_loop(sim, spill, FixedStep(fixed))
    assert trace.sample_codes is not None and trace.command_codes is not None
    meta = {
        "run_id": s.run_id,
        "controller": kind,
        "row": s.record.get("config", {}).get("row", ""),
        "seed": s.seed,
        "algo": record["algo"] if kind == "agent" else None,
        "source_run_id": s.ceiling["run_id"] if kind == "ceiling" else s.run_id,
        "code_fingerprint": fingerprint,
        "record_code_fingerprint": s.record["code_fingerprint"],
        "deploy": asdict(deploy),
        "trace_spill": {"setting_seed": s.seed, "purpose": "eval", "index": 0},
        "versions": versions(),
        "created": utc_now(),
        **extra,
    }
    return write_bundle(
        root / s.run_id / kind, fixed, meta, trace.sample_codes[0], trace.command_codes[0]
    )


class _Recording:
    """A controller that records the policy's input at every step (the features of a spill)."""

    def __init__(self, controller: Any) -> None:
        self.controller, self.resonators = controller, controller.resonators
        self.rows: list[Any] = []

    def __call__(self, state: Any) -> Any:
        self.rows.append(self.controller.observation(state).numpy().copy())
        return self.controller(state)


def _trace_features(policy: Any, s: Subject, record: dict[str, Any], sim: Any, spill: Any) -> Any:
    """The scaled features (steps, n) float32 the actor sees along the trace spill, in the
    loop with itself (the torch closed loop, as the table scores it)."""
    import numpy as np

    from mu2e_ablate.agents.controller import PolicyController
    from mu2e_ablate.sim import make_model
    from mu2e_ablate.task.closed_loop import run_closed_loop
    from mu2e_ablate.task.features import resonator_bank

    bank = resonator_bank(s.run.state, s.run.sim)
    recording = _Recording(PolicyController(policy, record["features"], bank))
    run_closed_loop(make_model(sim), spill, recording)
    return np.concatenate(recording.rows, axis=0)


def _export_actor(
    directory: Path,
    results_dir: str,
    s: Subject,
    kind: str,
    record: dict[str, Any],
    sim: Any,
    spill: Any,
) -> str | Path | tuple[Any, dict[str, Any]]:
    """A record's actor (``kind``: its agent or its ceiling's): (its spec, more entries of
    ``controller.json``) when its deterministic action is linear over the features (SB3's
    or SBX's), else its ONNX directory, written; or why it is not exported."""
    import numpy as np

    from mu2e_ablate.agents.policies import linear_parameters
    from mu2e_ablate.deploy.onnx_policy import torch_actions
    from mu2e_ablate.deploy.spec import linear_spec
    from mu2e_ablate.errors import ModelFileError
    from mu2e_ablate.experiment.records import record_file
    from mu2e_ablate.studies.robustness import _policy
    from mu2e_ablate.task.features import resonator_bank

    path = record_file(results_dir, record, "model.zip")
    backend = str(record.get("backend", "sb3"))
    try:
        policy = _policy(str(path), str(record["algo"]), str(record["created"]), backend)
    except (ModelFileError, RecordError) as err:
        return str(err)
    features = _trace_features(policy, s, record, sim, spill)
    linear = linear_parameters(policy)
    if linear is None:
        return _export_onnx(directory, results_dir, s, kind, record, policy, features)
    weights, bias = linear
    spec = linear_spec(
        weights.tolist(),
        bias,
        record["features"],
        resonator_bank(s.run.state, s.run.sim),
        step_ms=sim.step_ms,
        fill_bins=sim.fill_bins,
        latency_steps=sim.latency_steps,
    )
    # The spec must be the agent's own action (SBX's weights read from its Flax parameters),
    # to float32's rounding of the agent's own sum: a few ulps of the largest |w_i f_i| sum.
    terms = features.astype(np.float64) * np.asarray(spec.weights)
    mine = terms.sum(axis=1) + spec.bias
    error = float(np.max(np.abs(mine - torch_actions(policy, features)[:, 0])))
    magnitude = float(np.max(np.abs(terms).sum(axis=1) + abs(spec.bias)))
    tolerance = LINEAR_TOLERANCE + LINEAR_ULPS * float(np.finfo(np.float32).eps) * magnitude
    if not error <= tolerance:
        return (
            f"its linear weights give actions {error:.2e} from the agent's own on the trace "
            f"features: accepted at most {tolerance:.2e}"
        )
    return spec, {"backend": backend, "max_abs_error_spec_vs_agent": error}


def _hls(policy: Any, features: Any) -> tuple[dict[str, Any] | None, str | None]:
    """(hls4ml's check of the network as ``controller.json`` keeps it, why it is refused);
    (a note, None) when hls4ml is not installed or does not take the network."""
    import importlib.util

    if importlib.util.find_spec("hls4ml") is None:
        return {"skipped": "hls4ml is not installed (pip install 'hls4ml>=1.3,<2')"}, None
    from mu2e_ablate.deploy.hls_policy import hls_check

    try:
        check = hls_check(policy, features)
    except TypeError as err:  # a layer hls4ml's PyTorch frontend does not take
        return {"skipped": str(err)}, None
    except (
        Exception
    ) as err:  # hls4ml's conversion or its g++ build failed: the check, not the export
        why = f"{type(err).__name__}: {err}".splitlines()[0][:300]
        return {"skipped": f"hls4ml's C simulation could not be built here ({why})"}, None
    doc = check.to_json()
    if not check.ok:
        return doc, (
            f"hls4ml's C simulation differs from the agent by {check.max_abs_error:.2e} on its "
            f"trace features: accepted at most {check.tolerance:.2e} (1 % of its largest "
            f"action {check.max_abs_action:.3g})"
        )
    return doc, None


def _export_onnx(
    directory: Path,
    results_dir: str,
    s: Subject,
    kind: str,
    record: dict[str, Any],
    policy: Any,
    features: Any,
) -> Path | str:
    """A non-linear actor (an MLP; SAC's and TQC's tanh-squashed mean) as ``policy.onnx``
    with its features along the trace spill, checked by onnxruntime and by hls4ml's C
    simulation against the agent's own action; its directory, or why it is refused."""
    import numpy as np

    from mu2e_ablate.deploy import hls_policy
    from mu2e_ablate.deploy.bundle import MARKER, write_directory
    from mu2e_ablate.deploy.onnx_policy import (
        export_policy_onnx,
        max_onnx_error,
        mean_action_network,
        torch_actions,
    )
    from mu2e_ablate.task.features import feature_columns, resonator_bank
    from mu2e_ablate.util.provenance import code_fingerprint

    try:
        network = mean_action_network(policy)
    except TypeError as err:
        return f"not exportable: {err}"
    work = Path(tempfile.mkdtemp(prefix=".onnx.", dir=Path(results_dir)))
    try:
        export_policy_onnx(policy, features.shape[1], work / "policy.onnx")
        error = max_onnx_error(policy, work / "policy.onnx", features)
        onnx_bytes = (work / "policy.onnx").read_bytes()
    finally:
        shutil.rmtree(work, ignore_errors=True)
    if not error <= ONNX_TOLERANCE:
        return (
            f"its ONNX policy differs from the agent by {error:.2e} on its trace features: "
            f"accepted at most {ONNX_TOLERANCE:g}"
        )
    hls, refused = (
        _hls(policy, features)
        if s.run.deploy.hls_check
        else ({"skipped": "not asked for (deploy.hls_check=false)"}, None)
    )
    if refused is not None:
        return refused
    if hls is not None and "skipped" in hls:
        print(
            f"mu2e-ablate: export: run {s.run_id} {kind}: hls4ml not checked: {hls['skipped']}",
            file=sys.stderr,
            flush=True,
        )
    columns = feature_columns(record["features"], resonator_bank(s.run.state, s.run.sim))
    table = io.StringIO()
    np.savetxt(table, features, delimiter=",", header=",".join(columns), comments="")
    actions = torch_actions(policy, features)
    doc = {
        "run_id": s.run_id,
        "controller": kind,
        "source_run_id": s.ceiling["run_id"] if kind == "ceiling" else s.run_id,
        "algo": str(record["algo"]),
        "backend": str(record.get("backend", "sb3")),
        "format": "onnx",
        "network": [str(layer) for layer in network],
        "input": "features (batch, n) float32: the scaled state features, computed outside the graph",
        "output": "action (batch, 1) float32, unclipped: clip to [-1, 1] outside the graph",
        "columns": columns,
        "max_abs_error_onnxruntime_vs_torch": error,
        "onnx_tolerance": ONNX_TOLERANCE,
        "max_abs_action": float(np.max(np.abs(actions))),
        "hls": hls,
        "hls_share_of_action": hls_policy.SHARE_OF_ACTION,
        "trace_rows": int(features.shape[0]),
        "code_fingerprint": code_fingerprint(),
    }
    return write_directory(
        directory,
        {
            "policy.onnx": onnx_bytes,
            "features.csv": table.getvalue(),
            "controller.json": json.dumps(doc, indent=2) + "\n",
            MARKER: json.dumps({"run_id": s.run_id, "controller": kind}) + "\n",
        },
    )
