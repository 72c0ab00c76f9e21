"""``mu2e-ablate quantize [SWEEP] [overrides]``: what fixed point costs each exportable
controller of a request's done records (``studies.deployment``), per word length.

For every record, controller, realisation (``deploy.realisations``) and word length
(``deploy.word_bits``) it scores the fixed-point build in the loop on the record's held-out
spills, on its nominal simulator, beside the float step on the same spills. A controller
without resonators has one realisation (``direct``).

Each (record, controller) is cached in ``<results_dir>/quantization/<run_id>/<kind>.json``,
keyed by the record's identity, the controller's spec and the build settings; its entries are
one per (realisation, word length), so a rerun (or a longer ``word_bits``) scores only what is
missing. The jobs run in parallel, one per setting seed (its PID and PID+R serve each row).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from mu2e_ablate.experiment.requests import TableRequest
from mu2e_ablate.studies.deployment import KINDS
from mu2e_ablate.studies.robustness import Subject, record_key
from mu2e_ablate.util.atomic import write_text_atomic
from mu2e_ablate.util.provenance import code_fingerprint, utc_now, versions

CACHE_SCHEMA = 2


def cache_path(results_dir: str | Path, rid: str, kind: str) -> Path:
    return Path(results_dir) / "quantization" / rid / f"{kind}.json"


def entry_name(realisation: str, bits: int) -> str:
    return f"{realisation}/{bits}"


def _settings(deploy: Any) -> dict[str, Any]:
    """The build settings an entry depends on (not the study's lists or its pool)."""
    out = asdict(deploy)
    # The study sets the data and coefficient words itself, and keeps the input's and the
    # command's integer bits: those, not their fraction bits, are what its builds read.
    out["input_int_bits"] = deploy.data_bits - deploy.input_frac_bits
    out["output_int_bits"] = deploy.data_bits - deploy.output_frac_bits
    for key in ("word_bits", "realisations", "n_jobs", "realisation", "data_bits", "coef_bits"):
        out.pop(key)
    for key in ("input_frac_bits", "output_frac_bits"):
        out.pop(key)
    return out


def _subject_key(subject: Subject) -> dict[str, Any]:
    """What an entry's numbers depend on besides its controller's spec: the record, its
    ceiling, its PID+R's weights file, the build settings and the held-out spills."""
    from mu2e_ablate.controllers.gains import pidr_path

    return {
        "record": record_key(subject.record),
        "ceiling": record_key(subject.ceiling),
        "pidr_file": pidr_path(subject.run).name,
        "settings": _settings(subject.run.deploy),
        "episodes": int(subject.record["eval_episodes"]),
    }


def _key(subject: Subject, spec_json: dict[str, Any] | None) -> dict[str, Any]:
    return {**_subject_key(subject), "spec": spec_json}


def _of_subject(entry: dict[str, Any] | None, subject: Subject) -> bool:
    """Whether ``entry`` was scored for ``subject`` as it is now (its spec aside)."""
    if entry is None:
        return False
    key = dict(entry.get("key", {}))
    key.pop("spec", None)
    return key == _subject_key(subject)


def _read(path: Path) -> dict[str, Any] | None:
    try:
        entry = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return (
        entry if isinstance(entry, dict) and entry.get("schema_version") == CACHE_SCHEMA else None
    )


def _valid(entry: dict[str, Any] | None, key: dict[str, Any], reuse: bool) -> dict[str, Any] | None:
    if entry is None or entry.get("key") != key:
        return None
    if entry.get("code_fingerprint") != code_fingerprint() and not reuse:
        return None
    return entry


def realisations_of(spec_json: dict[str, Any], wanted: Sequence[str]) -> list[str]:
    """The realisations to score: one (direct) when there is no resonator."""
    return list(wanted) if spec_json["resonator_hz"] else ["direct"]


@dataclass(frozen=True)
class Job:
    """One setting seed's subjects, with the entries each (subject, kind) lacks."""

    seed: int
    subjects: tuple[Subject, ...]

    @property
    def cost(self) -> int:
        return len(self.subjects)


def score_job(
    results_dir: str, seed: int, subjects: Sequence[Subject], pidr: dict[str, Any], reuse: bool
) -> int:
    """Score what is missing of ``subjects`` (all of setting ``seed``); the fixed-point
    builds run in the loop (each distinct controller, realisation and word length once)."""
    import numpy as np

    from mu2e_ablate.deploy.cost import step_cost
    from mu2e_ablate.deploy.emulate import FixedStep, FloatStep, closed_loop
    from mu2e_ablate.experiment.run import evaluation_sim
    from mu2e_ablate.sim import draw_disturbance
    from mu2e_ablate.studies.deployment import ranged, record_specs, spec_key, word_lengths
    from mu2e_ablate.task.evaluate import heldout_episodes
    from mu2e_ablate.util.process import configure_process

    configure_process()
    memo: dict[tuple[str, str], list[float]] = {}  # (spec/sim/episodes key, entry) -> SDFs
    ranges: dict[tuple[str, str], Any] = {}
    spills: dict[tuple[str, int], Any] = {}
    builds = 0
    for s in subjects:
        sim = evaluation_sim(s.run)
        n = int(s.record["eval_episodes"])
        sim_key = json.dumps(asdict(sim), sort_keys=True)
        if (sim_key, n) not in spills:
            spills[(sim_key, n)] = draw_disturbance(sim, heldout_episodes([seed], n))
        disturbance = spills[(sim_key, n)]
        specs = record_specs(results_dir, s, pidr[s.run_id]["controller"])
        for kind in KINDS:
            if kind not in specs:
                document = {
                    "schema_version": CACHE_SCHEMA,
                    "key": _key(s, None),
                    "controller": kind,
                    "exportable": False,
                    "entries": {},
                    "code_fingerprint": code_fingerprint(),
                }
                write_text_atomic(
                    cache_path(results_dir, s.run_id, kind), json.dumps(document) + "\n"
                )
                continue
            spec = specs[kind]
            spec_json = json.loads(json.dumps(spec.to_json()))
            key = _key(s, spec_json)
            path = cache_path(results_dir, s.run_id, kind)
            entry = _valid(_read(path), key, reuse) or {"entries": {}}
            wanted = [
                (r, b)
                for r in realisations_of(spec_json, s.run.deploy.realisations)
                for b in s.run.deploy.word_bits
                if entry_name(r, b) not in entry["entries"]
            ]
            if not wanted and "sdf_float" in entry:
                continue
            realisations = realisations_of(spec_json, s.run.deploy.realisations)
            memo_key = f"{spec_key(spec)}|{hash(sim_key)}|{n}|{_settings(s.run.deploy)}"
            if (memo_key, "float") not in memo:
                trace = closed_loop(sim, disturbance, FloatStep(_program(spec)))
                memo[(memo_key, "float")] = trace.sdf(sim.fill_bins).tolist()
            for realisation in realisations:
                if (memo_key, realisation) not in ranges:
                    ranges[(memo_key, realisation)] = ranged(
                        spec, realisation, sim, seed, s.run.deploy.range_spills
                    )
            for realisation, bits in wanted:
                name = entry_name(realisation, bits)
                if (memo_key, name) not in memo:
                    plan = ranges[(memo_key, realisation)].plan(word_lengths(s.run.deploy, bits))
                    trace = closed_loop(sim, disturbance, FixedStep(plan))
                    memo[(memo_key, name)] = trace.sdf(sim.fill_bins).tolist()
                    builds += 1
                entry["entries"][name] = float(np.mean(memo[(memo_key, name)]))
            # The cost of each realisation at the deploy config's own words (the words
            # change it only through the divider's width).
            cost = {
                **entry.get("cost", {}),
                **{
                    r: step_cost(ranges[(memo_key, r)].plan(word_lengths(s.run.deploy))).to_json()
                    for r in realisations
                },
            }
            document = {
                "schema_version": CACHE_SCHEMA,
                "key": key,
                "row_seed": seed,
                "controller": kind,
                "sdf_float": float(np.mean(memo[(memo_key, "float")])),
                "entries": entry["entries"],
                "cost": cost,
                "code_fingerprint": code_fingerprint(),
                "versions": versions(),
                "created": utc_now(),
            }
            write_text_atomic(path, json.dumps(document, indent=2) + "\n")
    return builds


def _program(spec: Any) -> Any:
    from mu2e_ablate.deploy.program import build_program

    return build_program(spec, "direct")  # the float step is the same in both realisations


@dataclass(frozen=True)
class Quantization:
    """Every (record, controller) entry of a request, with what the table needs to name them."""

    results_dir: str
    request: TableRequest
    subjects: list[Subject]
    entries: dict[tuple[str, str], dict[str, Any]]
    """(run id, controller) -> cache entry."""
    word_bits: list[int]
    realisations: list[str]
    wall_s: float


def _missing(results_dir: str, s: Subject, reuse: bool) -> bool:
    """Whether a controller of ``s`` lacks an entry of a realisation or word length, or has
    one of another record, ceiling, PID+R, build or spills (the job checks each spec too)."""
    for kind in KINDS:
        entry = _read(cache_path(results_dir, s.run_id, kind))
        if entry is None or not _of_subject(entry, s):
            return True
        if entry.get("code_fingerprint") != code_fingerprint() and not reuse:
            return True
        spec = entry["key"].get("spec")
        if spec is None:  # not exportable (an MLP, SAC's squashed mean)
            continue
        reals = realisations_of(spec, s.run.deploy.realisations)
        if any(
            entry_name(r, b) not in entry["entries"] for r in reals for b in s.run.deploy.word_bits
        ):
            return True
        if any(r not in entry.get("cost", {}) for r in reals):
            return True
    return False


def score_quantization(args: Sequence[str]) -> Quantization:
    """Score what is missing of the request's done records; every entry, scored now or before."""
    from mu2e_ablate.experiment.named_sweeps import requested_plan
    from mu2e_ablate.experiment.records import RecordError, check_results_dir
    from mu2e_ablate.studies.robustness import _pidr_of, subjects_of
    from mu2e_ablate.util.progress import progress_bar

    start = time.perf_counter()
    request, plan = requested_plan(args)
    results_dir = plan.runs[0].results_dir
    check_results_dir(Path(results_dir))
    subjects = subjects_of(request, plan.distinct, results_dir)
    deploy = plan.runs[0].deploy
    reuse = request.reuse_records
    todo = [s for s in subjects if _missing(results_dir, s, reuse)]
    print(
        f"quantize: {len(subjects)} records x {len(deploy.word_bits)} word lengths x "
        f"{len(deploy.realisations)} realisations; {len(subjects) - len(todo)} records scored before, "
        f"{len(todo)} to score",
        flush=True,
    )
    show = plan.runs[0].train.progress_bar
    builds = 0
    if todo:
        pidr = _pidr_of(todo, show)
        jobs = [
            Job(seed, tuple(s for s in todo if s.seed == seed))
            for seed in sorted({s.seed for s in todo})
        ]
        n_jobs = deploy.n_jobs
        with progress_bar(len(todo), "quantize: score", show) as bar:
            if n_jobs == 1 or len(jobs) == 1:
                for job in jobs:
                    builds += score_job(results_dir, job.seed, job.subjects, pidr, reuse)
                    bar.update(len(job.subjects))
            else:
                from joblib import Parallel, delayed

                workers = (os.cpu_count() or 1) if n_jobs == -1 else n_jobs
                results = Parallel(n_jobs=min(workers, len(jobs)), return_as="generator_unordered")(
                    delayed(_job)(results_dir, job, pidr, reuse) for job in jobs
                )
                for count, scored in results:
                    builds += scored
                    bar.update(count)
    entries: dict[tuple[str, str], dict[str, Any]] = {}
    for s in subjects:
        for kind in KINDS:
            entry = _read(cache_path(results_dir, s.run_id, kind))
            if entry is None or entry.get("exportable") is False:
                continue
            if not _of_subject(entry, s):
                raise RecordError(
                    f"quantization entry {cache_path(results_dir, s.run_id, kind)} is of another record after scoring"
                )
            entries[(s.run_id, kind)] = entry
    wall = time.perf_counter() - start
    from mu2e_ablate.studies.robustness import _table_wall_s
    from mu2e_ablate.util.bench_file import bench_path, write_bench

    bench = bench_path(results_dir)
    table = _table_wall_s(bench)
    write_bench(
        bench,
        f"quantize_{request.stem}",
        {
            "wall_s": wall,
            "scored_records": len(todo),
            "fixed_point_builds": builds,
            "records": len(subjects),
            "word_bits": list(deploy.word_bits),
            "realisations": list(deploy.realisations),
            "n_jobs": deploy.n_jobs,
            "ratio_to_table_from_empty": wall / table
            if table and len(todo) == len(subjects)
            else None,
        },
    )
    print(
        f"quantize: {len(todo)} records scored ({builds} fixed-point builds) in {wall:.0f} s",
        flush=True,
    )
    return Quantization(
        results_dir,
        request,
        subjects,
        entries,
        list(deploy.word_bits),
        list(deploy.realisations),
        wall,
    )


def _job(results_dir: str, job: Job, pidr: dict[str, Any], reuse: bool) -> tuple[int, int]:
    return len(job.subjects), score_job(results_dir, job.seed, job.subjects, pidr, reuse)
