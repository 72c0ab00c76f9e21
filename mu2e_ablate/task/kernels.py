"""The numba kernels of the reduced model's closed loop: one control step of B spills
(``advance_spills``, the env's step, driven by ``task.compiled_spills``), the features it
observes (``fill_observation``, ``column_value``) and the whole loop under a linear actor
with its exact gradient (``linear_closed_loop``, driven by ``task.linear_loop``).

They are in one file because numba's on-disk cache (``cache=True``) is invalidated only
when the file of the cached function changes, not the files of the functions it calls:
with ``column_value`` in another file, an edit of it would leave the other kernel running
its old compiled copy.
"""

from __future__ import annotations

import numba
import numpy as np

# Column codes of the kernels: the features of ``features.raw_feature`` and the two taps.
CODES = {"P": 0, "I": 1, "D": 2, "Act": 3, "CD": 4, "Over1": 5}
TAP_NOW, TAP_PREV = 6, 7

# Columns of ``CompiledSpills.memory``: the running quantities behind the features.
_ERROR, _ERROR_SUM, _PREV_ERROR, _RATE, _PREV_RATE, _PREV_ACTION, _OVER_ONE = range(7)
MEMORY_COLUMNS = 7


@numba.njit(cache=True, nogil=True)
def column_value(
    code: int,
    k: int,
    error: float,
    error_sum: float,
    prev_error: float,
    prev_action: float,
    rate: float,
    prev_rate: float,
    over_one: float,
    counted: int,
    res: np.ndarray,
    prev_res: np.ndarray,
) -> float:
    """Unscaled feature of column code ``code`` (resonator ``k`` for a tap), as
    ``features.raw_feature`` / ``resonator_taps``."""
    if code == 0:
        return error
    if code == 1:
        return error_sum
    if code == 2:
        return error - prev_error
    if code == 3:
        return prev_action
    if code == 4:
        return rate - prev_rate
    if code == 5:
        return over_one / max(counted, 1)
    if code == TAP_NOW:
        return res[k]
    return prev_res[k]


@numba.njit(cache=True, nogil=True)
def fill_observation(
    memory: np.ndarray,
    res: np.ndarray,
    prev_res: np.ndarray,
    counted: int,
    codes: np.ndarray,
    index: np.ndarray,
    divisor: np.ndarray,
    observation: np.ndarray,
) -> None:
    """The scaled features of every spill into ``observation`` (B, n_columns)."""
    for b in range(memory.shape[0]):
        m = memory[b]
        for i in range(codes.shape[0]):
            value = column_value(
                codes[i],
                index[i],
                m[_ERROR],
                m[_ERROR_SUM],
                m[_PREV_ERROR],
                m[_PREV_ACTION],
                m[_RATE],
                m[_PREV_RATE],
                m[_OVER_ONE],
                counted,
                res[b],
                prev_res[b],
            )
            observation[b, i] = value / divisor[i]


@numba.njit(cache=True, nogil=True)
def advance_spills(
    t: int,
    command: np.ndarray,
    uncontrolled: np.ndarray,
    monitor_noise: np.ndarray,
    screen_decay: np.ndarray,
    transit: np.ndarray,
    nominal_bin: float,
    half_c2: float,
    actuator_gain: float,
    fill_bins: int,
    extracted: np.ndarray,
    screened: np.ndarray,
    pending: np.ndarray,
    arrivals: np.ndarray,
    memory: np.ndarray,
    res: np.ndarray,
    prev_res: np.ndarray,
    feedback: np.ndarray,
    pole_squared: float,
    accumulator: np.ndarray,
    ema_alpha: float,
    delivered: np.ndarray,
    observed: np.ndarray,
    reward: np.ndarray,
) -> None:
    """Control step ``t`` of B spills under the clipped commands ``command`` (B,): updates
    the state arrays in place and writes x_t (delivered, observed) and the reward.
    ``ema_alpha < 0`` selects the running-sum reward."""
    substeps = screen_decay.shape[0]
    n_lags = transit.shape[1]
    latency = pending.shape[1]
    live = t >= fill_bins
    base = t * substeps + 1
    for b in range(command.shape[0]):
        # 2. The actuator: latency queue, then the screening low-pass within the step.
        action = command[b]
        memory[b, _PREV_ACTION] = action
        if latency == 0:
            applied = action
        else:
            applied = pending[b, 0]
            for q in range(latency - 1):
                pending[b, q] = pending[b, q + 1]
            pending[b, latency - 1] = action
        # 3. The sub-steps: tune, triangle, running maximum, flux into transit.
        start = screened[b]
        running = extracted[b]
        for j in range(substeps):
            now = applied + (start - applied) * screen_decay[j]
            tune = uncontrolled[b, base + j] + actuator_gain * now
            extracted_in = np.exp(-half_c2 * tune * tune)
            before = running
            if extracted_in >= running:
                running = extracted_in
            flux = running - before
            for k in range(n_lags):
                arrivals[b, k] += flux * transit[j, k]
        screened[b] = applied + (start - applied) * screen_decay[substeps - 1]
        extracted[b] = running
        # 4. The monitor: deliver the current bin, shift the transit queue.
        rate = arrivals[b, 0] / nominal_bin
        for k in range(n_lags - 1):
            arrivals[b, k] = arrivals[b, k + 1]
        arrivals[b, n_lags - 1] = 0.0
        seen = rate + monitor_noise[b, t]
        delivered[b] = rate
        observed[b] = seen
        # 5. The features observe x_t (error and rate are 0 during fill-up).
        error = seen - 1.0 if live else 0.0
        if live and seen >= 1.0:
            memory[b, _OVER_ONE] += 1.0
        for r in range(res.shape[1]):
            following = feedback[r] * res[b, r] - pole_squared * prev_res[b, r] + error
            prev_res[b, r] = res[b, r]
            res[b, r] = following
        memory[b, _PREV_ERROR] = memory[b, _ERROR]
        memory[b, _PREV_RATE] = memory[b, _RATE]
        memory[b, _ERROR] = error
        memory[b, _RATE] = seen if live else 0.0
        memory[b, _ERROR_SUM] += error
        # 6. The reward: -EMA of |e| or minus the running sum of |e|.
        magnitude = abs(error)
        if ema_alpha >= 0.0:
            accumulator[b] = ema_alpha * magnitude + (1.0 - ema_alpha) * accumulator[b]
        else:
            accumulator[b] += magnitude
        reward[b] = -accumulator[b]


