"""Robustness: every done record's controllers scored on simulators they were not trained on.

``mu2e-ablate robustness [SWEEP] [overrides]`` takes the done records of a table's request
(``paper_table`` by default) and scores, on each shift of ``robustness.shifts``
(``mu2e_ablate.sim.shifts``) and on the record's own held-out spills:

- the agent, as trained (its ``model.zip``);
- the tuned PID, with the record's own gains (never tuned on the shifted simulator);
- PID+R, as tuned on the nominal simulator (its weights file stays keyed by it);
- the ceiling's actor (the BPTT run of the row's actor);
- the unregulated spill.

Each (record, shift) is cached in ``<results_dir>/robustness/<shift key>/<run_id>.json``,
keyed by both: the record's identity (run id, code fingerprint, creation time) and the
shift's spec. A rerun scores only what is missing; an entry of other code is scored again
unless ``reuse_records=true``. Entries are written atomically: a kill leaves none half
written. The jobs run in parallel (joblib's process pool, one torch thread each), one job
per (shift, setting seed), so one disturbance draw and one PID, PID+R and unregulated
spill serve every row of that seed.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from functools import lru_cache, partial
from pathlib import Path
from typing import Any

from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.schema import RunConfig
from mu2e_ablate.experiment.ceilings import ceiling_record
from mu2e_ablate.experiment.records import RecordError, record_file
from mu2e_ablate.experiment.requests import TableRequest
from mu2e_ablate.sim.shifts import NOMINAL, Shift, load_shift, shifted_disturbance, shifted_sim
from mu2e_ablate.util.atomic import write_text_atomic
from mu2e_ablate.util.provenance import code_fingerprint, stable_hash, utc_now, versions

CACHE_SCHEMA = 2
"""Version of a cache entry's layout; an entry of another version is scored again."""
CONTROLLERS = ("agent", "pid", "pidr", "noise", "ceiling")
"""What each (record, shift) entry scores, as ``sdf_<name>``."""
FIXED_CONTROLLERS = ("agent", "ceiling", "pid", "pidr")
"""Their fixed-point builds (``deploy``), as ``sdf_<name>_fixed`` (None: not exportable)."""


@dataclass(frozen=True)
class Subject:
    """A done record to score: its run's config, its record and its ceiling's record."""

    run: RunConfig
    record: dict[str, Any]
    ceiling: dict[str, Any]

    @property
    def run_id(self) -> str:
        return str(self.record["run_id"])

    @property
    def seed(self) -> int:
        return int(self.record["seed"])


def record_key(record: dict[str, Any]) -> dict[str, Any]:
    """What identifies a record's trained controller: a retrained run keeps its id, not this."""
    return {
        "run_id": record["run_id"],
        "code_fingerprint": record["code_fingerprint"],
        "created": record["created"],
    }


def cache_path(results_dir: str | Path, shift: Shift, rid: str) -> Path:
    """The cache entry of record ``rid`` on ``shift``."""
    return Path(results_dir) / "robustness" / shift.key / f"{rid}.json"


def cached_entry(
    results_dir: str | Path, shift: Shift, subject: Subject, reuse: bool
) -> dict[str, Any] | None:
    """The valid cache entry of ``subject`` on ``shift``, or None (missing, unreadable, of
    another record or shift, of other code unless ``reuse``)."""
    path = cache_path(results_dir, shift, subject.run_id)
    try:
        entry = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(entry, dict) or entry.get("schema_version") != CACHE_SCHEMA:
        return None
    if entry.get("record") != record_key(subject.record) or entry.get("shift_spec") != _spec(shift):
        return None
    if entry.get("ceiling") != record_key(subject.ceiling):
        return None
    if entry.get("deploy") != deploy_key(subject):
        return None
    from mu2e_ablate.controllers.gains import pidr_path

    if entry.get("pidr_file") != pidr_path(subject.run).name:  # PID+R tuned again
        return None
    if entry.get("code_fingerprint") != code_fingerprint() and not reuse:
        return None
    return entry


