"""Shifts: named changes of the simulator a trained controller is scored on, untrained.

A shift is a YAML file, ``conf/shift/<name>.yaml`` (a project's own ``./conf/shift/`` first,
as for every config group) or any ``.yaml`` path, applied on top of a run's own ``sim``. Its operations, each optional, are applied in this order:

- ``from_preset: {preset: P, keys: [k, ...]}``: take keys ``k`` from ``conf/sim/P.yaml``;
- ``set: {key: value}``: replace a ``SimConfig`` key;
- ``scale: {key: factor}``: multiply a numeric key (every element of a list key);
- ``add: {key: increment}``: add to a numeric key (every element of a list key);
- ``extra_lines: [{hz: f, tune: A}, ...]``: ripple lines beside the preset's (see below);
- ``episodes: n``: score only the first ``n`` held-out spills of each setting (the
  tracking backend's cost is per particle and spill).

Nothing else of the simulator changes: a frequency scale moves the ripple lines and keeps
every random draw, since the disturbance is drawn from the setting's and the spill's own
streams (``sim.seeding``) whatever the frequencies. An extra line does not join
``sim.ripple_hz``: that would change the number of draws of the setting's stream and so
redraw every other line and the noise. It is drawn from a stream of its own and added to
the tune, with the preset's spread between settings (``ripple_line_sigma``) and from spill
to spill (``episode_amplitude_jitter``, ``episode_phase_jitter``).

A controller scored on a shift is the one trained and tuned on the nominal simulator: its
resonators stay at the frequencies it was trained with (``state.resonator_hz``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.schema import SimConfig
from mu2e_ablate.sim.disturbance import Disturbance, Episode, draw_disturbance, substep_times_ms
from mu2e_ablate.util.provenance import stable_hash

NOMINAL = "nominal"
"""The identity shift: the simulator the controllers were trained on."""
OPERATIONS = ("description", "from_preset", "set", "scale", "add", "extra_lines", "episodes")
_LINE_TAG = 0x5A1F7
"""Tag of the extra lines' random streams (disjoint from ``sim.seeding``'s)."""


@dataclass(frozen=True)
class ExtraLine:
    """One ripple line beside the preset's: frequency [Hz], median tune amplitude [unit tune]."""

    hz: float
    tune: float


@dataclass(frozen=True)
class Shift:
    """A named change of the simulator (see the module docstring for each operation)."""

    name: str
    description: str = ""
    from_preset: tuple[str, tuple[str, ...]] | None = None
    set: dict[str, Any] = field(default_factory=dict)
    scale: dict[str, float] = field(default_factory=dict)
    add: dict[str, float] = field(default_factory=dict)
    extra_lines: tuple[ExtraLine, ...] = ()
    episodes: int | None = None
    """Held-out spills per setting scored under the shift (None: all of the record's)."""

    def spec(self) -> dict[str, Any]:
        """What the shift does, without its name and description (its identity)."""
        out = asdict(self)
        out.pop("name")
        out.pop("description")
        return out

    @property
    def key(self) -> str:
        """``<name>-<hash of the spec>``: a cache entry is valid for the spec it was made of."""
        return f"{self.name}-{stable_hash(self.spec(), 8)}"


def available_shifts() -> list[str]:
    """Names of the shifts: the package's ``conf/shift/*.yaml`` and a project's own
    (``./conf/shift/`` or ``$MU2E_CONF_DIR/shift/``, which come first)."""
    from mu2e_ablate.config.paths import option_files

    return list(option_files("shift"))


def _fail(name: str, what: str) -> ConfigError:
    return ConfigError(f"shift {name}: {what}")


def _sim_key(name: str, key: Any, numeric: bool = False) -> str:
    keys = {f.name: f.type for f in fields(SimConfig)}
    if key not in keys or key == "name":
        raise _fail(
            name, f"sim key {key!r} is unknown: accepted {sorted(k for k in keys if k != 'name')}"
        )
    if numeric and keys[key] not in ("int", "float", "list[float]"):
        raise _fail(name, f"sim.{key} is not numeric: scale and add accept numeric keys only")
    return str(key)


