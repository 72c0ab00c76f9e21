"""The tune-ramp quadrupole actuator, shared by every simulator backend.

The command ``a_t`` in [-1, 1] is held for one control step and applied after
``latency_steps`` steps; the beam-pipe eddy-current screening low-passes it (first order,
time constant ``1 / (2 pi f_c)``), solved exactly because the input is piecewise constant;
the tune then moves by ``actuator_gain`` per unit of the screened command.
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np
import torch

from mu2e_ablate.config.schema import SimConfig

Signal = TypeVar("Signal", torch.Tensor, np.ndarray, float)
"""A command or state: a batch of spills (torch), a step's turns (numpy) or one value."""


def screening_tau_ms(cfg: SimConfig) -> float:
    """Time constant of the screening low-pass [ms]."""
    return 1e3 / (2.0 * math.pi * cfg.screening_cutoff_hz)


def delay_command(
    pending: torch.Tensor, command: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Push ``command`` (B,) into the latency queue ``pending`` (B, L), oldest first.

    Returns:
        (command applied in this step, shape (B,); the new queue). With L = 0 the command
        applies at once and the (empty) queue is unchanged.
    """
    if pending.shape[1] == 0:
        return command, pending
    return pending[:, 0], torch.cat([pending[:, 1:], command[:, None]], dim=1)


def screened_response(applied: Signal, previous: Signal, decay: Signal) -> Signal:
    """Screened command a time t into a step: exact first-order response to ``applied``,
    held since the step began at the screened value ``previous``; ``decay`` = exp(-t / tau)."""
    return applied + (previous - applied) * decay
