"""Issue 35: ``calibrate`` and ``spills`` take only bounded inputs. Only regular files are
read, each to a bound of bytes and of line length; every count, size and range has an upper
end named in the error; a ``sim`` float that is finite but meaningless (1e308, a denormal)
is refused by its schema's range; text from outside (a file's name) stays text in the
fitted preset's header. Each refusal is one line, exit 2, nothing written, no hang."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from mu2e_ablate.calibration import spill_file
from mu2e_ablate.calibration.spill_file import comment_text, spill_text
from mu2e_ablate.cli import EXIT_BAD_INPUT, main
from mu2e_ablate.config.bounds import ConfigError
from mu2e_ablate.config.compose import compose_run

ROOT = Path(__file__).resolve().parents[1]


def _tree(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if not p.is_dir())


@pytest.fixture
def workdir(tmp_path, monkeypatch) -> Path:
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("MU2E_CONF_DIR", raising=False)
    return tmp_path


def _good(path: Path, n: int = 200) -> Path:
    """A valid two-column spill of ``n`` 0.1 ms samples."""
    path.write_text("".join(f"{0.1 * k:.1f} {5 + (k % 7)}\n" for k in range(n)))
    return path


def _refused(capsys, command: str, args: list[str], root: Path, *needles: str) -> str:
    """``command args`` exits 2 with one line holding every needle and writes nothing."""
    before = _tree(root)
    capsys.readouterr()
    assert main([command, *args, f"results_dir={root / 'results'}"]) == EXIT_BAD_INPUT
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mu2e-ablate: error:"), lines
    for needle in needles:
        assert needle in lines[0], (needle, lines[0])
    assert _tree(root) == before
    return lines[0]


# ------------------------------------------------------------------ files that are not


def test_a_fifo_is_refused_without_blocking(workdir):
    """A FIFO nobody writes to: the command returns 2 at once, in a subprocess that would
    otherwise block in open() or read() for ever (the generous timeout fails it then)."""
    fifo = workdir / "spill.txt"
    os.mkfifo(fifo)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("MU2E_CONF_DIR", None)
    try:
        done = subprocess.run(
            [sys.executable, "-m", "mu2e_ablate", "calibrate", str(fifo), "results_dir=r"],
            cwd=workdir,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
    except subprocess.TimeoutExpired:
        pytest.fail("calibrate blocked on a FIFO for 120 s")
    lines = done.stderr.strip().splitlines()
    assert done.returncode == EXIT_BAD_INPUT, done.stderr
    assert len(lines) == 1 and "is a FIFO" in lines[0] and "regular" in lines[0], lines
    assert _tree(workdir) == ["spill.txt"]


def test_a_device_or_a_directory_is_refused_before_any_read(workdir, capsys):
    _refused(capsys, "calibrate", ["/dev/zero"], workdir, "/dev/zero", "character device")
    _refused(capsys, "calibrate", [str(workdir)], workdir, "is a directory", "accepted")


def test_a_file_over_the_size_bound_is_refused_naming_it(workdir, capsys):
    big = workdir / "big.txt"
    with big.open("wb") as handle:  # sparse: no disk, and no memory if it is never read
        handle.truncate(spill_file.MAX_FILE_BYTES + 1)
    _refused(capsys, "calibrate", [str(big)], workdir, "big.txt", str(spill_file.MAX_FILE_BYTES))


def test_the_read_stops_at_the_bound_if_the_file_grew(tmp_path, monkeypatch):
    """The size its stat gave is not trusted: at most bound + 1 bytes are read."""
    path = tmp_path / "grows.txt"
    path.write_bytes(b"0 1\n" * 300)
    assert spill_file.read_bounded(path, limit=1200) == b"0 1\n" * 300
    with pytest.raises(spill_file.SpillFileError, match="at most 1199 bytes"):
        spill_file.read_bounded(path, limit=1199)
    real_fstat = os.fstat

    def shrunk(fd: int) -> os.stat_result:  # the size the stat saw before the file grew
        info = list(real_fstat(fd))
        info[6] = 10
        return os.stat_result(info)

    monkeypatch.setattr(spill_file.os, "fstat", shrunk)
    with pytest.raises(spill_file.SpillFileError, match="at most 100 bytes"):
        spill_file.read_bounded(path, limit=100)


def test_a_line_over_the_line_bound_names_its_line(workdir, capsys):
    lines = [f"{0.1 * k:.1f} 5" for k in range(200)]
    lines[3] = "0.3 " + "5" * spill_file.MAX_LINE_CHARS  # no newline for a long way
    path = workdir / "long.txt"
    path.write_text("\n".join(lines) + "\n")
    _refused(
        capsys, "calibrate", [str(path)], workdir, "long.txt:4", str(spill_file.MAX_LINE_CHARS)
    )


def test_values_beyond_the_range_and_spills_beyond_the_bins_are_refused(workdir, capsys):
    huge = _good(workdir / "huge.txt")
    huge.write_text(huge.read_text() + "20.0 1e308\n")
    _refused(capsys, "calibrate", [str(huge)], workdir, "huge.txt:201", "1e+15")
    far = workdir / "far.txt"
    far.write_text("0 1\n1e14 1\n")  # 1e15 bins of 0.1 ms if they were allocated
    _refused(capsys, "calibrate", [str(far)], workdir, "far.txt", str(spill_file.MAX_SPILL_BINS))


# ------------------------------------------------------------------ counts and ranges


@pytest.mark.parametrize(
    ("option", "needles"),
    [
        (["--max-harmonic", "1000000000"], ["--max-harmonic", "[1, 64]"]),
        (["--sim-spills", "1000000000"], ["--sim-spills", "[16, 4096]"]),
        (["--max-evaluations", "1000000000"], ["--max-evaluations", "[1, 10000]"]),
        (["--mains-hz", "1e308"], ["--mains-hz", "[10, 1000]"]),
        (["--mains-hz", "1e-320"], ["--mains-hz", "[10, 1000]"]),
        (["--mains-hz", "400", "--max-harmonic", "13"], ["Nyquist", "5000 Hz", "up to 12"]),
        (["--bin-ms", "1e-320"], ["--bin-ms", "[1e-06, 10] ms"]),
        (["--time-column", "1000000000"], ["--time-column", "[1, 256]"]),
        (["--bins", "1000000000"], ["--bins", "1 .. 200"]),
    ],
)
def test_calibrates_counts_and_ranges_are_bounded(workdir, capsys, option, needles):
    _refused(capsys, "calibrate", [str(_good(workdir / "s.txt")), *option], workdir, *needles)


def test_the_fits_batch_is_bounded_in_memory(workdir, capsys):
    """Each key within its own range (sim.substeps at the schema's 1000), their product not:
    the fit's batch of spills x samples is what memory holds, and is bounded."""
    _refused(
        capsys,
        "calibrate",
        [str(_good(workdir / "s.txt")), "sim.substeps=1000"],
        workdir,
        "samples",
        "sim.substeps",
        "at most",
    )


def test_too_many_spill_files_are_refused_before_any_is_read(workdir, capsys):
    many = [str(workdir / f"missing_{i}.txt") for i in range(spill_file.MAX_SPILL_FILES + 1)]
    _refused(capsys, "calibrate", many, workdir, str(spill_file.MAX_SPILL_FILES), "spill files")


@pytest.mark.parametrize(
    ("option", "needles"),
    [
        (["--spills", "1000000000"], ["--spills", "[1, 1000]"]),
        (["--spills", "1e9"], ["--spills", "[1, 1000]"]),
        (["--setting", "1000000000000"], ["--setting", "[0, 4294967295]"]),
        (["--setting", "-1"], ["--setting", "[0, 4294967295]"]),
        (["--spills", "1000", "sim.substeps=1000"], ["samples", "at most"]),
        (["sim.monitor_noise=1e308"], ["sim.monitor_noise", "[1e-9, 1]"]),
    ],
)
def test_spills_counts_and_ranges_are_bounded(workdir, capsys, option, needles):
    _refused(capsys, "spills", ["--out", str(workdir / "s.txt"), *option], workdir, *needles)


# ------------------------------------------------------------------ the sim group's floats


@pytest.mark.parametrize(
    "key",
    [
        "step_ms",
        "initial_circulating",
        "extracted_fraction",
        "triangle_factor",
        "ripple_line_sigma",
        "ripple_overall_sigma",
        "episode_amplitude_jitter",
        "episode_phase_jitter",
        "episode_timing_jitter_ms",
        "noise_tune_rms",
        "noise_tau_ms",
        "actuator_gain",
        "screening_cutoff_hz",
        "transit_delay_ms",
        "transit_tail_ms",
        "monitor_noise",
        "revolution_us",
        "sextupole_strength",
        "septum_sigma",
    ],
)
@pytest.mark.parametrize("value", ["1e308", "1e-320"])
def test_every_sim_float_refuses_the_extreme_and_the_denormal(key, value):
    """Each by its own range, named in the message (``a value in [lo, hi]`` or a fraction)."""
    with pytest.raises(ConfigError) as err:
        compose_run([f"sim.{key}={value}"])
    message = str(err.value)
    assert message.startswith(f"sim.{key}=") and " in [" in message, message


@pytest.mark.parametrize("key", ["ripple_hz", "ripple_tune"])
@pytest.mark.parametrize("value", ["1e308", "1e-320"])
def test_the_sim_lists_refuse_the_extreme_and_the_denormal(key, value):
    values = ",".join([value] + ["60.0" if key == "ripple_hz" else "1e-5"] * 4)
    with pytest.raises(ConfigError, match=rf"sim\.{key}=.* in \["):
        compose_run([f"sim.{key}=[{values}]"])


def test_every_shipped_preset_and_every_shift_is_inside_the_ranges():
    """The ranges hold the package's presets, the example's fitted ones, every shift of them
    and what the calibration's sampler builds (zero lines, unit noise)."""
    from dataclasses import replace

    from mu2e_ablate.config.presets import load_sim_config
    from mu2e_ablate.config.schema import SimConfig
    from mu2e_ablate.sim.shifts import available_shifts, load_shift, shifted_sim

    sims = [load_sim_config(p) for p in ("mu2e", "pathological")]
    for path in sorted((ROOT / "examples").glob("*/conf/sim/*.yaml")):
        sims.append(SimConfig(**yaml.safe_load(path.read_text())))
    assert len(sims) >= 4
    for sim in sims:
        for name in available_shifts():
            shifted_sim(sim, load_shift(name))
        replace(sim, noise_tune_rms=1.0, ripple_tune=[0.0] * len(sim.ripple_hz))


# ------------------------------------------------------------------ outside text stays text

HOSTILE = ["new\nline", "hash # name: x", "quote ' and \"", "back\\slash", "both\n# name: y"]


def test_comment_text_keeps_every_character_on_one_line():
    for text in [*HOSTILE, "nel\x85", "sep\u2028", "nul\x00", "lone\udcff"]:
        out = comment_text(text)
        assert out.isprintable() and len(out.splitlines()) == 1, repr(out)


def test_hostile_file_names_give_a_preset_that_loads(workdir, capsys):
    """Spill files named with a newline, ``#``, quotes and a backslash: the fitted preset
    loads (as YAML and by the search path), every header line is a comment, the keys are
    the fit's, and each name is in the header, escaped."""
    from mu2e_ablate.calibration.forward import unregulated_spills
    from mu2e_ablate.config.presets import load_sim_config
    from mu2e_ablate.config.schema import SimConfig
    from mu2e_ablate.sim import Episode
    from mu2e_ablate.sim.seeding import Purpose

    rates = unregulated_spills(
        load_sim_config("mu2e"), [Episode(s, Purpose.EVAL, 0) for s in range(len(HOSTILE))]
    )
    files = []
    for name, rate in zip(HOSTILE, rates):
        path = workdir / f"{name}.txt"
        path.write_text(spill_text(rate, 0.1, [f"spill {name}"]))
        files.append(str(path))
    args = [*files, "--name", "hostile", "--max-harmonic", "3", "--sim-spills", "16"]
    assert main(["calibrate", *args, "--max-evaluations", "3", "--accept-unconverged"]) == 0
    text = (workdir / "conf" / "sim" / "hostile.yaml").read_text()
    keys = {f.name for f in dataclasses.fields(SimConfig)}
    for line in text.splitlines():  # a comment, or a key of the simulator
        assert line.startswith("#") or line.split(":")[0] in keys, line
    header = [line for line in text.splitlines() if line.startswith("#")]
    body = [line for line in text.splitlines() if not line.startswith("#")]
    loaded = yaml.safe_load(text)
    assert set(loaded) == {line.split(":")[0] for line in body}
    assert loaded["name"] == "hostile" and "x" not in loaded and "y" not in loaded
    assert text.splitlines()[: len(header)] == header  # the header first, wholly comments
    for name in HOSTILE:
        assert comment_text(str(workdir / f"{name}.txt")) in text, name
    assert load_sim_config("hostile").name == "hostile"
    assert capsys.readouterr().err.count("mu2e-ablate: error") == 0


def test_a_spill_files_header_keeps_outside_text_in_its_comments(tmp_path):
    from mu2e_ablate.calibration.spill_file import SpillFormat, read_spill

    path = tmp_path / "s.txt"
    path.write_text(spill_text(np.ones(200), 0.1, ["command: --out 'a\n0.0,1e9'"]))
    assert np.allclose(read_spill(path, SpillFormat(), 0.1).rate, 1.0)


# ------------------------------------------------------------------ a broken model


def test_spills_of_a_truncated_model_is_one_line(trained_rows, workdir, capsys):
    """``spills --record RUN`` whose model.zip is cut in half: one line naming the file, exit
    2, nothing written (needs load_agent's check of the model file)."""
    record = next(
        p.parent
        for p in sorted((trained_rows / "runs").glob("*/record.json"))
        if json.loads(p.read_text()).get("status") == "done" and (p.parent / "model.zip").is_file()
    )
    run = workdir / "copy" / record.name  # a record lives in the directory of its run_id
    shutil.copytree(record, run)
    model = run / "model.zip"
    model.write_bytes(model.read_bytes()[: model.stat().st_size // 2])
    args = ["--out", str(workdir / "s.txt"), "--controller", "agent", "--record", str(run)]
    _refused(capsys, "spills", args, workdir, "model.zip")


@pytest.mark.parametrize("value", ["198", "10000", "-1"])
def test_the_judgements_replicates_are_bounded(workdir, capsys, value):
    _refused(
        capsys,
        "calibrate",
        [str(_good(workdir / "s.txt")), "--judge-replicates", value],
        workdir,
        "--judge-replicates",
        "[199, 9999]",
    )
