"""The bench file, ``<results_dir>/bench/bench.json``: every measured speed and wall time.

Its one writer, ``write_bench``, merges a section into the file (atomically) with the
time it was measured, the software versions and the machine, so the benchmark, a named
sweep and the robustness scoring each add their own figures without losing the others'.
It sits low in the stack so any of them can write it without importing the others.
"""

from __future__ import annotations

import json
import os
import platform
from pathlib import Path
from typing import Any

from mu2e_ablate.util.atomic import write_text_atomic
from mu2e_ablate.util.provenance import utc_now, versions


def bench_path(results_dir: str | Path) -> Path:
    """The bench file of a results dir."""
    return Path(results_dir) / "bench" / "bench.json"


def write_bench(path: Path, section: str, figures: dict[str, Any]) -> dict[str, Any]:
    """Merge ``figures`` under ``section`` into the bench file (atomic replace)."""
    import torch  # here, not at the top: ``table`` imports this module and needs no torch

    data: dict[str, Any] = {}
    if path.is_file():
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError:
            data = {}
    data[section] = {**figures, "measured": utc_now()}
    data["versions"] = versions()
    data["machine"] = {
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "torch_threads": torch.get_num_threads(),
    }
    write_text_atomic(path, json.dumps(data, indent=2))
    return data