def deploy_key(subject: Subject) -> dict[str, Any]:
    """The fixed-point build an entry's ``sdf_*_fixed`` are of (the study's lists aside)."""
    out = asdict(subject.run.deploy)
    for key in ("word_bits", "realisations", "n_jobs"):
        out.pop(key)
    return out


def _spec(shift: Shift) -> Any:
    return json.loads(json.dumps(shift.spec()))  # as it reads back from JSON (tuples as lists)


def subjects_of(
    request: TableRequest, runs: dict[str, RunConfig], results_dir: str
) -> list[Subject]:
    """The request's done records with their ceilings, each checked to be scoreable.

    Raises:
        RecordError: no done record, records of several code versions (unless
            ``reuse_records``), or a record whose model file or ceiling is missing.
    """
    from mu2e_ablate.experiment.record_sets import check_one_code, load_records

    records = load_records(results_dir, request)
    done = [record for row in request.rows for record in records.done_of(row.run_ids)]
    if not done:
        how = (
            "run that -m command first"
            if request.name == "multirun"
            else f"run the sweep first (mu2e-ablate sweep {request.name})"
        )
        raise RecordError(
            f"no done run records of {request.name} under {Path(results_dir) / 'runs'} to score: {how}"
        )
    check_one_code(request, done)
    subjects: dict[str, Subject] = {}
    for record in done:
        if record["run_id"] in subjects:
            continue
        model = record_file(results_dir, record, "model.zip")
        if not model.is_file():
            raise RecordError(
                f"run {record['run_id']}'s model file {model} is missing: rerun its sweep to "
                "train it again (delete its record.json first)"
            )
        subjects[record["run_id"]] = Subject(
            runs[record["run_id"]], record, ceiling_record(results_dir, record)
        )
    return list(subjects.values())


@lru_cache(maxsize=512)
def _policy(path: str, algo: str, created: str, backend: str = "sb3") -> Any:
    """The trained policy in ``path`` (``created`` keys a retrained run apart), loaded once
    per worker process through the implementation that trained it (``backend``): the jobs
    of one setting seed share its rows' actors."""
    from mu2e_ablate.agents.algorithms import load_agent

    return load_agent({"algo": algo, "backend": backend}, Path(path)).policy


def _actor(results_dir: str, record: dict[str, Any], run: RunConfig) -> Callable[..., Any]:
    """A record's trained actor as a controller, with the resonators it was trained with."""
    from mu2e_ablate.agents.controller import PolicyController
    from mu2e_ablate.task.features import resonator_bank

    path = record_file(results_dir, record, "model.zip")
    policy = _policy(
        str(path), str(record["algo"]), str(record["created"]), str(record.get("backend", "sb3"))
    )
    return PolicyController(policy, record["features"], resonator_bank(run.state, run.sim))


