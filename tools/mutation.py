"""Mutation testing of the modules behind the table's numbers (issue 30), outside CI.

mutmut 3 (``MUTMUT``) mutates one module at a time and runs, for each mutant, only the tests
that exercise that module (``MODULES``, the one mapping module -> tests); of those, mutmut
runs the ones that call the mutated function (its stats pass records which do), stopping at
the first failure. Each module runs in a snapshot of its own under ``--workdir`` (mutmut
writes its mutated copy, ``mutants/``, there), never in the checkout, so the tests others
run meanwhile import the real sources.

    make mutation                                   # every module, 1 worker, HEAD
    .venv/bin/python tools/mutation.py --modules stats,shifts --workers 2
    .venv/bin/python tools/mutation.py --rev 4b8c078    # another commit's code and tests
    .venv/bin/python tools/mutation.py --tree           # the working tree's files, uncommitted too

Prints one line per module: killed (a test failed), timeout (mutmut's CPU limit: the mutant
looped), survived, no tests (no selected test calls the function), equivalent (listed in
``EQUIVALENT``, with why no test can tell them from the original) and the score, killed and
timeout over the mutants that are not equivalent; then each survivor's diff. Writes the
same as JSON to ``<workdir>/summary.json``. docs/mutation.md has the measured scores.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tarfile
import time
from dataclasses import dataclass
from io import BytesIO
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MUTMUT = "mutmut==3.8.1"
"""The tool, installed into the venv when missing (its config and result files are read
here, so the version is pinned)."""


@dataclass(frozen=True)
class Target:
    """A module to mutate and the pytest arguments that select the tests exercising it."""

    path: str
    tests: tuple[str, ...]


MODULES = {
    "stats": Target(
        "mu2e_ablate/report/stats.py",
        ("tests/test_stats.py", "tests/test_table.py"),
    ),
    "table": Target(
        "mu2e_ablate/report/table.py",
        # not the forest plot's labels (figures.py, 20 s a mutant under load)
        ("tests/test_table.py", "tests/test_latex.py", "-k", "not figures_draw_row_labels"),
    ),
    "metrics": Target(
        "mu2e_ablate/task/metrics.py",
        ("tests/test_features_rewards_metrics.py",),
    ),
    "shifts": Target(
        "mu2e_ablate/sim/shifts.py",
        # not the two that train a run first (a minute each, through the command line):
        # what they check of a shift is checked in process by the others
        (
            "tests/test_robustness.py",
            "-k",
            "not nominal_shift_reproduces and not bad_input_is_one_line",
        ),
    ),
    "provenance": Target(
        "mu2e_ablate/util/provenance.py",
        ("tests/test_fingerprint_scope.py", "tests/test_provenance.py"),
    ),
    "gains": Target(
        "mu2e_ablate/controllers/gains.py",
        # not test_pid.py, whose test of the tuned PID tunes for real (25 iterations) and
        # scores it on held-out spills, 10 s and more a mutant under load: what it checks of
        # the gains file test_gains.py checks with the tuning stood in for
        (
            "tests/test_gains.py",
            "tests/test_trust.py::test_gains_files_are_keyed_by_the_tuning_settings_and_the_code",
            "tests/test_trust.py::test_the_gains_keys_cover_every_input_of_the_pid_and_pidr_tunings",
        ),
    ),
}
"""Each module's tests: the files (or node ids) that call it in process. A file missing from
the snapshot (a test file newer than ``--rev``) is left out."""

_STATS = "mu2e_ablate.report.stats."
_METRICS = "mu2e_ablate.task.metrics."
_TABLE = "mu2e_ablate.report.table."
_SHIFTS = "mu2e_ablate.sim.shifts."
EQUIVALENT: dict[str, tuple[str, str]] = {
    _STATS + "x_mean_ci__mutmut_3": (
        "values = np.asarray(values, dtype=None)",
        "every caller passes floats (table._metric builds float arrays); of integers the "
        "bootstrap's means are the same floats",
    ),
    _STATS + "x_mean_ci__mutmut_5": (
        "values = np.asarray(values, )",
        "as mutmut_3: numpy's default dtype of a float array is float64",
    ),
    _STATS + "x_mean_ci__mutmut_18": (
        '("bca", "percentile")',
        "scipy.stats.bootstrap lower-cases its method (scipy/stats/_resampling.py)",
    ),
    _STATS + "x_mean_ci__mutmut_19": ('("BCA", "percentile")', "as mutmut_18"),
    _STATS + "x_mean_ci__mutmut_21": ('("BCa", "PERCENTILE")', "as mutmut_18"),
    _STATS + "x_mean_ci__mutmut_34": (
        "-                confidence_level=0.95,\n                 n_resamples=9999,",
        "drops confidence_level=0.95, scipy.stats.bootstrap's default",
    ),
    _STATS + "x_mean_ci__mutmut_35": (
        "-                n_resamples=9999,\n                 method=method,",
        "drops n_resamples=9999, scipy.stats.bootstrap's default",
    ),
    _STATS + "x_curve_band__mutmut_25": ('method="PERCENTILE"', "as x_mean_ci__mutmut_18"),
    _STATS + "x_sign_flip_p__mutmut_15": (
        ".reshape(n, -2)",
        "numpy (2.4) takes any negative size as the one inferred dimension, as -1",
    ),
    _STATS + "x_sign_flip_p__mutmut_23": (
        "means > abs(diff.mean()) - 1e-12",
        "> and >= differ only for a pattern whose |mean| is exactly |observed| - 1e-12; the "
        "tolerance exists so that the patterns equal to the observed one (up to rounding) "
        "count, and they are above the threshold under both",
    ),
    _METRICS + "x_band_variance_shares__mutmut_7": (
        "x = x * x.mean(axis=-1, keepdims=True)",
        "a share is a ratio of one spill's band powers: any positive scale of the spill "
        "cancels, so the division by the mean (x / mean) could be any scale",
    ),
    _METRICS + "x_band_variance_shares__mutmut_8": (
        "x = x / x.mean(axis=None, keepdims=True)",
        "as mutmut_7: the batch's mean is one positive scale of every spill",
    ),
    _METRICS + "x_band_variance_shares__mutmut_10": (
        "x = x / x.mean(keepdims=True)",
        "as mutmut_8",
    ),
    _METRICS + "x_band_variance_shares__mutmut_21": (
        "keepdims=True), )) ** 2",
        "rfft's default axis is -1",
    ),
    _METRICS + "x_band_variance_shares__mutmut_23": (
        "x - x.mean(axis=None, keepdims=True)",
        "after the division by its own mean every spill has mean 1, so the batch's mean is "
        "each spill's",
    ),
    _METRICS + "x_band_variance_shares__mutmut_25": (
        "x - x.mean(keepdims=True)",
        "as mutmut_23",
    ),
    _TABLE + "x__metric__mutmut_2": (
        "for r in recs], dtype=None)",
        "a record's metrics are numbers (read_record checks DONE_KEYS) or None, and None "
        "is turned into NaN before: numpy makes the same float array of them",
    ),
    _TABLE + "x__metric__mutmut_4": ("for r in recs], )", "as mutmut_2"),
    _TABLE + "x__metric__mutmut_6": (
        "if (r.get(key) is not None) or True else",
        "every done record holds every metric key (DONE_KEYS), and a float array makes a "
        "None NaN, as the branch it skips does",
    ),
    _TABLE + "x__with_holm__mutmut_33": (
        "if (math.isfinite(p)) or True else False",
        "the branch it skips gives False for a NaN p, and so does bool(nan < 0.05)",
    ),
    _TABLE + "x__with_holm__mutmut_35": (
        "bool(p <= 0.05)",
        "< and <= differ only for an adjusted p of exactly 0.05, which a t-test's p-value "
        "times a whole number reaches by no input a table holds (as sign_flip_p's mutmut_23)",
    ),
    _TABLE + "x_write_tables__mutmut_29": (
        "frame.to_csv(index=None)",
        "pandas writes the index only when index is true; None is not",
    ),
    _TABLE + "x_write_tables__mutmut_50": (
        "to_string(index=None,",
        "as mutmut_29, for to_string",
    ),
    _SHIFTS + "x_shifted_sim__mutmut_44": (
        "max(lines, default=1.0) >= nyquist",
        "the default is the largest of no line at all: any value in (0, Nyquist) accepts "
        "the empty list, and 1 Hz is below the Nyquist frequency of every step the "
        "simulator takes (a fraction of the 43 ms spill)",
    ),
    _SHIFTS + "x_shifted_sim__mutmut_50": (
        "min(lines, default=2.0) <= 0.0",
        "as mutmut_44, for the smallest: any positive default accepts the empty list",
    ),
    "mu2e_ablate.util.provenance.x_provenance__mutmut_21": (
        "stable_hash(dists, ),",
        "12 digits is stable_hash's default length",
    ),
    "mu2e_ablate.controllers.gains.x_write_gains__mutmut_6": (
        "sort_keys=None))",
        "PyYAML sorts the keys only when sort_keys is true; None is not",
    ),
    "mu2e_ablate.controllers.gains.x_tuned_pidr__mutmut_86": (
        "**meta}, sort_keys=None)",
        "as write_gains' mutmut_6",
    ),
    "mu2e_ablate.controllers.gains.x__show_sdf__mutmut_4": (
        "bar.update(sdf=",
        "Progress.update's n defaults to 1: update(1, sdf=...) is update(sdf=...)",
    ),
}
"""Mutants no test can tell from the original: mutmut's name -> (the mutated line as
``mutmut show`` prints it, why it is equivalent). A listed mutant whose line differs (the
module was edited, mutmut numbers its mutants anew) is reported as stale, not counted."""

STATUS = {
    1: "killed",
    3: "killed",
    0: "survived",
    5: "no tests",
    33: "no tests",
    36: "timeout",
    -24: "timeout",
    24: "timeout",
    152: "timeout",
    255: "timeout",
}
"""mutmut's exit codes (``mutmut.stats.status_by_exit_code``); any other is suspicious."""


