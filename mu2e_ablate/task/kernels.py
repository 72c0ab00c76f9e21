"""The numba kernels of the reduced model's closed loop: one control step of B spills
(``advance_spills``, the env's step, driven by ``task.compiled_spills``), the features it
observes (``fill_observation``) and the whole loop under a linear actor with its exact
gradient (``linear_closed_loop``, driven by ``task.linear_loop``).

The step is written once, in small helpers both kernels call: the actuator
(``delay_command``, ``screen``), one integration sub-step (``integrate_substep``), the
transit and the monitor (``spread_flux``, ``deliver_bin``), the features
(``observe_rate``, ``scaled_columns``). They are the value arithmetic of
``ReducedSpillModel.step``, ``features.observe`` / ``feature_vector`` and
``rewards.reward_step``, operation for operation, so both kernels equal the torch model to
float64 rounding (``tests/test_compiled_spills.py``, ``tests/test_gradient.py``). The
linear loop's forward-mode derivatives stay in ``linear_closed_loop``: next to each helper
call it carries the tangents of the same quantities (the screening and the queues, which are
linear, through the same helpers). The helpers are ``inline="always"``: numba inlines
them into each kernel before compiling, so the kernels' loops run as if written out.

They are in one file because numba's on-disk cache (``cache=True``) is invalidated only
when the file of the cached function changes, not the files of the functions it calls:
with a helper in another file, an edit of it would leave the kernels running their old
compiled copies. The reverse-mode kernel built on the same helpers,
``adjoint.closed_loop_adjoint``, has a file of its own and carries this file's digest in
its cache key instead.
"""

from __future__ import annotations

import enum

import numba
import numpy as np


class Column(enum.IntEnum):
    """Code of each kind of feature column, the one enumeration of the torch side and the
    kernels (``features.FEATURE_CODES``: each feature name's codes, ``Res``'s taps ``Ra``,
    ``Rb``); any other code is refused. Here, as numba compiles the members into the
    kernels as constants: an edit of them must recompile the kernels (the cache, above)."""

    P = 0
    I = 1  # noqa: E741 (the feature's name)
    D = 2
    Act = 3
    CD = 4
    Over1 = 5
    Ra = 6  # tap r_t(f) of a resonator
    Rb = 7  # tap r_{t-1}(f)


UNKNOWN_CODE = (
    f"unknown feature column code: accepted those of kernels.Column, {list(map(int, Column))}"
)
"""What a kernel raises on another code (``kernel_inputs.FeatureColumns`` refuses it first)."""

# Per-step rewards of ``rewards.reward_step`` (the SDF reward is ``SpillTask``'s own).
REWARD_EMA, REWARD_SUM = 0, 1

# Columns of a spill's feature memory (a row of ``CompiledSpills.memory``; the linear loop's
# spill in hand): the running quantities behind the features.
_ERROR, _ERROR_SUM, _PREV_ERROR, _RATE, _PREV_RATE, _PREV_ACTION, _OVER_ONE = range(7)
MEMORY_COLUMNS = 7


# --- The actuator -------------------------------------------------------------------------


@numba.njit(inline="always")
def shift_in(queue: np.ndarray, item: float | np.ndarray) -> None:
    """Drop ``queue[0]``, move the rest one place forward and put ``item`` last (rows of a
    2D queue); ``queue`` must not be empty."""
    n = queue.shape[0]
    for q in range(n - 1):
        queue[q] = queue[q + 1]
    queue[n - 1] = item


@numba.njit(inline="always")
def delay_command(pending: np.ndarray, action: float) -> float:
    """The command applied this step: the oldest of ``pending`` (the latency queue, oldest
    first, updated in place), or ``action`` itself without latency."""
    if pending.shape[0] == 0:
        return action
    applied = pending[0]
    shift_in(pending, action)
    return applied


@numba.njit(inline="always")
def screen(applied: float, start: float, decay: float) -> float:
    """The screening low-pass's output ``decay = exp(-s / tau)`` into a step that began at
    ``start`` under the constant input ``applied`` (linear: also its tangent's map)."""
    return applied + (start - applied) * decay


# --- One integration sub-step, the transit and the monitor --------------------------------


