"""Run records: identity (run_id), directory layout, atomic writes, validated reads.

``DIR/runs/<run_id>/`` holds ``config.yaml`` (the resolved config), ``curve.csv``,
``model.zip`` and ``record.json``. ``record.json`` is written last and atomically (temp
file + rename), so a record that exists is complete; a killed run leaves none, or a
``failed`` one, and never a ``done`` one.

A record is what it claims to be:
- it names the code that made it (``code_fingerprint``: the package's source and the
  numeric libraries' versions). A done record of other code is *stale*: the run trains
  again, unless ``reuse_records=true`` says to keep it (see ``record_state``);
- its ``run_id`` has the fixed form and is its directory's name, so no path built from a
  record leaves ``<results_dir>/runs`` (``record_file``);
- it holds no secret: storage URLs are written with ``***`` for the password.

``model.zip`` holds pickles (SB3's format): load results only from a results dir you trust.

``run_id`` is a hash of the resolved config without what only moves output or changes
how a run is watched or which records it accepts (``results_dir``, ``logger``,
``train.progress_bar``, ``tune``, ``validate``, ``robustness``, ``deploy``, ``row``, ``reuse_records``,
``sweep_id``): the same
experiment gets the same id wherever its results go.
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any, Literal, cast

from mu2e_ablate.config.algo_schema import DEFAULT_BACKEND, default_backend_dropped
from mu2e_ablate.config.bounds import shown
from mu2e_ablate.config.schema import STATE_FEATURES, RunConfig
from mu2e_ablate.util.atomic import write_text_atomic
from mu2e_ablate.util.provenance import code_fingerprint, stable_hash

RECORD = "record.json"
RECORD_SCHEMA_VERSION = 3
"""Version of the record layout (3: ``code_fingerprint``); a record of another version
counts as missing, with one line saying so, and its run trains again."""
RUN_ID = re.compile(r"[0-9a-f]{12}")
"""The fixed form of a run id (``run_id``): 12 lowercase hex digits, nothing else."""
SDF_KEYS = ("sdf_agent", "sdf_pid", "sdf_pidr", "sdf_noise", "sdf_ceiling")
"""Held-out SDFs of a done record: the agent and its baselines on the same spills."""
COMPARISON_KEYS = ("vs_pid", "vs_noise", "vs_pidr", "vs_ceiling", "headroom", "headroom_captured")
"""The agent against them: relative improvements [%], headroom [SDF] and its captured share."""


def _integer(value: object) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _texts(value: object) -> bool:
    return isinstance(value, list) and all(isinstance(v, str) for v in value)


_INT = ("an integer", _integer)
_NUMBER = ("a finite number", _number)
_TEXT = ("a string", lambda v: isinstance(v, str))
_MAPPING = ("a mapping", lambda v: isinstance(v, dict))
_TEXTS = ("a list of strings", _texts)
_FEATURES = (
    f"a list of the state features {', '.join(STATE_FEATURES)}",
    lambda v: _texts(v) and all(name in STATE_FEATURES for name in cast(list, v)),
)
"""The features a controller is rebuilt from (``figures``, ``robustness``, ``export``,
``spills --record``): an unknown name is the record's one line, not a ``KeyError`` there."""


def _or_none(kind: tuple[str, Callable[[object], bool]]) -> tuple[str, Callable[[object], bool]]:
    return f"{kind[0]} or null", lambda v: v is None or kind[1](v)


DONE_KEYS: dict[str, tuple[str, Callable[[object], bool]]] = {
    "run_id": _TEXT, "status": _TEXT, "seed": _INT,
    "policy": _TEXT, "reward": _or_none(_TEXT), "alpha": _or_none(_NUMBER), "algo": _TEXT,
    "state": _TEXT, "features": _FEATURES, "group_id": _TEXT,
    # what figures, robustness and quantize read of the run's config
    "config": _MAPPING, "config.sim": _MAPPING, "config.sim.n_steps": _INT,
    "config.state": _MAPPING, "config.state.features": _FEATURES, "config.train": _MAPPING, "config.train.curve_episodes": _INT,
    "config.policy": _MAPPING,
    **{k: _NUMBER for k in SDF_KEYS},
    **{k: _NUMBER for k in COMPARISON_KEYS if k != "headroom_captured"},
    "headroom_captured": _or_none(_NUMBER),
    "eval_episodes": _INT,
    "pid_gains": _MAPPING, "pid_gains.kp": _NUMBER, "pid_gains.ki": _NUMBER, "pid_gains.kd": _NUMBER,
    "timesteps": _INT, "train_seconds": _NUMBER,
    "versions": _MAPPING, "created": _TEXT, "code_fingerprint": _TEXT,
}  # fmt: skip
"""Every key a reader of a done record takes from it (a dot: a key inside a mapping), with
what it accepts: ``read_record`` checks each, so a hand-edited record is one line naming
its file and key, not a traceback in the table, the figures or the robustness scoring."""
REQUIRED_KEYS = tuple(k for k in DONE_KEYS if "." not in k)
"""The top-level keys of a done record."""


