"""Command line: ``mu2e-ablate [SUBCOMMAND] [key=value ...]``.

Without a subcommand the arguments go to the Hydra app (one run, or ``-m`` for a
multirun). Subcommands take the same ``key=value`` overrides:

- ``tune-pid``: gradient-tune the PID gains and write the gains file,
- ``baseline``: noise vs tuned PID on setting seeds 0..8, table and spill figure,
- ``bench``: the performance benchmark, written to ``<results_dir>/bench/bench.json``.

Overrides are validated before anything runs; a bad one prints one line naming the key
and what is accepted, exits with status 2, and writes nothing.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

import torch

from mu2e_ablate.config import ConfigError, RunConfig

SUBCOMMANDS = ("tune-pid", "baseline", "bench")


def _tune_pid(run: RunConfig) -> None:
    from mu2e_ablate.controllers.baseline import gains_path, tune_and_write

    gains, meta = tune_and_write(run)
    print(
        f"PID gains K_P={gains.kp:.5g} K_I={gains.ki:.5g} K_D={gains.kd:.5g}: tuning-set SDF "
        f"{meta['tuning_sdf_start']:.4f} -> {meta['tuning_sdf']:.4f}; wrote {gains_path(run)}"
    )


def _baseline(run: RunConfig) -> None:
    from mu2e_ablate.baseline_report import write_baseline_report

    write_baseline_report(run)


def _bench(run: RunConfig) -> None:
    from mu2e_ablate.bench import run_bench

    run_bench(run)


COMMANDS: dict[str, Callable[[RunConfig], None]] = {
    "tune-pid": _tune_pid,
    "baseline": _baseline,
    "bench": _bench,
}


def fail(message: str) -> int:
    print(f"mu2e-ablate: error: {message}", file=sys.stderr)
    return 2


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    torch.set_num_threads(1)
    from mu2e_ablate.compose import compose_run

    if args and args[0] in COMMANDS:
        try:
            _, run = compose_run(args[1:])
        except ConfigError as err:
            return fail(str(err))
        COMMANDS[args[0]](run)
        return 0
    if args and not args[0].startswith("-") and "=" not in args[0]:
        return fail(f"unknown subcommand {args[0]!r}: accepted {', '.join(SUBCOMMANDS)} or key=value overrides")
    multirun = any(a in ("-m", "--multirun") for a in args)
    if not multirun and not any(a.startswith("-") for a in args):
        try:
            compose_run(args)
        except ConfigError as err:
            return fail(str(err))
    from mu2e_ablate.app import app

    sys.argv = [sys.argv[0], *args]
    app()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