def snapshot(workdir: Path, rev: str | None) -> None:
    """The repository's files at ``rev`` (``git archive``), or the working tree's files that
    git tracks or would (``None``), into ``workdir``; with the kernels' numba caches."""
    if rev is not None:
        archive = subprocess.run(
            ["git", "archive", "--format=tar", rev], cwd=REPO, capture_output=True, check=True
        ).stdout
        with tarfile.open(fileobj=BytesIO(archive)) as tar:
            tar.extractall(workdir, filter="data")
    else:
        listed = subprocess.run(
            ["git", "ls-files", "-z", "-c", "-o", "--exclude-standard"],
            cwd=REPO,
            capture_output=True,
            check=True,
        ).stdout.split(b"\0")
        for name in filter(None, listed):
            source = REPO / os.fsdecode(name)
            if source.is_file():
                (workdir / os.fsdecode(name)).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(source, workdir / os.fsdecode(name))
    # numba's caches are valid for a file of the same content (it hashes the source)
    for cache in (REPO / "mu2e_ablate").rglob("__pycache__/*.nb[ic]"):
        target = workdir / cache.relative_to(REPO)
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(cache, target)


def config(target: Target, workdir: Path) -> str:
    """mutmut's section of ``setup.cfg`` (read when pyproject.toml has no ``[tool.mutmut]``)."""
    tests = [t for t in target.tests if not t.startswith("tests/") or present(workdir, t)]
    lines = "\n    ".join(tests)
    return (
        "[mutmut]\n"
        "source_paths = mu2e_ablate\n"
        f"only_mutate = {target.path}\n"
        f"pytest_add_cli_args_test_selection =\n    {lines}\n"
        # no -n (one process per mutant), no cache of failed tests between mutants
        "pytest_add_cli_args =\n    -p\n    no:cacheprovider\n    -p\n    no:xdist\n"
    )


