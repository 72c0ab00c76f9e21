"""Every count a user can give has an upper bound (issue 35, item 1): a key at 10^9 is one
line naming its range before any work, not an allocation the kernel ends at 14 GB."""

from __future__ import annotations

import dataclasses
import re
import typing

import pytest

from mu2e_ablate.cli import EXIT_BAD_INPUT, main
from mu2e_ablate.config import algo_schema, schema, study_schema
from mu2e_ablate.config.bounds import (
    AtLeast,
    Between,
    ConfigError,
    ListOf,
    Satisfies,
    field_bounds,
)
from mu2e_ablate.config.compose import compose_run

SCHEMA_MODULES = (schema, algo_schema, study_schema)


def _integer_fields() -> list[tuple[str, dataclasses.Field]]:
    """(class.field, field) of every int or list[int] field of every config schema."""
    out = []
    for module in SCHEMA_MODULES:
        for cls in vars(module).values():
            if not (dataclasses.is_dataclass(cls) and cls.__module__ == module.__name__):
                continue
            hints = typing.get_type_hints(cls)
            for f in dataclasses.fields(cls):
                if hints[f.name] in (int, list[int]):
                    out.append((f"{cls.__name__}.{f.name}", f))
    return out


def _bounded_above(bound: object) -> bool:
    if isinstance(bound, ListOf):
        return _bounded_above(bound.element)
    return isinstance(bound, Between | Satisfies) and not isinstance(bound, AtLeast)


BOUNDED_BY_ANOTHER_KEY = {"SimConfig.fill_bins": "below sim.n_steps - 1"}
"""Integer keys whose upper bound is a check against a bounded key (``_require``), each
exercised from the command line below."""


def test_every_integer_key_of_every_schema_has_an_upper_bound():
    """A new integer key with ``AtLeast`` alone (or no bound) fails here, by name."""
    fields = _integer_fields()
    assert len(fields) > 40  # the walk finds the schemas' keys (a broken walk passes nothing)
    unbounded = [name for name, f in fields if not any(_bounded_above(b) for b in field_bounds(f))]
    assert unbounded == list(BOUNDED_BY_ANOTHER_KEY)


@pytest.mark.parametrize(
    "override,said",
    [
        (["sim.n_steps=1000000000"], "sim.n_steps=1000000000 is invalid: accepted an integer in"),
        (["sim.latency_steps=5000"], "sim.latency_steps=5000 is invalid: accepted an integer in"),
        (["algo=sac", "algo.buffer_size=1e9"], "algo.buffer_size=1000000000 is invalid"),
        (["policy=nn", "policy.actor_hidden=[100000]"], "policy.actor_hidden=[100000] is inv"),
        (["sim.fill_bins=1000000"], "sim.fill_bins=1000000 is invalid: accepted an integer in"),
        (["eval.episodes=1000000"], "eval.episodes=1000000 is invalid: accepted an integer in"),
        # each within its own range, their product not: the batch's memory
        (["train.spills=4096", "sim.substeps=1000"], "train.spills=4096 is invalid: accepted at"),
        (["eval.episodes=4096", "sim.n_steps=40000"], "eval.episodes=4096 is invalid: accepted"),
        # a tuning simulates every setting seed at once: 4096 x 9 spills of 4300 sub-steps
        (["pid.tune_episodes=4096"], "pid.tune_episodes=4096 is invalid: accepted at most"),
        (["tune.pid_episodes=4096"], "tune.pid_episodes=4096 is invalid: accepted at most"),
        (["deploy.range_spills=4096", "sim.substeps=100"], "deploy.range_spills=4096 is inval"),
    ],
)
def test_a_count_past_its_bound_is_one_line_before_any_work(tmp_path, capsys, override, said):
    """Refused by the composition itself (a dropped check fails here, not by a run that
    allocates), then as the command's one line."""
    results = tmp_path / "results"
    with pytest.raises(ConfigError, match=re.escape(said.split(" is invalid")[0])):
        compose_run([f"results_dir={results}", *override])
    assert main([f"results_dir={results}", *override]) == EXIT_BAD_INPUT
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mu2e-ablate: error: "), lines
    assert said in lines[0], lines[0]
    assert not results.exists()


def test_the_sim_ranges_hold_every_value_the_calibration_tries():
    """The fit keeps its trial points strictly inside its own bounds (spreads in [0, 1.5],
    so ~1e-10 from 0; line amplitudes from 1e-8; the noise from 1e-9): each is a value the
    schema takes, or a calibration of spreads near 0 fails mid-fit."""
    from dataclasses import replace

    from mu2e_ablate.config.presets import load_sim_config

    sim = load_sim_config("mu2e")
    near_zero = {
        "ripple_line_sigma": 1e-10,
        "ripple_overall_sigma": 1e-10,
        "episode_amplitude_jitter": 1e-10,
        "episode_phase_jitter": 1e-10,
        "episode_timing_jitter_ms": 1e-10,
        "noise_tune_rms": 1e-9,
        "monitor_noise": 1e-5,
        "ripple_tune": [1e-8] * len(sim.ripple_tune),
    }
    for key, value in near_zero.items():
        replace(sim, **{key: value})  # raises ConfigError if refused
    replace(sim, ripple_line_sigma=1.5, ripple_overall_sigma=1.5)
    with pytest.raises(ConfigError, match="ripple_line_sigma"):
        replace(sim, ripple_line_sigma=1e-320)  # a denormal is still refused
