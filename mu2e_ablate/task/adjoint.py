"""The closed loop's reverse-mode pass: ``closed_loop_adjoint`` differentiates a loop that
``kernels.advance_spills`` stepped under any actor (the BPTT of ``task.actor_loop``), from
what that forward pass recorded, through the same helpers of ``kernels.py`` (the screening,
the integration sub-step, the SDF of the sums), so both passes take the same branches.

The kernel is compiled from ``kernels.py``'s helpers and constants (the memory columns, the
feature codes), and numba's on-disk cache (``cache=True``) is invalidated only when the
cached function's own file changes (``kernels.py``'s docstring). So that an edit of
``kernels.py`` recompiles it as well, the kernel is built by ``_compiled`` as a closure over
the SHA-256 of ``kernels.py`` (``KERNELS_SOURCE``): numba's cache key hashes the contents
of a cached closure's cells beside its bytecode (``tests/test_adjoint_cache.py``).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from pathlib import Path

import numba
import numpy as np

from mu2e_ablate.task import kernels
from mu2e_ablate.task.kernels import (
    _ERROR,
    _ERROR_SUM,
    _PREV_ACTION,
    _PREV_ERROR,
    _PREV_RATE,
    _RATE,
    MEMORY_COLUMNS,
    UNKNOWN_CODE,
    Column,
    integrate_substep,
    screen,
    sdf_of_sums,
)

KERNELS_SOURCE = hashlib.sha256(Path(kernels.__file__).read_bytes()).hexdigest()
"""SHA-256 of ``kernels.py``, the source of the helpers the adjoint is compiled with."""


def _compiled(kernels_source: str) -> Callable[..., tuple[np.ndarray, np.ndarray]]:
    """``closed_loop_adjoint`` cached under ``kernels_source`` (the digest of the helpers'
    file) beside its own file."""

    @numba.njit(cache=True, nogil=True)
    def closed_loop_adjoint(
        uncontrolled: np.ndarray,
        screen_decay: np.ndarray,
        transit: np.ndarray,
        nominal_bin: float,
        half_c2: float,
        actuator_gain: float,
        latency: int,
        fill_bins: int,
        codes: np.ndarray,
        index: np.ndarray,
        divisor: np.ndarray,
        feedback: np.ndarray,
        pole_squared: float,
        applied: np.ndarray,
        screened_start: np.ndarray,
        extracted_start: np.ndarray,
        delivered: np.ndarray,
        inside: np.ndarray,
        jacobian: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray]:
        """SDF of each spill (B,) and its derivative with respect to every command the actor
        computed, before the clip (B, n_steps): *reverse-mode* differentiation of a loop that
        ``advance_spills`` stepped under any actor, from what that forward pass recorded.

        Recorded per spill and step (B, n_steps): the command the actuator applied, the
        screened command and the extracted fraction at the step's start, the delivered rate,
        whether the actor's command lay in [-1, 1]; and ``jacobian`` (B, n_steps, n_columns),
        d command / d scaled feature at each step. The sub-steps of a step are recomputed from
        its start with the same helpers, so the running maximum's choices are the forward's.

        The adjoints (bar quantities: d SDF_b / d quantity) run from the last step to the first
        through each part of the step in reverse: the features' observation, the monitor, the
        sub-steps, the actuator, then the actor, whose adjoint enters its input features' state.
        The conventions at kinks are the linear loop's (the clip, the running maximum's latest
        maximiser, the Over1 share without a derivative).
        """
        _ = kernels_source  # read, so in the closure: numba's cache key (above)
        n_spills, n_steps = delivered.shape
        substeps = screen_decay.shape[0]
        n_lags = transit.shape[1]
        n_cols = codes.shape[0]
        n_res = feedback.shape[0]
        n_live = n_steps - fill_bins
        sdf = np.empty(n_spills)
        command_adjoint = np.zeros((n_spills, n_steps))
        m_bar = np.empty(MEMORY_COLUMNS)
        pending_bar = np.empty(latency)
        arrivals_bar = np.empty(n_lags)
        res_bar = np.empty(n_res)
        prev_res_bar = np.empty(n_res)
        slope = np.empty(substeps)
        new_max = np.empty(substeps, np.bool_)
        for b in range(n_spills):
            sum1 = sum2 = 0.0
            for t in range(fill_bins, n_steps):
                sum1 += delivered[b, t]
                sum2 += delivered[b, t] * delivered[b, t]
            sdf[b] = sdf_of_sums(sum1, sum2, n_live)
            sum1_bar = 2.0 * sum1 / (n_live * sum2)
            sum2_bar = -sum1 * sum1 / (n_live * sum2 * sum2)
            m_bar[:] = 0.0
            pending_bar[:] = 0.0
            arrivals_bar[:] = 0.0
            res_bar[:] = 0.0
            prev_res_bar[:] = 0.0
            extracted_bar = 0.0
            screened_bar = 0.0
            for t in range(n_steps - 1, -1, -1):
                live = t >= fill_bins
                # 5. The features' observation of x_t (error = x_t - 1 and rate = x_t when live,
                # both 0 during fill-up) and the SDF's sums, reversed.
                error_bar = m_bar[_ERROR] + m_bar[_ERROR_SUM]
                for r in range(n_res):
                    error_bar += res_bar[r]
                    now_bar = feedback[r] * res_bar[r] + prev_res_bar[r]
                    prev_res_bar[r] = -pole_squared * res_bar[r]
                    res_bar[r] = now_bar
                rate_bar = m_bar[_RATE]
                m_bar[_ERROR] = m_bar[_PREV_ERROR]
                m_bar[_PREV_ERROR] = 0.0
                m_bar[_RATE] = m_bar[_PREV_RATE]
                m_bar[_PREV_RATE] = 0.0
                x_bar = 0.0
                if live:
                    x_bar = error_bar + rate_bar + sum1_bar + 2.0 * delivered[b, t] * sum2_bar
                # 4. The monitor: delivered = arrivals[0] / nominal_bin, then the queue moved on.
                for k in range(n_lags - 1, 0, -1):
                    arrivals_bar[k] = arrivals_bar[k - 1]
                arrivals_bar[0] = x_bar / nominal_bin
                # 3. The sub-steps, recomputed from the step's start, then reversed.
                start = screened_start[b, t]
                running = extracted_start[b, t]
                base = t * substeps + 1
                for j in range(substeps):
                    now = screen(applied[b, t], start, screen_decay[j])
                    tune, extracted_in, running_after, is_max = integrate_substep(
                        uncontrolled[b, base + j], now, actuator_gain, half_c2, running
                    )
                    new_max[j] = is_max
                    slope[j] = -2.0 * half_c2 * tune * extracted_in * actuator_gain
                    running = running_after
                last = screen_decay[substeps - 1]
                applied_bar = screened_bar * (1.0 - last)
                start_bar = screened_bar * last
                running_bar = extracted_bar
                for j in range(substeps - 1, -1, -1):
                    flux_bar = 0.0
                    for k in range(n_lags):
                        flux_bar += arrivals_bar[k] * transit[j, k]
                    after_bar = running_bar + flux_bar
                    running_bar = -flux_bar
                    if new_max[j]:
                        now_bar = after_bar * slope[j]
                        applied_bar += now_bar * (1.0 - screen_decay[j])
                        start_bar += now_bar * screen_decay[j]
                    else:
                        running_bar += after_bar
                extracted_bar = running_bar
                screened_bar = start_bar
                # 2. The actuator: the latency queue and the action feature.
                action_bar = m_bar[_PREV_ACTION]
                m_bar[_PREV_ACTION] = 0.0
                if latency == 0:
                    action_bar += applied_bar
                else:
                    action_bar += pending_bar[latency - 1]
                    for q in range(latency - 1, 0, -1):
                        pending_bar[q] = pending_bar[q - 1]
                    pending_bar[0] = applied_bar
                # 1. The actor: its command before the clip, then its features' state.
                if not inside[b, t]:
                    continue
                command_adjoint[b, t] = action_bar
                for i in range(n_cols):
                    raw_bar = action_bar * jacobian[b, t, i] / divisor[i]
                    code = codes[i]
                    if code == Column.P:
                        m_bar[_ERROR] += raw_bar
                    elif code == Column.I:
                        m_bar[_ERROR_SUM] += raw_bar
                    elif code == Column.D:
                        m_bar[_ERROR] += raw_bar
                        m_bar[_PREV_ERROR] -= raw_bar
                    elif code == Column.Act:
                        m_bar[_PREV_ACTION] += raw_bar
                    elif code == Column.CD:
                        m_bar[_RATE] += raw_bar
                        m_bar[_PREV_RATE] -= raw_bar
                    elif code == Column.Over1:
                        pass  # the share has no derivative
                    elif code == Column.Ra:
                        res_bar[index[i]] += raw_bar
                    elif code == Column.Rb:
                        prev_res_bar[index[i]] += raw_bar
                    else:
                        raise ValueError(UNKNOWN_CODE)
        return sdf, command_adjoint

    return closed_loop_adjoint


closed_loop_adjoint = _compiled(KERNELS_SOURCE)