def present(workdir: Path, test: str) -> bool:
    return (workdir / test.split("::")[0]).is_file()


def run_module(name: str, target: Target, root: Path, args: argparse.Namespace) -> dict:
    """mutmut on one module in a fresh snapshot; its counts, survivors and time."""
    workdir = root / name
    shutil.rmtree(workdir, ignore_errors=True)
    workdir.mkdir(parents=True)
    commit = subprocess.run(
        ["git", "rev-parse", "--short", args.rev or "HEAD"],
        cwd=REPO, capture_output=True, text=True,
    ).stdout.strip() + ("" if args.rev else " + working tree")  # fmt: skip
    snapshot(workdir, args.rev)
    (workdir / "setup.cfg").write_text(config(target, workdir))
    # subprocesses of a test import the mutated copy too, never the checkout; made before
    # mutmut starts, since Python skips a sys.path entry that did not exist at its start
    (workdir / "mutants").mkdir()
    started = time.monotonic()
    command = [sys.executable, "-m", "mutmut", "run", "--max-children", str(args.workers)]
    with open(workdir / "mutmut.log", "wb") as log:
        try:
            code = subprocess.run(
                command, cwd=workdir, env=environment(workdir), stdout=log,
                stderr=subprocess.STDOUT, timeout=args.timeout_min * 60,
            ).returncode  # fmt: skip
        except subprocess.TimeoutExpired:
            code = -1
    seconds = time.monotonic() - started
    run = {"mutmut_exit": code, "seconds": seconds, "commit": commit}
    (workdir / "run.json").write_text(json.dumps(run))
    return summarize(target, workdir)


