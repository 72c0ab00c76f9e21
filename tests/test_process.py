"""The process settings every entry point makes (``util.process.configure_process``): one
torch thread and no argument checks in ``torch.distributions``, whether torch is imported
before the call or after it; and a command that only checks its input does not import
torch at all."""

from __future__ import annotations

import subprocess
import sys

import pytest
from budgets import HUNG_S

SETTINGS = (
    "import torch; print(torch.get_num_threads(), torch.distributions.Distribution._validate_args)"
)


def _python(code: str) -> str:
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=HUNG_S
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout.strip()


@pytest.mark.parametrize("torch_first", [False, True], ids=["torch after", "torch before"])
def test_one_torch_thread_and_no_argument_checks_whenever_torch_is_imported(torch_first):
    before = "import torch; " if torch_first else ""
    code = (
        f"{before}import sys; from mu2e_ablate.util.process import configure_process; "
        "configure_process(); configure_process(); "  # twice: the settings once, no second hook
        "print('torch' in sys.modules); "
        f"{SETTINGS}"
    )
    imported, settings = _python(code).splitlines()
    assert imported == str(torch_first)  # the call itself imports nothing
    assert settings == "1 False"


def test_an_input_check_exits_without_importing_torch():
    code = (
        "import sys; from mu2e_ablate.cli import main; "
        "code = main(['train.nope=1']); print(code, 'torch' in sys.modules)"
    )
    assert _python(code).splitlines()[-1] == "2 False"