class RecordError(ValueError):
    """A run record is unreadable or incomplete; the message names the file."""


def identity_payload(run: RunConfig) -> dict[str, Any]:
    """What defines the experiment: the resolved config without output paths, labels and
    the settings of other commands; with a named gains file (``pid=optuna``), the gains in it,
    so a re-tuned study makes new runs instead of changing the PID under done ones."""
    from mu2e_ablate.agents.algorithms import algorithm
    from mu2e_ablate.controllers.gains import gains_path, read_gains

    payload = asdict(run)
    for key in (
        "results_dir",
        "logger",
        "tune",
        "validate",
        "robustness",
        "deploy",
        "row",
        "reuse_records",
        "sweep_id",
    ):
        payload.pop(key)
    payload["train"].pop("progress_bar")
    # algo.backend=sb3 (the default) is left out: every run id of before the key stays
    payload["algo"] = default_backend_dropped(payload["algo"])
    # Only what the algorithm reads (agents.algorithms): BPTT no reward, no critic and no
    # RL training settings. An RL run keeps train.bptt_*: its record's sdf_ceiling is the
    # BPTT run of that budget.
    entry = algorithm(run.algo.name)
    entry.implementation(getattr(run.algo, "backend", DEFAULT_BACKEND))  # one it has, or one line
    if not entry.reads_reward:
        payload.pop("reward")
    if entry.train_keys is not None:
        payload["train"] = {k: payload["train"][k] for k in entry.train_keys}
    if entry.policy_keys is not None:
        payload["policy"] = {k: v for k, v in payload["policy"].items() if k in entry.policy_keys}
    if run.pid.gains_file != "auto":
        payload["pid"]["gains"] = asdict(read_gains(gains_path(run), run.sim)[0])
    return payload


def run_id(run: RunConfig) -> str:
    """Stable 12-hex-digit id of the experiment the config describes."""
    return stable_hash(identity_payload(run), 12)


def group_id(run: RunConfig) -> str:
    """Id of the run's configuration without its seed: runs of one table row share it."""
    payload = identity_payload(run)
    payload.pop("seed")
    return stable_hash(payload, 12)


def check_results_dir(path: Path) -> None:
    """``results_dir`` must be a directory this process can write, or creatable as one:
    checked before any work, so a bad one costs one line, not a tuned PID and a traceback.

    Raises:
        ConfigError: naming the path and what is wrong with it.
    """
    from mu2e_ablate.config.bounds import PATH_MAX, ConfigError
    from mu2e_ablate.config.compose import check_output_dir, check_writable

    check_output_dir("results_dir", str(path))
    size = len(str(path).encode("utf-8", "surrogateescape"))
    if size > PATH_MAX - 1 - RESULTS_ROOM:
        raise ConfigError(
            f"results_dir={shown(str(path))} is invalid: {size} bytes leave no room for the files "
            f"written below it; accepted a path of at most {PATH_MAX - 1 - RESULTS_ROOM} bytes"
        )
    if path.is_dir():  # each folder a command writes into (runs/, pid/, tables/, ...)
        for sub in sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith(".")):
            check_writable("results_dir", str(path), sub)


RESULTS_ROOM = 256
"""Bytes of path kept free below ``results_dir`` for what a command writes there
(``runs/<run_id>/model.partial.<owner>.zip``, ``figures/<sweep>/...``, a temp file's
suffix): a longer ``results_dir`` would fail with ``File name too long`` inside the job."""


def run_dir(run: RunConfig) -> Path:
    return Path(run.results_dir) / "runs" / run_id(run)


def write_record(directory: Path, record: dict[str, Any]) -> Path:
    path = directory / RECORD
    write_text_atomic(path, json.dumps(record, indent=2, sort_keys=False) + "\n")
    return path


def read_record(path: Path) -> dict[str, Any]:
    """Read and check a record; a corrupt or incomplete file raises ``RecordError`` naming it."""
    try:
        record = json.loads(Path(path).read_text())
    except UnicodeDecodeError:
        raise RecordError(
            f"run record {path} is corrupt (not text); delete it to rerun the run"
        ) from None
    except json.JSONDecodeError as err:
        raise RecordError(
            f"run record {path} is corrupt (not JSON: {err.msg} at line {err.lineno}); delete it to rerun the run"
        ) from None
    if not isinstance(record, dict) or "status" not in record:
        raise RecordError(f"run record {path} is corrupt (no 'status'); delete it to rerun the run")
    if record.get("schema_version") != RECORD_SCHEMA_VERSION:
        raise RecordError(
            f"run record {path} was written by another version of mu2e-ablate (schema "
            f"{record.get('schema_version', 1)}, this one reads {RECORD_SCHEMA_VERSION}); delete it (or its results dir) and rerun"
        )
    if record["status"] == "done":
        check_done_keys(record, path)
    check_run_id(record.get("run_id"), path)
    if record.get("ceiling_run_id") is not None:
        check_run_id(record["ceiling_run_id"], path, key="ceiling_run_id")
    if Path(path).parent.name != record["run_id"]:
        raise RecordError(
            f"run record {path} claims run_id {record['run_id']}, not its directory's "
            f"{Path(path).parent.name}: a record moved or edited by hand; delete it to rerun the run"
        )
    return record