def environment(workdir: Path) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MUTANT")}
    env["PYTHONPATH"] = str(workdir / "mutants")
    return env


def summarize(target: Target, workdir: Path) -> dict:
    """The counts and survivors of a module's finished run in ``workdir``, with the mutants
    of ``EQUIVALENT`` counted apart."""
    env = environment(workdir)
    run = json.loads((workdir / "run.json").read_text())
    code, seconds, commit = run["mutmut_exit"], run["seconds"], run["commit"]
    meta = workdir / "mutants" / (target.path + ".meta")
    exit_codes = json.loads(meta.read_text())["exit_code_by_key"] if meta.is_file() else {}
    statuses = {
        m: STATUS.get(c, "not checked" if c is None else "suspicious")
        for m, c in exit_codes.items()
    }
    listed = [m for m in EQUIVALENT if m.startswith(module_name(target.path) + ".")]
    not_killed = [m for m, s in statuses.items() if s not in ("killed", "timeout", "not checked")]
    shown = diffs(workdir, sorted(set(not_killed) | {m for m in listed if m in statuses}), env)
    equivalent, stale = [], []
    for mutant in listed:
        line = EQUIVALENT[mutant][0]
        if mutant in statuses and line in shown[mutant]:
            if statuses[mutant] != "killed":
                equivalent.append(mutant)
        else:
            stale.append(mutant)
    kinds = ("killed", "timeout", "survived", "no tests", "suspicious", "not checked")
    counts = {s: 0 for s in kinds}
    survivors = []
    for mutant, status in sorted(statuses.items()):
        if mutant in equivalent:
            continue
        counts[status if status in counts else "suspicious"] += 1
        if status not in ("killed", "timeout", "not checked"):
            survivors.append({"mutant": mutant, "status": status, "diff": shown[mutant]})
    counts["equivalent"] = len(equivalent)
    # a run stopped before its end (--timeout-min) scores the mutants it checked
    counted = len(statuses) - len(equivalent) - counts["not checked"]
    score = (counts["killed"] + counts["timeout"]) / counted if counted else float("nan")
    return {
        "module": target.path,
        "commit": commit,
        "tests": list(target.tests),
        "mutmut_exit": code,
        "seconds": round(seconds),
        "mutants": len(statuses),
        **counts,
        "score": score,
        "stale_equivalents": stale,
        "survivors": survivors,
    }