@numba.njit(cache=True, nogil=True)  # nogil: threads of the caller (a heartbeat) run meanwhile
def linear_closed_loop(
    uncontrolled: np.ndarray,
    monitor_noise: np.ndarray,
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
    weights: np.ndarray,
    bias: float,
    with_gradient: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """SDF of each spill (B,) and its gradient (B, n_columns + 1) w.r.t. (w, b); the
    gradient is zeros of shape (B, 0) without ``with_gradient``."""
    n_spills = uncontrolled.shape[0]
    n_steps = monitor_noise.shape[1]
    substeps = screen_decay.shape[0]
    n_lags = transit.shape[1]
    n_cols = codes.shape[0]
    n_res = feedback.shape[0]
    n_par = n_cols + 1 if with_gradient else 0
    sdf = np.empty(n_spills)
    gradient = np.zeros((n_spills, n_par))
    # Tangents: d(quantity) / d(w_0 .. w_{n-1}, b), one row per quantity.
    d_extracted = np.empty(n_par)
    d_screened = np.empty(n_par)
    d_pending = np.empty((max(latency, 1), n_par))
    d_arrivals = np.empty((n_lags, n_par))
    d_error = np.empty(n_par)
    d_error_sum = np.empty(n_par)
    d_prev_error = np.empty(n_par)
    d_rate = np.empty(n_par)
    d_prev_rate = np.empty(n_par)
    d_prev_action = np.empty(n_par)
    d_res = np.empty((n_res, n_par))
    d_prev_res = np.empty((n_res, n_par))
    d_sum1 = np.empty(n_par)
    d_sum2 = np.empty(n_par)
    d_applied = np.empty(n_par)
    d_running = np.empty(n_par)
    d_before = np.empty(n_par)
    d_column = np.empty((n_cols, n_par))
    d_action = np.empty(n_par)
    d_new = np.empty(n_par)
    column = np.empty(n_cols)
    pending = np.empty(max(latency, 1))
    arrivals = np.empty(n_lags)
    res = np.empty(n_res)
    prev_res = np.empty(n_res)
    new_res = np.empty(n_res)
    for b in range(n_spills):
        u0 = uncontrolled[b, 0]
        extracted = np.exp(-half_c2 * u0 * u0)
        screened = 0.0
        pending[:] = 0.0
        arrivals[:] = 0.0
        error = error_sum = prev_error = rate = prev_rate = prev_action = 0.0
        over_one = 0.0
        counted = 0
        res[:] = 0.0
        prev_res[:] = 0.0
        sum1 = sum2 = 0.0
        for arr in (d_extracted, d_screened, d_error, d_error_sum, d_prev_error, d_rate):
            arr[:] = 0.0
        for arr in (d_prev_rate, d_prev_action, d_sum1, d_sum2):
            arr[:] = 0.0
        d_pending[:] = 0.0
        d_arrivals[:] = 0.0
        d_res[:] = 0.0
        d_prev_res[:] = 0.0
        for t in range(n_steps):
            # 1. The controller: a_t = clip(w . f + b) on the features up to x_{t-1}.
            action = bias
            for i in range(n_cols):
                code = codes[i]
                value = column_value(
                    code,
                    index[i],
                    error,
                    error_sum,
                    prev_error,
                    prev_action,
                    rate,
                    prev_rate,
                    over_one,
                    counted,
                    res,
                    prev_res,
                )
                column[i] = value / divisor[i]
                action += weights[i] * column[i]
                for p in range(n_par):
                    if code == 0:
                        dv = d_error[p]
                    elif code == 1:
                        dv = d_error_sum[p]
                    elif code == 2:
                        dv = d_error[p] - d_prev_error[p]
                    elif code == 3:
                        dv = d_prev_action[p]
                    elif code == 4:
                        dv = d_rate[p] - d_prev_rate[p]
                    elif code == 5:
                        dv = 0.0
                    elif code == TAP_NOW:
                        dv = d_res[index[i], p]
                    else:
                        dv = d_prev_res[index[i], p]
                    d_column[i, p] = dv / divisor[i]
            inside = -1.0 <= action <= 1.0
            action = min(max(action, -1.0), 1.0)
            for p in range(n_par):
                da = 0.0
                if inside:
                    da = 1.0 if p == n_cols else column[p]
                    for i in range(n_cols):
                        da += weights[i] * d_column[i, p]
                d_action[p] = da
            prev_action = action
            d_prev_action[:] = d_action
            # 2. The actuator: latency queue, then the screening low-pass within the step.
            if latency == 0:
                applied = action
                d_applied[:] = d_action
            else:
                applied = pending[0]
                d_applied[:] = d_pending[0]
                for q in range(latency - 1):
                    pending[q] = pending[q + 1]
                    d_pending[q] = d_pending[q + 1]
                pending[latency - 1] = action
                d_pending[latency - 1] = d_action
            # 3. The sub-steps: tune, triangle, running maximum, flux into transit.
            running = extracted
            d_running[:] = d_extracted
            base = t * substeps + 1
            for j in range(substeps):
                decay = screen_decay[j]
                now = applied + (screened - applied) * decay
                tune = uncontrolled[b, base + j] + actuator_gain * now
                extracted_in = np.exp(-half_c2 * tune * tune)
                before = running
                d_before[:] = d_running
                slope = -2.0 * half_c2 * tune * extracted_in * actuator_gain
                new_max = extracted_in >= running
                if new_max:
                    running = extracted_in
                flux = running - before
                for k in range(n_lags):
                    arrivals[k] += flux * transit[j, k]
                for p in range(n_par):
                    d_now = d_applied[p] + (d_screened[p] - d_applied[p]) * decay
                    if new_max:
                        d_running[p] = slope * d_now
                    d_flux = d_running[p] - d_before[p]
                    for k in range(n_lags):
                        d_arrivals[k, p] += d_flux * transit[j, k]
            # The screened command at the step's end: the last sub-step's value, recomputed.
            last = screen_decay[substeps - 1]
            screened = applied + (screened - applied) * last
            for p in range(n_par):
                d_screened[p] = d_applied[p] + (d_screened[p] - d_applied[p]) * last
            extracted = running
            d_extracted[:] = d_running
            # 4. The monitor: deliver the current bin, shift the transit queue.
            delivered = arrivals[0] / nominal_bin
            observed = delivered + monitor_noise[b, t]
            for p in range(n_par):
                d_new[p] = d_arrivals[0, p] / nominal_bin
            for k in range(n_lags - 1):
                arrivals[k] = arrivals[k + 1]
                d_arrivals[k] = d_arrivals[k + 1]
            arrivals[n_lags - 1] = 0.0
            d_arrivals[n_lags - 1] = 0.0
            live = t >= fill_bins
            if live:
                sum1 += delivered
                sum2 += delivered * delivered
                for p in range(n_par):
                    d_sum1[p] += d_new[p]
                    d_sum2[p] += 2.0 * delivered * d_new[p]
            # 5. The features observe x_t (d_new is d delivered = d observed; the error and
            # rate are 0 during fill-up, so are their tangents).
            if not live:
                d_new[:] = 0.0
            new_error = observed - 1.0 if live else 0.0
            new_rate = observed if live else 0.0
            if live:
                counted += 1
                if observed >= 1.0:
                    over_one += 1.0
            for r in range(n_res):
                new_res[r] = feedback[r] * res[r] - pole_squared * prev_res[r] + new_error
                for p in range(n_par):
                    d_next = feedback[r] * d_res[r, p] - pole_squared * d_prev_res[r, p] + d_new[p]
                    d_prev_res[r, p] = d_res[r, p]
                    d_res[r, p] = d_next
                prev_res[r] = res[r]
                res[r] = new_res[r]
            prev_error, prev_rate = error, rate
            error, rate = new_error, new_rate
            error_sum += new_error
            for p in range(n_par):
                d_prev_error[p] = d_error[p]
                d_prev_rate[p] = d_rate[p]
                d_error[p] = d_new[p]
                d_rate[p] = d_new[p]
                d_error_sum[p] += d_new[p]
        # SDF = <x>^2 / <x^2> = sum1^2 / (n sum2); d log SDF = 2 d sum1 / sum1 - d sum2 / sum2.
        n_live = n_steps - fill_bins
        sdf[b] = sum1 * sum1 / (n_live * sum2)
        for p in range(n_par):
            gradient[b, p] = sdf[b] * (2.0 * d_sum1[p] / sum1 - d_sum2[p] / sum2)
    return sdf, gradient