def score_job(
    results_dir: str, shift: Shift, seed: int, subjects: Sequence[Subject], pidr: dict[str, Any]
) -> int:
    """Score ``subjects`` (all of setting ``seed``) on ``shift``; write one cache entry each.

    One disturbance per nominal simulator and spill count; each distinct controller (an
    actor by run id, the PID by its gains, PID+R by its file) runs once on it. Returns the
    number of entries written. Runs in a worker process: sets its own torch threads.
    """
    from mu2e_ablate.controllers.pid import PidController, PidGains
    from mu2e_ablate.experiment.run import evaluation_sim
    from mu2e_ablate.sim import make_model
    from mu2e_ablate.task.closed_loop import unregulated
    from mu2e_ablate.task.evaluate import heldout_episodes
    from mu2e_ablate.util.process import configure_process

    configure_process()
    groups: dict[tuple[str, int], list[Subject]] = {}
    for subject in subjects:
        nominal = evaluation_sim(subject.run)
        n = min(shift.episodes or subject.record["eval_episodes"], subject.record["eval_episodes"])
        groups.setdefault((stable_hash(asdict(nominal)), n), []).append(subject)
    written = 0
    for (_, n), members in groups.items():
        nominal = evaluation_sim(members[0].run)
        sim = shifted_sim(nominal, shift)
        scorer = _Scorer(
            make_model(sim), shifted_disturbance(sim, shift, heldout_episodes([seed], n))
        )
        for s in members:
            gains = PidGains(**s.record["pid_gains"])
            pidr_file = pidr[s.run_id]["file"]
            fixed = _fixed_sdfs(results_dir, s, pidr[s.run_id]["controller"], nominal, sim, scorer)
            sdf = {
                "agent": scorer(("actor", s.run_id), partial(_actor, results_dir, s.record, s.run)),
                "ceiling": scorer(
                    ("actor", s.ceiling["run_id"]), partial(_actor, results_dir, s.ceiling, s.run)
                ),
                "pid": scorer(("pid", *asdict(gains).values()), partial(PidController, gains)),
                "pidr": scorer(("pidr", pidr_file), partial(_same, pidr[s.run_id]["controller"])),
                "noise": scorer(("noise",), partial(_same, unregulated)),
            }
            entry = {
                "schema_version": CACHE_SCHEMA,
                "record": record_key(s.record),
                "ceiling": record_key(s.ceiling),
                "row_seed": seed,
                "shift": shift.name,
                "shift_key": shift.key,
                "shift_spec": _spec(shift),
                "episodes": n,
                # The controllers are the nominal simulator's: PID gains and PID+R as tuned
                # there, and the gains files stay keyed by it; the shifted one is evaluated.
                "nominal_sim": asdict(nominal),
                "evaluated_sim": asdict(sim),
                "pid_gains": asdict(gains),
                "pidr_file": pidr_file,
                **{f"sdf_{k}": sdf[k] for k in CONTROLLERS},
                "deploy": deploy_key(s),
                **{f"sdf_{k}_fixed": fixed.get(k) for k in FIXED_CONTROLLERS},
                "code_fingerprint": code_fingerprint(),
                "versions": versions(),
                "created": utc_now(),
            }
            write_text_atomic(
                cache_path(results_dir, shift, s.run_id), json.dumps(entry, indent=2) + "\n"
            )
            written += 1
    return written


def _fixed_sdfs(
    results_dir: str, s: Subject, pidr: Any, nominal: Any, sim: Any, scorer: _Scorer
) -> dict[str, float]:
    """The mean held-out SDF on ``sim`` of each exportable controller's fixed-point build at
    the ``deploy`` config's word lengths, its state words sized on the nominal simulator's
    training spills (as it would be deployed: built once, then run on the shifted machine)."""
    from mu2e_ablate.deploy.emulate import FixedStep, closed_loop
    from mu2e_ablate.studies.deployment import ranged, record_specs, spec_key, word_lengths

    deploy = s.run.deploy
    out = {}
    for kind, spec in record_specs(results_dir, s, pidr).items():
        realisation = deploy.realisation if spec.resonator_hz else "direct"
        key = ("fixed", spec_key(spec), realisation, stable_hash(deploy_key(s)))
        if key not in scorer.memo:
            plan = ranged(spec, realisation, nominal, s.seed, deploy.range_spills).plan(
                word_lengths(deploy)
            )
            trace = closed_loop(sim, scorer.disturbance, FixedStep(plan))
            scorer.memo[key] = float(trace.sdf(sim.fill_bins).mean())
        out[kind] = scorer.memo[key]
    return out


class _Scorer:
    """Held-out SDF of controllers on one disturbance, each distinct controller run once."""

    def __init__(self, model: Any, disturbance: Any) -> None:
        self.model, self.disturbance = model, disturbance
        self.memo: dict[Any, float] = {}

    def __call__(self, key: Any, make: Callable[[], Any]) -> float:
        """The mean SDF of the controller ``make()`` builds, known by ``key``."""
        from mu2e_ablate.task.closed_loop import run_closed_loop

        if key not in self.memo:
            trace = run_closed_loop(self.model, self.disturbance, make())
            # As the run's own evaluation: SDF per spill in float64, then the mean.
            self.memo[key] = float(trace.sdf(self.model.cfg.fill_bins).double().numpy().mean())
        return self.memo[key]


def _same(value: Any) -> Any:
    return value