@numba.njit(inline="always")
def integrate_substep(
    uncontrolled_tune: float, command: float, actuator_gain: float, half_c2: float, running: float
) -> tuple[float, float, float, bool]:
    """The tune under the screened ``command``, the triangle's extracted fraction E_in
    there and the running maximum after it: (tune, E_in, new running, whether E_in is the
    new maximum)."""
    tune = uncontrolled_tune + actuator_gain * command
    extracted_in = np.exp(-half_c2 * tune * tune)
    new_max = extracted_in >= running
    return tune, extracted_in, extracted_in if new_max else running, new_max


@numba.njit(inline="always")
def spread_flux(arrivals: np.ndarray, transit: np.ndarray, j: int, flux: float) -> None:
    """Add the flux of sub-step ``j`` to the bins it will reach (``arrivals`` (K,))."""
    for k in range(arrivals.shape[0]):
        arrivals[k] += flux * transit[j, k]


@numba.njit(inline="always")
def deliver_bin(arrivals: np.ndarray, nominal_bin: float) -> float:
    """The current bin's delivered rate [nominal rate]; the transit queue moves one bin on."""
    rate = arrivals[0] / nominal_bin
    shift_in(arrivals, 0.0)
    return rate


@numba.njit(inline="always")
def sdf_of_sums(sum1: float, sum2: float, n_live: int) -> float:
    """SDF = <x>^2 / <x^2> = sum1^2 / (n sum2) of ``n_live`` bins whose rates sum to ``sum1``
    and their squares to ``sum2`` (``task.metrics.sdf``)."""
    return sum1 * sum1 / (n_live * sum2)


# --- The features -------------------------------------------------------------------------


@numba.njit(inline="always")
def observe_rate(
    memory: np.ndarray,
    res: np.ndarray,
    prev_res: np.ndarray,
    observed: float,
    live: bool,
    feedback: np.ndarray,
    pole_squared: float,
) -> float:
    """``features.observe`` of one spill's x_t: updates its memory row and resonators
    (K,) in place and returns the error (0, as the rate, during fill-up)."""
    error = observed - 1.0 if live else 0.0
    if live and observed >= 1.0:
        memory[_OVER_ONE] += 1.0
    for r in range(res.shape[0]):
        following = feedback[r] * res[r] - pole_squared * prev_res[r] + error
        prev_res[r] = res[r]
        res[r] = following
    memory[_PREV_ERROR] = memory[_ERROR]
    memory[_PREV_RATE] = memory[_RATE]
    memory[_ERROR] = error
    memory[_RATE] = observed if live else 0.0
    memory[_ERROR_SUM] += error
    return error


@numba.njit(inline="always")
def column_value(
    code: int, k: int, memory: np.ndarray, counted: int, res: np.ndarray, prev_res: np.ndarray
) -> float:
    """Unscaled feature of column code ``code`` (resonator ``k`` for a tap) of one spill,
    as ``features.raw_feature`` / ``resonator_taps``."""
    if code == Column.P:
        return memory[_ERROR]
    if code == Column.I:
        return memory[_ERROR_SUM]
    if code == Column.D:
        return memory[_ERROR] - memory[_PREV_ERROR]
    if code == Column.Act:
        return memory[_PREV_ACTION]
    if code == Column.CD:
        return memory[_RATE] - memory[_PREV_RATE]
    if code == Column.Over1:
        return memory[_OVER_ONE] / max(counted, 1)
    if code == Column.Ra:
        return res[k]
    if code == Column.Rb:
        return prev_res[k]
    raise ValueError(UNKNOWN_CODE)


@numba.njit(inline="always")
def scaled_columns(
    codes: np.ndarray,
    index: np.ndarray,
    divisor: np.ndarray,
    memory: np.ndarray,
    counted: int,
    res: np.ndarray,
    prev_res: np.ndarray,
    out: np.ndarray,
) -> None:
    """One spill's scaled features, column by column, into ``out`` (n_columns,)."""
    for i in range(codes.shape[0]):
        out[i] = column_value(codes[i], index[i], memory, counted, res, prev_res) / divisor[i]


