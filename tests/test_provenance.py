"""What a record says of its making (``util.provenance``): the versions, the stable hash its
ids and keys are made of, the time stamps and the machine, each against what it reads."""

from __future__ import annotations

import hashlib
import os
import platform
import socket
from datetime import UTC, datetime, timedelta
from pathlib import Path

import gymnasium
import numpy
import stable_baselines3
import torch

import mu2e_ablate
from mu2e_ablate.util import provenance
from mu2e_ablate.util.provenance import (
    _listed,
    code_fingerprint,
    cpu_model,
    git_commit,
    installed_distributions,
    stable_hash,
    utc_now,
    versions,
)


def test_versions_are_the_libraries_the_commit_and_the_code_fingerprint():
    assert versions() == {
        "python": platform.python_version(),
        "torch": str(torch.__version__),
        "numpy": numpy.__version__,
        "gymnasium": gymnasium.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "mu2e_ablate": mu2e_ablate.__version__,
        "git_commit": git_commit(),
        "code_fingerprint": code_fingerprint(),
    }


def test_stable_hash_is_the_sha256_of_the_sorted_compact_json():
    # worked by hand: keys sorted, no spaces, a non-JSON value by its str()
    text = '{"a":[1,2.5],"b":{"c":"x","d":null},"p":"/tmp/f"}'
    want = hashlib.sha256(text.encode()).hexdigest()
    payload = {"b": {"d": None, "c": "x"}, "p": Path("/tmp/f"), "a": [1, 2.5]}
    assert stable_hash(payload) == want[:12]  # 12 digits unless told
    assert stable_hash(payload, 8) == want[:8]
    assert stable_hash(dict(reversed(list(payload.items())))) == want[:12]  # any dict order
    assert stable_hash({**payload, "a": [2.5, 1]}) != want[:12]  # a list's order counts


def test_utc_now_is_the_current_utc_time_to_the_second():
    before = datetime.now(UTC).replace(microsecond=0)
    stamp = utc_now()
    after = datetime.now(UTC)
    parsed = datetime.fromisoformat(stamp)
    assert parsed.utcoffset() == timedelta(0) and stamp.endswith("+00:00")
    assert parsed.microsecond == 0 and "." not in stamp
    assert before <= parsed <= after


def _cpuinfo(monkeypatch, tmp_path: Path, text: str | None) -> None:
    """``cpu_model`` reads ``text`` as /proc/cpuinfo (None: no such file)."""
    fake = tmp_path / "cpuinfo"
    if text is not None:
        fake.write_text(text)
    real = Path
    monkeypatch.setattr(provenance, "Path", lambda p: fake if p == "/proc/cpuinfo" else real(p))


def test_cpu_model_is_the_first_model_name_of_proc_cpuinfo(monkeypatch, tmp_path):
    _cpuinfo(
        monkeypatch,
        tmp_path,
        "processor\t: 0\nmodel\t\t: 1\nmodel name\t: AMD EPYC: 7B13  \n"
        "processor\t: 1\nmodel name\t: Another CPU\n",
    )
    assert cpu_model() == "AMD EPYC: 7B13"  # after the first colon, stripped


def test_without_a_model_name_cpu_model_is_the_platforms(monkeypatch, tmp_path):
    monkeypatch.setattr(platform, "processor", lambda: "the processor")
    monkeypatch.setattr(platform, "machine", lambda: "the machine")
    _cpuinfo(monkeypatch, tmp_path, "processor\t: 0\nmodel\t\t: 1\n")
    assert cpu_model() == "the processor"
    _cpuinfo(monkeypatch, tmp_path, None)  # no /proc/cpuinfo
    assert cpu_model() == "the processor"
    monkeypatch.setattr(platform, "processor", lambda: "")
    assert cpu_model() == "the machine"


def test_provenance_names_the_host_process_cpu_times_and_environment():
    started = utc_now()
    made = provenance.provenance(started)
    assert made.pop("started") == started
    finished = made.pop("finished")
    assert datetime.fromisoformat(started) <= datetime.fromisoformat(finished)
    assert finished.endswith("+00:00")
    assert made == {
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "cpu": cpu_model(),
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
        "environment_hash": stable_hash(installed_distributions(), 12),
        "environment": installed_distributions(),
    }


def test_a_listed_entry_is_the_file_itself_or_a_folder_above_it():
    entries = ("task", "config/schema.py")
    assert _listed(Path("task/kernels.py"), entries)
    assert _listed(Path("task/sub/deeper.py"), entries)
    assert _listed(Path("config/schema.py"), entries)
    assert not _listed(Path("config/schema_source.py"), entries)  # a name that starts alike
    assert not _listed(Path("tasks/kernels.py"), entries)
    assert not _listed(Path("config/compose.py"), entries)
    assert not _listed(Path("task/kernels.py"), ())