def _as_number(name: str, where: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise _fail(name, f"{where}={value!r} is invalid: accepted a number")
    return float(value)


def parse_shift(name: str, data: Any) -> Shift:
    """A ``Shift`` from a YAML mapping; every key and value is checked.

    Raises:
        ConfigError: naming the shift, the bad key or value and what is accepted.
    """
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise _fail(
            name, f"the file holds {type(data).__name__}: accepted a mapping of {OPERATIONS}"
        )
    unknown = sorted(set(map(str, data)) - set(OPERATIONS))
    if unknown:
        raise _fail(name, f"unknown operations {unknown}: accepted {list(OPERATIONS)}")
    preset = data.get("from_preset")
    from_preset = None
    if preset is not None:
        if not isinstance(preset, dict) or set(preset) != {"preset", "keys"}:
            raise _fail(name, "from_preset is invalid: accepted {preset: NAME, keys: [sim keys]}")
        from_preset = (str(preset["preset"]), tuple(_sim_key(name, k) for k in preset["keys"]))
    mappings = {}
    for op in ("set", "scale", "add"):
        value = data.get(op) or {}
        if not isinstance(value, dict):
            raise _fail(name, f"{op} is invalid: accepted a mapping of sim keys")
        mappings[op] = {_sim_key(name, k, numeric=op != "set"): v for k, v in value.items()}
    scale = {k: _as_number(name, f"scale.{k}", v) for k, v in mappings["scale"].items()}
    add = {k: _as_number(name, f"add.{k}", v) for k, v in mappings["add"].items()}
    lines = []
    for i, line in enumerate(data.get("extra_lines") or []):
        if not isinstance(line, dict) or set(line) != {"hz", "tune"}:
            raise _fail(name, f"extra_lines[{i}] is invalid: accepted {{hz: Hz, tune: unit tune}}")
        lines.append(
            ExtraLine(
                _as_number(name, f"extra_lines[{i}].hz", line["hz"]),
                _as_number(name, f"extra_lines[{i}].tune", line["tune"]),
            )
        )
    episodes = data.get("episodes")
    if episodes is not None and (
        isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1
    ):
        raise _fail(name, f"episodes={episodes!r} is invalid: accepted an integer >= 1")
    return Shift(
        name=name,
        description=str(data.get("description", "")),
        from_preset=from_preset,
        set=mappings["set"],
        scale=scale,
        add=add,
        extra_lines=tuple(lines),
        episodes=episodes,
    )


def load_shift(name_or_path: str) -> Shift:
    """The shift ``conf/shift/<name>.yaml``, or the one in a ``.yaml`` file at a path.

    Raises:
        ConfigError: the shift is unknown (the message lists the package's), or its file is
            unreadable or invalid.
    """
    from mu2e_ablate.config.paths import option_file

    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        found = option_file("shift", name_or_path)
        if found is None:
            raise ConfigError(
                f"shift {name_or_path!r} is unknown: accepted {available_shifts()} or a .yaml path"
            )
        path = found
    elif not path.is_file():
        raise ConfigError(
            f"shift file {path} does not exist: accepted {available_shifts()} or a .yaml path"
        )
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as err:
        raise _fail(path.stem, f"{path} is unreadable ({type(err).__name__})") from None
    return parse_shift(path.stem, data)


def _apply_number(value: Any, op: str, operand: float) -> Any:
    if isinstance(value, list):
        return [_apply_number(v, op, operand) for v in value]
    result = value * operand if op == "scale" else value + operand
    if isinstance(value, int) and not isinstance(value, bool):
        if result != int(result):
            raise ValueError(f"{result:g} is not an integer")
        return int(result)
    return float(result)


def shifted_sim(sim: SimConfig, shift: Shift) -> SimConfig:
    """``sim`` with the shift's key changes (its extra lines are added to the disturbance).

    Raises:
        ConfigError: the shifted simulator is invalid (a negative latency, a ripple line at or
            above the control loop's Nyquist frequency), naming the shift and the key.
    """
    values = asdict(sim)
    if shift.from_preset is not None:
        from mu2e_ablate.config.presets import load_sim_config

        preset, keys = shift.from_preset
        other = asdict(load_sim_config(preset))
        values.update({k: other[k] for k in keys})
    values.update(shift.set)
    for op in ("scale", "add"):
        for key, operand in getattr(shift, op).items():
            try:
                values[key] = _apply_number(values[key], op, operand)
            except ValueError as err:
                raise _fail(
                    shift.name, f"{op} of sim.{key}: {err}: accepted integer results"
                ) from None
    try:
        out = SimConfig(**values)
    except (ConfigError, TypeError) as err:
        raise _fail(shift.name, str(err)) from None
    nyquist = 0.5e3 / out.step_ms
    lines = [*out.ripple_hz, *(line.hz for line in shift.extra_lines)]
    if max(lines, default=0.0) >= nyquist or min(lines, default=1.0) <= 0.0:
        raise _fail(
            shift.name,
            f"ripple lines {lines} Hz are invalid: accepted frequencies in (0, {nyquist:g}) Hz, "
            "below the control loop's Nyquist frequency",
        )
    if any(line.tune < 0 for line in shift.extra_lines):
        raise _fail(shift.name, "extra_lines' tune amplitudes are invalid: accepted values >= 0")
    return out


def _extra_line_tune(
    sim: SimConfig, lines: Sequence[ExtraLine], episodes: Sequence[Episode]
) -> np.ndarray:
    """Tune of the extra lines on the sub-step grid, shape (B, n_samples) [unit tune]."""
    t_ms = substep_times_ms(sim)
    out = np.zeros((len(episodes), t_ms.size))
    for k, line in enumerate(lines):
        omega_t = 2.0 * np.pi * line.hz * 1e-3 * t_ms
        for row, ep in enumerate(episodes):
            setting = np.random.default_rng([_LINE_TAG, int(ep.setting_seed), k])
            amplitude = line.tune * np.exp(sim.ripple_line_sigma * setting.standard_normal())
            phase = setting.uniform(0.0, 2.0 * np.pi)
            spill = np.random.default_rng(
                [_LINE_TAG, int(ep.setting_seed), int(ep.purpose), int(ep.index), k]
            )
            amplitude *= 1.0 + sim.episode_amplitude_jitter * spill.standard_normal()
            phase += sim.episode_phase_jitter * spill.standard_normal()
            out[row] += amplitude * np.sin(omega_t + phase)
    return out


def shifted_disturbance(sim: SimConfig, shift: Shift, episodes: Sequence[Episode]) -> Disturbance:
    """The disturbance of ``episodes`` on the shifted simulator ``sim`` (``shifted_sim``):
    the preset's draws, plus the shift's extra lines."""
    disturbance = draw_disturbance(sim, episodes)
    if not shift.extra_lines:
        return disturbance
    extra = torch.as_tensor(
        _extra_line_tune(sim, shift.extra_lines, episodes), dtype=disturbance.tune.dtype
    )
    return replace(disturbance, tune=disturbance.tune + extra)