def check_done_keys(record: dict[str, Any], path: Path | str) -> None:
    """Every key of ``DONE_KEYS`` is in the done ``record`` and of its accepted type.

    Raises:
        RecordError: naming the file and the first key missing or of a wrong type.
    """
    missing = [k for k in REQUIRED_KEYS if k not in record]
    if missing:
        raise RecordError(
            f"run record {path} is incomplete (missing {missing}); delete it to rerun the run"
        )
    for key, (accepted, ok) in DONE_KEYS.items():
        *parents, name = key.split(".")
        holder: Any = record
        for parent in parents:
            holder = holder[parent]  # checked a mapping before (DONE_KEYS is in that order)
        if name not in holder:
            raise RecordError(
                f"run record {path} is incomplete (missing {key!r}): accepted {accepted}; "
                "a record edited by hand, delete it to rerun the run"
            )
        if not ok(holder[name]):
            raise RecordError(
                f"run record {path} has {key}={shown(repr(holder[name]), 40)} "
                f"({type(holder[name]).__name__}): accepted {accepted}; a record edited by "
                "hand, delete it to rerun the run"
            )


def check_run_id(value: object, path: Path | str, key: str = "run_id") -> str:
    """``value`` if it has the fixed form of a run id, else ``RecordError`` naming the file:
    a record whose id is a path (``../../x``) must never steer a read or a load."""
    if not (isinstance(value, str) and RUN_ID.fullmatch(value)):
        shown = repr(value)[:40]
        raise RecordError(
            f"run record {path} has {key}={shown}: accepted 12 hex digits (0-9a-f); "
            "the record is corrupt or crafted, delete it"
        )
    return value


def record_file(results_dir: Path | str, record: dict[str, Any], name: str) -> Path:
    """The file ``name`` (``curve.csv``, ``model.zip``) of a record's run directory, checked
    to lie inside ``<results_dir>/runs`` once every symbolic link is resolved.

    Raises:
        RecordError: the record's id is not a run id, or the path leads elsewhere.
    """
    runs = Path(results_dir) / "runs"
    rid = check_run_id(record.get("run_id"), runs / "?" / RECORD)
    path = runs / rid / name
    if not path.resolve().is_relative_to(runs.resolve()):
        raise RecordError(
            f"{path} leads outside {runs} (to {path.resolve()}): accepted files inside the "
            "results dir only; remove the link"
        )
    return path


def inside_runs(directory: Path) -> Path:
    """``directory`` (``<results_dir>/runs/<run_id>``) if it stays inside ``runs`` once every
    symbolic link is resolved: a run directory linked elsewhere is neither aggregated nor
    skipped as done.

    Raises:
        RecordError: naming the link and where it leads.
    """
    runs = directory.parent
    if directory.is_symlink() and not directory.resolve().is_relative_to(runs.resolve()):
        raise RecordError(
            f"{directory} leads outside {runs} (to {directory.resolve()}): accepted run "
            "directories inside the results dir only; remove the link"
        )
    return directory


RecordState = Literal["missing", "failed", "stale", "done"]
"""Where a run stands: no readable record; a failed one; done by other code; done."""


def record_state(run: RunConfig, warn: bool = False) -> tuple[RecordState, dict[str, Any] | None]:
    """The run's state and its record (None when missing).

    ``stale``: a done record whose ``code_fingerprint`` is not the current code's. It counts
    as missing (the run trains again and replaces it) unless ``run.reuse_records``, which
    makes it ``done``. A done record without its model counts as missing too: figures and
    evaluation load it.
    """
    path = inside_runs(run_dir(run)) / RECORD
    if not path.is_file():
        return "missing", None
    try:
        record = read_record(path)
    except RecordError as err:
        # Corrupt or from another version: the run is missing, and training it again
        # replaces the file (atomically). ``warn``: say so, in one line (a sweep asks once
        # before it launches; its progress monitor asks every few seconds, silently).
        if warn:
            print(
                f"mu2e-ablate: warning: {err}; the run counts as missing",
                file=sys.stderr,
                flush=True,
            )
        return "missing", None
    if record["status"] != "done":
        return "failed", record
    if not (path.parent / "model.zip").is_file():
        return "missing", None
    if record["code_fingerprint"] != code_fingerprint() and not run.reuse_records:
        return "stale", record
    return "done", record


def done_record(run: RunConfig) -> dict[str, Any] | None:
    """The run's record if it is done by the current code (or ``reuse_records``), else None;
    an unreadable record is named in one warning line."""
    state, record = record_state(run, warn=True)
    return record if state == "done" else None


def stale_note(record: dict[str, Any]) -> str:
    """Which code made a stale record: its fingerprint and commit against the current ones."""
    commit = record.get("versions", {}).get("git_commit", "unknown")
    return (
        f"made by other code (fingerprint {record['code_fingerprint']}, commit {commit[:12]}; "
        f"now {code_fingerprint()})"
    )