def _pidr_of(subjects: Sequence[Subject], show_progress: bool) -> dict[str, dict[str, Any]]:
    """Each subject's PID+R, as tuned on its nominal simulator (read, or tuned once, then read)."""
    from mu2e_ablate.controllers.gains import pidr_path, tuned_pidr

    by_file: dict[str, Any] = {}
    out = {}
    for s in subjects:
        path = str(pidr_path(s.run))
        if path not in by_file:
            by_file[path] = tuned_pidr(s.run, show_progress)
        out[s.run_id] = {"file": Path(path).name, "controller": by_file[path]}
    return out


@dataclass(frozen=True)
class Job:
    """One (shift, setting seed) of scoring, with the subjects that have no valid entry."""

    shift: Shift
    seed: int
    subjects: tuple[Subject, ...]

    @property
    def cost(self) -> float:
        """Relative cost, to start the longest jobs first: a tracked spill weighs 25 reduced
        ones (an ordering weight, not a measured ratio; docs/performance.md, Robustness,
        has the costs per spill)."""
        per_spill = 25.0 if self.shift.set.get("backend") == "tracking" else 1.0
        return per_spill * (self.shift.episodes or 32) * len(self.subjects)


def plan_jobs(
    results_dir: str, shifts: Sequence[Shift], subjects: Sequence[Subject], reuse: bool
) -> list[Job]:
    """The jobs that score what has no valid cache entry, the longest first."""
    jobs = []
    for shift in shifts:
        for seed in sorted({s.seed for s in subjects}):
            todo = tuple(
                s
                for s in subjects
                if s.seed == seed and cached_entry(results_dir, shift, s, reuse) is None
            )
            if todo:
                jobs.append(Job(shift, seed, todo))
    # Longest first; a seed's jobs together, so a worker loads that seed's actors once.
    return sorted(jobs, key=lambda j: (-j.cost, j.seed))


def load_shifts(names: Sequence[str], subjects: Sequence[Subject]) -> list[Shift]:
    """The shifts by name or path, each checked on every subject's simulator before any work.

    Raises:
        ConfigError: an unknown shift, or one that makes a simulator invalid.
    """
    from mu2e_ablate.experiment.run import evaluation_sim

    shifts = [load_shift(n) for n in names]
    if len({s.name for s in shifts}) != len(shifts):
        raise ConfigError(
            f"robustness.shifts={list(names)} is invalid: accepted shifts of distinct names"
        )
    sims: dict[str, Any] = {}  # each distinct nominal simulator once
    for s in subjects:
        sim = evaluation_sim(s.run)
        sims.setdefault(stable_hash(asdict(sim)), sim)
    for shift in shifts:
        for sim in sims.values():
            shifted_sim(sim, shift)
    return shifts


def run_jobs(
    results_dir: str, jobs: Sequence[Job], pidr: dict[str, Any], n_jobs: int, show: bool
) -> int:
    """Run the jobs (in a process pool when ``n_jobs`` != 1) with progress; entries written."""
    from mu2e_ablate.util.progress import progress_bar

    total = sum(len(j.subjects) for j in jobs)
    written = 0
    with progress_bar(total, "robustness: score", show) as bar:
        if n_jobs == 1 or len(jobs) <= 1:
            for job in jobs:
                written += score_job(results_dir, job.shift, job.seed, job.subjects, pidr)
                bar.update(len(job.subjects), shift=job.shift.name)
            return written
        from joblib import Parallel, delayed

        workers = (os.cpu_count() or 1) if n_jobs == -1 else n_jobs
        results = Parallel(n_jobs=min(workers, len(jobs)), return_as="generator_unordered")(
            delayed(_job_with_name)(results_dir, job, pidr) for job in jobs
        )
        for name, count in results:
            written += count
            bar.update(count, shift=name)
    return written


def _job_with_name(results_dir: str, job: Job, pidr: dict[str, Any]) -> tuple[str, int]:
    return job.shift.name, score_job(results_dir, job.shift, job.seed, job.subjects, pidr)