# --- The kernels --------------------------------------------------------------------------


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
        scaled_columns(
            codes, index, divisor, memory[b], counted, res[b], prev_res[b], observation[b]
        )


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
    reward_kind: int,
    ema_alpha: float,
    delivered: np.ndarray,
    observed: np.ndarray,
    reward: np.ndarray,
) -> None:
    """Control step ``t`` of B spills under the clipped commands ``command`` (B,): updates
    the state arrays in place and writes x_t (delivered, observed) and the reward of
    ``reward_kind`` (``REWARD_EMA`` with weight ``ema_alpha``, or ``REWARD_SUM``)."""
    substeps = screen_decay.shape[0]
    live = t >= fill_bins
    base = t * substeps + 1
    for b in range(command.shape[0]):
        # The transit row is held as a view across the sub-steps, the memory row is indexed:
        # a view of it held as long slowed this loop (``make bench``, task_env_steps_per_s).
        in_transit = arrivals[b]
        # 2. The actuator: latency queue, then the screening low-pass within the step.
        action = command[b]
        memory[b, _PREV_ACTION] = action
        applied = delay_command(pending[b], action)
        # 3. The sub-steps: tune, triangle, running maximum, flux into transit.
        start = screened[b]
        running = extracted[b]
        for j in range(substeps):
            now = screen(applied, start, screen_decay[j])
            _, _, after, _ = integrate_substep(
                uncontrolled[b, base + j], now, actuator_gain, half_c2, running
            )
            spread_flux(in_transit, transit, j, after - running)
            running = after
        screened[b] = screen(applied, start, screen_decay[substeps - 1])
        extracted[b] = running
        # 4. The monitor: deliver the current bin, shift the transit queue.
        rate = deliver_bin(in_transit, nominal_bin)
        seen = rate + monitor_noise[b, t]
        delivered[b] = rate
        observed[b] = seen
        # 5. The features observe x_t (error and rate are 0 during fill-up).
        error = observe_rate(memory[b], res[b], prev_res[b], seen, live, feedback, pole_squared)
        # 6. The reward: -EMA of |e| or minus the running sum of |e|.
        magnitude = abs(error)
        if reward_kind == REWARD_EMA:
            accumulator[b] = ema_alpha * magnitude + (1.0 - ema_alpha) * accumulator[b]
        else:
            accumulator[b] += magnitude
        reward[b] = -accumulator[b]


