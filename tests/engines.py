"""Real engines started by the tests on this machine (loopback only): a PostgreSQL server."""

from __future__ import annotations

import glob
import os
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest


def _missing(what: str) -> None:
    """CI (``MU2E_REQUIRE_ENGINES=1``) must have the engine: fail there, skip elsewhere."""
    if os.environ.get("MU2E_REQUIRE_ENGINES") == "1":
        pytest.fail(f"{what} is required in CI (.ci/run installs it)")
    pytest.skip(f"{what} is not installed (.ci/run installs it)")


def _postgres_bin() -> Path | None:
    found = shutil.which("initdb")
    if found:
        return Path(found).parent
    candidates = sorted(glob.glob("/usr/lib/postgresql/*/bin/initdb"))
    return Path(candidates[-1]).parent if candidates else None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def postgres_server() -> Iterator[str]:
    """A throw-away PostgreSQL server on 127.0.0.1; yields its SQLAlchemy URL."""
    bindir = _postgres_bin()
    if bindir is None:
        _missing("PostgreSQL (Debian's postgresql)")
    assert bindir is not None
    # initdb refuses root: run the server as the postgres user, in a directory it can reach.
    as_user = ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []
    root = Path(tempfile.mkdtemp(prefix="mu2e-pg-", dir="/tmp"))
    root.chmod(0o777)
    data, port = root / "data", _free_port()
    run = dict(check=True, capture_output=True, text=True, timeout=300)
    subprocess.run(
        [*as_user, str(bindir / "initdb"), "-D", str(data), "-U", "postgres", "--auth=trust"], **run
    )
    options = f"-p {port} -k {root} -c listen_addresses=127.0.0.1"
    subprocess.run(
        [
            *as_user,
            str(bindir / "pg_ctl"),
            "-D",
            str(data),
            "-o",
            options,
            "-w",
            "-l",
            str(root / "server.log"),
            "start",
        ],
        **run,
    )
    try:
        yield f"postgresql+psycopg2://postgres@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run(
            [*as_user, str(bindir / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop"],
            capture_output=True,
            timeout=300,
        )
        shutil.rmtree(root, ignore_errors=True)


def _wait(check, what: str, ceiling_s: float = 300.0) -> None:
    """Wait until ``check()`` is true, polling; fail naming ``what`` after a generous ceiling."""
    import time

    deadline = time.time() + ceiling_s
    while time.time() < deadline:
        if check():
            return
        time.sleep(0.5)
    pytest.fail(f"{what} did not happen within {ceiling_s:.0f} s")


@contextmanager
def slurm_cluster() -> Iterator[dict[str, str]]:
    """A throw-away single-node SLURM cluster on 127.0.0.1 (Debian's slurm-wlm and munge):
    its own munged socket and key, its own ports and state directories, all under /tmp.
    Yields the environment (``SLURM_CONF``) a client needs to reach it."""
    daemons = [shutil.which(n) or f"/usr/sbin/{n}" for n in ("munged", "slurmctld", "slurmd")]
    if not all(Path(d).is_file() for d in daemons) or not shutil.which("sbatch"):
        _missing("SLURM (Debian's slurm-wlm and munge)")
    if os.geteuid() != 0:
        _missing("root, to start slurmd")
    munged, slurmctld, slurmd = daemons
    root = Path(tempfile.mkdtemp(prefix="mu2e-slurm-", dir="/tmp"))
    key = root / "munge.key"
    key.write_bytes(os.urandom(1024))
    key.chmod(0o400)
    socket_path = root / "munge.socket"
    run = dict(check=True, capture_output=True, text=True, timeout=120)
    subprocess.run(
        [
            munged,
            "--force",
            f"--key-file={key}",
            f"--socket={socket_path}",
            f"--pid-file={root / 'munged.pid'}",
            f"--log-file={root / 'munged.log'}",
            f"--seed-file={root / 'munged.seed'}",
        ],
        **run,
    )
    host = socket.gethostname().split(".")[0]
    for sub in ("ctld", "d"):
        (root / sub).mkdir()
    conf = root / "slurm.conf"
    conf.write_text(
        "\n".join(
            [
                "ClusterName=mu2etest",
                f"SlurmctldHost={host}(127.0.0.1)",
                "SlurmUser=root",
                "SlurmdUser=root",
                "AuthType=auth/munge",
                f"AuthInfo=socket={socket_path}",
                "CredType=cred/munge",
                f"SlurmctldPort={_free_port()}",
                f"SlurmdPort={_free_port()}",
                "ProctrackType=proctrack/linuxproc",
                "TaskPlugin=task/none",
                "ReturnToService=2",
                f"SlurmctldPidFile={root / 'slurmctld.pid'}",
                f"SlurmdPidFile={root / 'slurmd.pid'}",
                f"SlurmdSpoolDir={root / 'd'}",
                f"StateSaveLocation={root / 'ctld'}",
                f"SlurmctldLogFile={root / 'slurmctld.log'}",
                f"SlurmdLogFile={root / 'slurmd.log'}",
                "SchedulerType=sched/backfill",
                "SelectType=select/cons_tres",
                "SelectTypeParameters=CR_Core",
                "JobAcctGatherType=jobacct_gather/none",
                "AccountingStorageType=accounting_storage/none",
                "MpiDefault=none",
                f"NodeName={host} NodeAddr=127.0.0.1 CPUs={os.cpu_count() or 2} RealMemory=4000 State=UNKNOWN",
                f"PartitionName=test Nodes={host} Default=YES MaxTime=INFINITE State=UP",
            ]
        )
        + "\n"
    )
    env = {**os.environ, "SLURM_CONF": str(conf)}
    subprocess.run([slurmctld, "-f", str(conf)], env=env, **run)
    subprocess.run([slurmd, "-f", str(conf)], env=env, **run)

    def idle() -> bool:
        state = subprocess.run(["sinfo", "-h", "-o", "%T"], env=env, capture_output=True, text=True)
        return state.returncode == 0 and state.stdout.strip() == "idle"

    try:
        _wait(idle, "the SLURM node coming up idle")
        yield {"SLURM_CONF": str(conf)}
    finally:
        pids = [int(p.read_text().split()[0]) for p in root.glob("*.pid") if p.read_text().strip()]
        subprocess.run(["scontrol", "shutdown"], env=env, capture_output=True, timeout=60)
        for pid_file in root.glob("munged.pid"):
            subprocess.run(["kill", pid_file.read_text().strip()], capture_output=True)
        _wait(
            lambda: not any(Path(f"/proc/{pid}").exists() for pid in pids),
            "the SLURM daemons exiting",
            120,
        )
        shutil.rmtree(root, ignore_errors=True)