def nominal_mismatches(
    entries: dict[tuple[str, str], dict[str, Any]], subjects: Sequence[Subject]
) -> list[str]:
    """Where the nominal shift's SDFs are not the records' own (they must be, exactly)."""
    out = []
    for s in subjects:
        entry = entries.get((NOMINAL, s.run_id))
        if entry is None or entry["episodes"] != s.record["eval_episodes"]:
            continue
        for name in CONTROLLERS:
            got, want = entry[f"sdf_{name}"], s.record[f"sdf_{name}"]
            if got != want:
                out.append(f"run {s.run_id} {name}: {got!r} here, {want!r} in its record")
    return out


@dataclass(frozen=True)
class Scores:
    """Every (shift, record) entry of a request, with what the table needs to name them."""

    results_dir: str
    request: TableRequest
    shifts: list[Shift]
    subjects: list[Subject]
    entries: dict[tuple[str, str], dict[str, Any]]
    """(shift name, run id) -> cache entry."""


def score_robustness(args: Sequence[str]) -> Scores:
    """``robustness [SWEEP] [overrides]``: score what is missing of the request's done
    records on its shifts (``bench.json`` gets the wall time); every entry, scored now or
    before. The command line writes the table and heatmap from it (``report.robustness``)."""
    from mu2e_ablate.experiment.named_sweeps import requested_plan
    from mu2e_ablate.experiment.records import check_results_dir
    from mu2e_ablate.util.bench_file import bench_path, write_bench

    start = time.perf_counter()
    request, plan = requested_plan(args)
    results_dir = plan.runs[0].results_dir
    check_results_dir(Path(results_dir))
    settings = plan.runs[0].robustness
    subjects = subjects_of(request, plan.distinct, results_dir)
    planned = {rid for row in request.rows for rid in row.run_ids}
    if len(planned) > len(subjects):
        print(
            f"robustness: {len(planned) - len(subjects)} of the {len(planned)} planned runs have "
            "no done record: scoring the others (rerun the sweep to train them)",
            flush=True,
        )
    shifts = load_shifts(settings.shifts, subjects)
    reuse = request.reuse_records
    jobs = plan_jobs(results_dir, shifts, subjects, reuse)
    todo = sum(len(j.subjects) for j in jobs)
    print(
        f"robustness: {len(subjects)} records x {len(shifts)} shifts, "
        f"{len(subjects) * len(shifts) - todo} scored before, {todo} to score",
        flush=True,
    )
    show = plan.runs[0].train.progress_bar
    if jobs:
        pidr = _pidr_of(subjects, show)
        run_jobs(results_dir, jobs, pidr, settings.n_jobs, show)
    entries = {}
    for shift in shifts:
        for s in subjects:
            entry = cached_entry(results_dir, shift, s, reuse)
            if entry is None:
                raise RecordError(
                    f"robustness entry {cache_path(results_dir, shift, s.run_id)} is missing after scoring"
                )
            entries[(shift.name, s.run_id)] = entry
    for line in nominal_mismatches(entries, subjects):
        print(
            f"mu2e-ablate: warning: the nominal shift differs from the record: {line}",
            file=sys.stderr,
        )
    wall = time.perf_counter() - start
    bench = bench_path(results_dir)
    table = _table_wall_s(bench)
    write_bench(
        bench,
        f"robustness_{request.stem}",
        {
            "wall_s": wall,
            "scored": todo,
            "records": len(subjects),
            "shifts": [s.name for s in shifts],
            "episodes_by_shift": {s.name: s.episodes for s in shifts if s.episodes},
            "tracking_particles": {
                s.name: s.set["tracking_particles"] for s in shifts if "tracking_particles" in s.set
            },
            "n_jobs": settings.n_jobs,
            "ratio_to_table_from_empty": wall / table
            if table and todo == len(subjects) * len(shifts)
            else None,
        },
    )
    print(f"robustness: {todo} scored in {wall:.0f} s", flush=True)
    return Scores(results_dir, request, shifts, subjects, entries)


def _table_wall_s(path: Path) -> float | None:
    """The wall time of ``make table`` from empty in the same bench file, if measured."""
    try:
        return float(json.loads(path.read_text())["sweep_paper_table_from_empty"]["wall_s"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