@numba.njit(inline="always")
def column_tangent(
    code: int, k: int, d_memory: np.ndarray, d_res: np.ndarray, d_prev_res: np.ndarray, p: int
) -> float:
    """d ``column_value`` / d parameter ``p`` from the tangents of the memory (MEMORY_COLUMNS,
    n_par) and the resonators (K, n_par); the Over1 share has none."""
    if code == Column.P:
        return d_memory[_ERROR, p]
    if code == Column.I:
        return d_memory[_ERROR_SUM, p]
    if code == Column.D:
        return d_memory[_ERROR, p] - d_memory[_PREV_ERROR, p]
    if code == Column.Act:
        return d_memory[_PREV_ACTION, p]
    if code == Column.CD:
        return d_memory[_RATE, p] - d_memory[_PREV_RATE, p]
    if code == Column.Over1:
        return 0.0
    if code == Column.Ra:
        return d_res[k, p]
    return d_prev_res[k, p]  # Column.Rb: column_value, first on every code, raised on another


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
    # One spill's state, laid out as a spill of ``advance_spills``.
    memory = np.empty(MEMORY_COLUMNS)
    pending = np.empty(latency)
    arrivals = np.empty(n_lags)
    res = np.empty(n_res)
    prev_res = np.empty(n_res)
    column = np.empty(n_cols)
    # Tangents: d(quantity) / d(w_0 .. w_{n-1}, b), one row per quantity.
    d_memory = np.empty((MEMORY_COLUMNS, n_par))
    d_extracted = np.empty(n_par)
    d_screened = np.empty(n_par)
    d_pending = np.empty((latency, n_par))
    d_arrivals = np.empty((n_lags, n_par))
    d_res = np.empty((n_res, n_par))
    d_prev_res = np.empty((n_res, n_par))
    d_sum1 = np.empty(n_par)
    d_sum2 = np.empty(n_par)
    d_applied = np.empty(n_par)
    d_running = np.empty(n_par)
    d_column = np.empty((n_cols, n_par))
    d_action = np.empty(n_par)
    d_new = np.empty(n_par)
    for b in range(n_spills):
        u0 = uncontrolled[b, 0]
        extracted = np.exp(-half_c2 * u0 * u0)
        screened = 0.0
        memory[:] = 0.0
        pending[:] = 0.0
        arrivals[:] = 0.0
        res[:] = 0.0
        prev_res[:] = 0.0
        counted = 0
        sum1 = sum2 = 0.0
        for arr in (d_extracted, d_screened, d_sum1, d_sum2):
            arr[:] = 0.0
        d_memory[:] = 0.0
        d_pending[:] = 0.0
        d_arrivals[:] = 0.0
        d_res[:] = 0.0
        d_prev_res[:] = 0.0
        for t in range(n_steps):
            # 1. The controller: a_t = clip(w . f + b) on the features up to x_{t-1}.
            scaled_columns(codes, index, divisor, memory, counted, res, prev_res, column)
            action = bias
            for i in range(n_cols):
                action += weights[i] * column[i]
                for p in range(n_par):
                    dv = column_tangent(codes[i], index[i], d_memory, d_res, d_prev_res, p)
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
            memory[_PREV_ACTION] = action
            d_memory[_PREV_ACTION] = d_action
            # 2. The actuator: latency queue, then the screening low-pass within the step.
            applied = delay_command(pending, action)
            if latency == 0:
                d_applied[:] = d_action
            else:
                d_applied[:] = d_pending[0]
                shift_in(d_pending, d_action)
            # 3. The sub-steps: tune, triangle, running maximum, flux into transit.
            running = extracted
            d_running[:] = d_extracted
            base = t * substeps + 1
            for j in range(substeps):
                decay = screen_decay[j]
                now = screen(applied, screened, decay)
                tune, extracted_in, after, new_max = integrate_substep(
                    uncontrolled[b, base + j], now, actuator_gain, half_c2, running
                )
                spread_flux(arrivals, transit, j, after - running)
                running = after
                # dE_in = -c^2 tune E_in d tune; the maximum follows E_in when it is E_in.
                slope = -2.0 * half_c2 * tune * extracted_in * actuator_gain
                for p in range(n_par):
                    d_before = d_running[p]
                    if new_max:
                        d_running[p] = slope * screen(d_applied[p], d_screened[p], decay)
                    d_flux = d_running[p] - d_before
                    for k in range(n_lags):
                        d_arrivals[k, p] += d_flux * transit[j, k]
            # The screened command at the step's end: the last sub-step's value, recomputed.
            last = screen_decay[substeps - 1]
            screened = screen(applied, screened, last)
            for p in range(n_par):
                d_screened[p] = screen(d_applied[p], d_screened[p], last)
            extracted = running
            d_extracted[:] = d_running
            # 4. The monitor: deliver the current bin, shift the transit queue.
            delivered = deliver_bin(arrivals, nominal_bin)
            observed = delivered + monitor_noise[b, t]
            for p in range(n_par):
                d_new[p] = d_arrivals[0, p] / nominal_bin
            shift_in(d_arrivals, 0.0)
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
            if live:
                counted += 1
            observe_rate(memory, res, prev_res, observed, live, feedback, pole_squared)
            for r in range(n_res):
                for p in range(n_par):
                    d_next = feedback[r] * d_res[r, p] - pole_squared * d_prev_res[r, p] + d_new[p]
                    d_prev_res[r, p] = d_res[r, p]
                    d_res[r, p] = d_next
            for p in range(n_par):
                d_memory[_PREV_ERROR, p] = d_memory[_ERROR, p]
                d_memory[_PREV_RATE, p] = d_memory[_RATE, p]
                d_memory[_ERROR, p] = d_new[p]
                d_memory[_RATE, p] = d_new[p]
                d_memory[_ERROR_SUM, p] += d_new[p]
        # d log SDF = 2 d sum1 / sum1 - d sum2 / sum2 (``sdf_of_sums``).
        n_live = n_steps - fill_bins
        sdf[b] = sdf_of_sums(sum1, sum2, n_live)
        for p in range(n_par):
            gradient[b, p] = sdf[b] * (2.0 * d_sum1[p] / sum1 - d_sum2[p] / sum2)
    return sdf, gradient
