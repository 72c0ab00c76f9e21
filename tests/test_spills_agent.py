"""``spills --controller agent``: spills regulated by a done record's trained actor. In a
file of its own because it reads the session's ``trained_rows`` (trained once per ``make
test`` for every file that asks), which tests/test_calibration.py does not need."""

from __future__ import annotations

import numpy as np

from mu2e_ablate.calibration.spill_file import SpillFormat
from mu2e_ablate.cli import EXIT_BAD_INPUT, main


def test_spills_regulated_by_a_records_agent_are_flatter(trained_rows, tmp_path, capsys):
    """``spills --controller agent --record RUN_DIR``: a done record's trained actor (the
    session's tiny ``trained_rows``) regulates the same spills on the record's simulator, and
    every one is flatter than unregulated; without a record, or with a directory that holds
    none, one line."""
    import json

    from mu2e_ablate.calibration.spill_file import read_spills
    from mu2e_ablate.task.metrics import sdf_numpy

    runs = sorted(
        p.parent
        for p in (trained_rows / "runs").glob("*/record.json")
        if json.loads(p.read_text()).get("status") == "done" and (p.parent / "model.zip").is_file()
    )
    assert runs
    results = f"results_dir={tmp_path / 'results'}"
    scores = {}
    for controller, extra in (("noise", []), ("agent", ["--record", str(runs[0])])):
        out = tmp_path / controller / "s.txt"
        out.parent.mkdir()
        args = ["spills", results, "--out", str(out), "--spills", "3", "--controller", controller]
        assert main([*args, *extra]) == 0
        files = sorted(out.parent.glob("s_*.txt"))
        assert f"controller={controller}" in files[0].read_text()
        scores[controller] = sdf_numpy(
            np.stack([s.rate for s in read_spills(files, SpillFormat(), 0.1)]), 5
        )
    assert np.all(scores["agent"] > scores["noise"] + 0.02), scores
    for extra, needle in (([], "needs --record"), (["--record", str(tmp_path)], "no record.json")):
        capsys.readouterr()
        args = ["spills", results, "--out", str(tmp_path / "x.txt"), "--controller", "agent"]
        assert main([*args, *extra]) == EXIT_BAD_INPUT
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err