def module_name(path: str) -> str:
    return path.removesuffix(".py").replace("/", ".")


SHOW = (
    "import json, sys\n"
    "from mutmut.mutation.diff_apply import find_mutant, get_diff_for_mutant\n"
    "print(json.dumps({n: get_diff_for_mutant(n, path=find_mutant(n).path) for n in sys.argv[1:]}))"
)
"""``mutmut show`` of many mutants in one process: their diffs against the original."""


def diffs(workdir: Path, mutants: list[str], env: dict[str, str]) -> dict[str, str]:
    """Each mutant's diff against the original module (``mutmut show``)."""
    if not mutants:
        return {}
    shown = subprocess.run(
        [sys.executable, "-c", SHOW, *mutants],
        cwd=workdir, env=env, capture_output=True, text=True, check=True,
    ).stdout  # fmt: skip
    return json.loads(shown)


def ensure_mutmut() -> None:
    """Install ``MUTMUT`` into this interpreter's environment unless it is there."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        if version("mutmut") == MUTMUT.split("==")[1]:
            return
    except PackageNotFoundError:
        pass
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", MUTMUT], check=True)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--modules", default=",".join(MODULES), help="comma-separated names of MODULES"
    )
    parser.add_argument("--workers", type=int, default=1, help="mutants run at once")
    parser.add_argument("--rev", default="HEAD", help="the commit whose code and tests run")
    parser.add_argument(
        "--tree", action="store_const", const=None, dest="rev", help="the working tree instead"
    )
    parser.add_argument("--workdir", type=Path, default=Path("/tmp/mu2e-mutation"))
    parser.add_argument(
        "--summarize", action="store_true", help="count the finished runs in --workdir again"
    )
    parser.add_argument(
        "--timeout-min", type=float, default=30.0, help="a module's run is stopped after this"
    )
    args = parser.parse_args()
    names = args.modules.split(",")
    unknown = sorted(set(names) - set(MODULES))
    if unknown:
        parser.error(f"unknown modules {unknown}: accepted {list(MODULES)}")
    ensure_mutmut()
    args.workdir.mkdir(parents=True, exist_ok=True)
    results = []
    for name in names:
        if args.summarize:
            result = summarize(MODULES[name], args.workdir / name)
        else:
            result = run_module(name, MODULES[name], args.workdir, args)
        results.append(result)
        print(
            f"{result['module']}: {result['mutants']} mutants, killed {result['killed']}, "
            f"timeout {result['timeout']}, survived {result['survived']}, no tests "
            f"{result['no tests']}, suspicious {result['suspicious']}, not checked "
            f"{result['not checked']}, equivalent "
            f"{result['equivalent']}: score {100 * result['score']:.1f} % "
            f"({result['seconds']} s, commit {result['commit']}, mutmut exit "
            f"{result['mutmut_exit']})",
            flush=True,
        )
        for stale in result["stale_equivalents"]:
            print(f"  stale EQUIVALENT entry (its line is not the mutant's): {stale}")
    for result in results:
        for survivor in result["survivors"]:
            print(f"\n# {survivor['mutant']}: {survivor['status']}\n{survivor['diff']}")
    print(
        "\n| module | commit | mutants | killed | timeout | survived | no tests | equivalent "
        "| not checked | score | time |"
    )
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        print(
            f"| `{r['module'].removeprefix('mu2e_ablate/')}` | {r['commit']} | {r['mutants']} | "
            f"{r['killed']} | {r['timeout']} | {r['survived'] + r['suspicious']} | "
            f"{r['no tests']} | {r['equivalent']} | {r['not checked']} | "
            f"{100 * r['score']:.1f} % | {r['seconds']} s |"
        )
    summary = {"modules": results}
    (args.workdir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(f"\nwrote {args.workdir / 'summary.json'}")
    return 0 if all(r["mutmut_exit"] == 0 for r in results) else 1


if __name__ == "__main__":
    raise SystemExit(main())
