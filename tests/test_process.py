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


PROBE = "importlib.util.find_spec('torch'); "
HOOKS = "sum(type(f).__name__ == '_ConfigureTorchOnImport' for f in sys.meta_path)"


@pytest.mark.parametrize(
    "torch_first, probe",
    [(False, False), (True, False), (False, True)],
    ids=["torch after", "torch before", "a probe of torch between"],
)
def test_one_torch_thread_and_no_argument_checks_whenever_torch_is_imported(torch_first, probe):
    """A probe (``importlib.util.find_spec``, as some packages make) between the call and the
    import does not use up the hook."""
    code = (
        f"{'import torch; ' if torch_first else ''}import importlib.util, sys; "
        "from mu2e_ablate.util.process import configure_process; "
        "configure_process(); configure_process(); "  # twice: the settings once, one hook
        f"{PROBE if probe else ''}"
        f"print('torch' in sys.modules, {HOOKS}); "
        f"{SETTINGS}; print({HOOKS})"
    )
    imported, settings, hooks_after = _python(code).splitlines()
    # the call itself imports nothing; a hook waits for torch unless it is there
    assert imported == f"{torch_first} {0 if torch_first else 1}"
    assert settings == "1 False"
    assert hooks_after == "0"  # gone once torch is imported


def test_an_input_check_exits_without_importing_torch():
    code = (
        "import sys; from mu2e_ablate.cli import main; "
        "code = main(['train.nope=1']); print(code, 'torch' in sys.modules)"
    )
    assert _python(code).splitlines()[-1] == "2 False"
