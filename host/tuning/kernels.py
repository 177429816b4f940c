"""The loop's kernels: one control period of the board's speed loop as scalar functions valid
in Python and in numba (`host.jit`), and the two drivers that run them over candidates and
time to the same bits.

`quantise_q4`, `pid_step` (`firmware.pid.Pid.step` line by line), `output`
(`firmware.failsafe.Failsafe.output` without a cut), `plant_step`, and `track` (the step
figures, accumulated as the loop runs; `measure` runs it over recorded traces).  `loop` runs
candidate after candidate, each over the whole horizon (the reference; as plain Python the
benchmark's baseline); `lockstep` runs step k of every candidate, then step k + 1, each part
of the step a loop across the candidates, which LLVM vectorises.  They are kept in one module:
numba's cache follows a kernel's own file, not the files of the kernels it calls.
"""

from __future__ import annotations

import math

import numpy as np

from firmware.fixedpoint import DUTY_ONE, RPM_MAX_Q4, RPM_ONE
from firmware.pid import POLE_Q, SP_SHIFT, TERM_MAX_Q27
from host import jit

_DUTY_LSB = 1.0 / DUTY_ONE
_SP_ROUND = 1 << (SP_SHIFT - 1)
_POLE_MASK = (1 << POLE_Q) - 1
COEFS = 8  # per candidate: kp, ki_step, ki_shift, ki_round, kd_step, e_lim_p, e_lim_i, dy_lim
_SETTLE_BAND = 0.02  # settling: inside +-2 % of the step
METRICS = 10  # StepMetrics' fields, in order: one table row per candidate
_NO_SCHEDULE = np.zeros(0, dtype=np.int64)  # `run_candidate`'s grid and table: none


@jit.kernel
def loop(a, b, c, sp_q4, coef, cfg, rpm_out, meas_out, duty_out, table, x, pending, rt, load):
    """Every candidate's run, one after the other (flat arrays; see
    `host.tuning.closedloop._kernel_args`, `run_candidate`)."""
    n = len(coef) // COEFS
    for j in range(n):
        run_candidate(j, n, a, b, c, sp_q4, coef, cfg, rpm_out, meas_out, duty_out, table, x,
                      pending, rt[0], rt[1], rt[2], load, rt[3], rt[4], _NO_SCHEDULE,
                      _NO_SCHEDULE)


@jit.kernel
def scheduled(a, b, c, sp_q4, coef, cfg, rpm_out, meas_out, duty_out, table, x, pending, rt,
              load, grid, sched):
    """`loop`'s one candidate run under the gain schedule ``sched`` with its ``grid``
    (`run_candidate`)."""
    run_candidate(0, 1, a, b, c, sp_q4, coef, cfg, rpm_out, meas_out, duty_out, table, x,
                  pending, rt[0], rt[1], rt[2], load, rt[3], rt[4], grid, sched)


@jit.kernel
def run_candidate(j, n, a, b, c, sp_q4, coef, cfg, rpm_out, meas_out, duty_out, table, x,
                  pending, step_rpm, dt_s, from_rpm, load, inv_gain, headroom, grid, sched):
    """Candidate ``j`` from its start (rest, or steady at ``from_rpm``): plant, quantised and
    delayed measurement, `pid_step`, `output`, the load added before the plant, the power
    stage's current limit (``headroom`` over ``rpm * inv_gain``); figures of the step to
    ``step_rpm``.

    With a schedule (``sched`` not empty: `schedule_index`'s table; ``grid`` each entry's
    `COEFS` integers), the candidate's own coefficients are ignored: as `firmware.pid.Pid.step`
    under a `firmware.schedule.Schedule`, each step picks the entry for its slewed setpoint
    and, when it changes, moves the change of P into I (`Pid._apply`, with the last step's
    error) before the step.  The start has the start speed's entry in force.
    """
    steps, delay, lo, hi, n_sp, duty_slew = cfg[0], cfg[1], cfg[2], cfg[3], cfg[6], cfg[7]
    order = len(b)
    xo = 2 * j * order  # this candidate's plant state, then its scratch copy
    slots = delay + 1  # ring buffer: a measurement is used `delay` steps after it is taken
    po = j * slots
    sp_col = j if n_sp > 1 else 0
    record, record_rpm = len(duty_out) > 0, len(rpm_out) > 0
    start_q4, start_q27 = cfg[8], cfg[9]
    sp_q12, prev_q4, d_q27 = start_q4 << SP_SHIFT, start_q4, 0  # Pid.reset(start_q4, start_q27)
    i_q27 = hi if start_q27 > hi else lo if start_q27 < lo else start_q27
    duty = start_q27  # the applied duty: Failsafe's last (0 at boot)
    measure = step_rpm != from_rpm
    step_size = step_rpm - from_rpm if measure else 1.0
    acc = track_start()
    o = j * COEFS
    scheduled = len(sched) > 0
    at = schedule_index(sched, start_q4) if scheduled else 0
    if scheduled:
        o, coef = at * COEFS, grid
    coef_j = (coef[o], coef[o + 1], coef[o + 2], coef[o + 3], coef[o + 4], coef[o + 5],
              coef[o + 6], coef[o + 7])
    slot = 0  # pending[po + slot] is read now and refilled, so it is read again `slots` later
    for k in range(steps):
        rpm = 0.0
        for m in range(order):
            rpm += c[m] * x[xo + m]
        taken_q4 = quantise_q4(rpm * RPM_ONE)  # measured now, used `delay` steps later
        pending[po + (slot + delay if slot + delay < slots else slot + delay - slots)] = (
            taken_q4)
        y_q4 = pending[po + slot]
        slot = slot + 1 if slot + 1 < slots else 0
        if scheduled:
            nxt = schedule_index(sched, (slewed(sp_q12, sp_q4[k * n_sp + sp_col], cfg[5])
                                         + _SP_ROUND) >> SP_SHIFT)
            if nxt != at:  # Pid._apply: the change of P into I, at the last step's error
                e = ((sp_q12 + _SP_ROUND) >> SP_SHIFT) - prev_q4
                lim = coef_j[5]
                i_q27 += coef_j[0] * (lim if e > lim else -lim if e < -lim else e)
                o = nxt * COEFS
                coef_j = (grid[o], grid[o + 1], grid[o + 2], grid[o + 3], grid[o + 4],
                          grid[o + 5], grid[o + 6], grid[o + 7])
                lim = coef_j[5]
                i_q27 -= coef_j[0] * (lim if e > lim else -lim if e < -lim else e)
                i_q27 = hi if i_q27 > hi else lo if i_q27 < lo else i_q27
                at = nxt
        request, sp_q12, prev_q4, d_q27, i_q27 = pid_step(
            coef_j, cfg[4], cfg[5], lo, hi, sp_q12, prev_q4, d_q27, i_q27,
            sp_q4[k * n_sp + sp_col], y_q4)
        duty = output(request, duty, hi, duty_slew)
        if record_rpm:
            rpm_out[k * n + j] = rpm
        if record:
            meas_out[k * n + j] = y_q4
            duty_out[k * n + j] = duty
        if measure:
            acc = track(acc, k, k * dt_s, (taken_q4 / RPM_ONE - from_rpm) / step_size, duty,
                         lo, hi)
        u = duty * _DUTY_LSB + load[k]
        top = rpm * inv_gain + headroom
        plant_step(a, b, x, xo, order, top if u > top else u)
    if measure:
        track_finish(acc, dt_s, table, j * METRICS)


@jit.kernel
def lockstep(a, b, c, sp_q4, coef, cfg, rpm_out, meas_out, duty_out, table, x, pending, rt,
             load):
    """`loop`'s runs, to the same bits, time-major: step k of every candidate, then k + 1.

    Each candidate's state is a column of (part, candidate) arrays, and each part of the step
    a loop over the candidates: LLVM vectorises those of the plant, the measurement and the
    figures, and the PID steps of different candidates overlap.  2-D arrays, because numba's
    negative-index check on ``v[r * n + j]`` hides from LLVM that ``j`` runs through memory in
    order (on ``v[r, j]`` it falls on the loop-invariant ``r`` only).  ``x`` and ``pending``
    are read for the start state (it is the same for every candidate) and left alone.
    """
    n = len(coef) // COEFS
    order = len(b)
    steps, delay, lo, hi, pole, slew = cfg[0], cfg[1], cfg[2], cfg[3], cfg[4], cfg[5]
    n_sp, duty_slew, start_q4, start_q27 = cfg[6], cfg[7], cfg[8], cfg[9]
    step_rpm, dt_s, from_rpm, inv_gain, headroom = rt[0], rt[1], rt[2], rt[3], rt[4]
    measure = step_rpm != from_rpm
    step_size = step_rpm - from_rpm if measure else 1.0
    record, record_rpm = len(duty_out) > 0, len(rpm_out) > 0
    slots = delay + 1
    kc = np.empty((COEFS, n), dtype=np.int64)  # the coefficients, one row per kind
    xs = np.empty((order, n))  # the plant states
    xn = np.empty((order, n))  # the next ones
    for j in range(n):
        for i in range(COEFS):
            kc[i, j] = coef[j * COEFS + i]
        for m in range(order):
            xs[m, j] = x[2 * j * order + m]
    taken = np.full((slots, n), start_q4, dtype=np.int64)  # the ring buffer of `run_candidate`
    sp_q12 = np.full(n, start_q4 << SP_SHIFT, dtype=np.int64)
    prev_q4 = np.full(n, start_q4, dtype=np.int64)
    d_q27 = np.zeros(n, dtype=np.int64)
    i_q27 = np.full(n, hi if start_q27 > hi else lo if start_q27 < lo else start_q27,
                    dtype=np.int64)
    duty = np.full(n, start_q27, dtype=np.int64)
    setpoint = np.empty(n, dtype=np.int64)
    rpm = np.empty(n)
    u = np.empty(n)
    acc = track_start()
    t10, t90, t_out, y_max = (np.full(n, acc[0]), np.full(n, acc[1]), np.full(n, acc[2]),
                              np.full(n, acc[3]))
    itae, iae, ise, itse, err = (np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n),
                                 np.zeros(n))
    duty_max, at_limit = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    slot = 0
    for k in range(steps):
        for j in range(n):  # the plant's output: c x, summed as in `run_candidate`
            rpm[j] = 0.0 + c[0] * xs[0, j]
        for m in range(1, order):
            cm = c[m]
            for j in range(n):
                rpm[j] += cm * xs[m, j]
        now = slot + delay if slot + delay < slots else slot + delay - slots
        for j in range(n):  # measured now, used `delay` steps later
            taken[now, j] = quantise_q4(rpm[j] * RPM_ONE)
        if n_sp == 1:
            for j in range(n):
                setpoint[j] = sp_q4[k]
        else:
            for j in range(n):
                setpoint[j] = sp_q4[k * n_sp + j]
        load_k = load[k]
        for j in range(n):
            request, sp_q12[j], prev_q4[j], d_q27[j], i_q27[j] = pid_step(
                (kc[0, j], kc[1, j], kc[2, j], kc[3, j], kc[4, j], kc[5, j], kc[6, j],
                 kc[7, j]), pole, slew, lo, hi, sp_q12[j], prev_q4[j], d_q27[j], i_q27[j],
                setpoint[j], taken[slot, j])
            duty[j] = output(request, duty[j], hi, duty_slew)
            top = rpm[j] * inv_gain + headroom  # the power stage's current limit
            u_j = duty[j] * _DUTY_LSB + load_k
            u[j] = top if u_j > top else u_j
        if measure:
            t_s = k * dt_s
            for j in range(n):
                (t10[j], t90[j], t_out[j], y_max[j], itae[j], iae[j], ise[j], itse[j],
                 duty_max[j], at_limit[j], err[j]) = track(
                    (t10[j], t90[j], t_out[j], y_max[j], itae[j], iae[j], ise[j], itse[j],
                     duty_max[j], at_limit[j], err[j]),
                    k, t_s, (taken[now, j] / RPM_ONE - from_rpm) / step_size, duty[j], lo, hi)
        if record_rpm:
            for j in range(n):
                rpm_out[k * n + j] = rpm[j]
        if record:
            for j in range(n):
                meas_out[k * n + j] = taken[slot, j]
                duty_out[k * n + j] = duty[j]
        for i in range(order):  # x <- A x + B u, summed as in `plant_step`
            ai = a[i * order]
            for j in range(n):
                xn[i, j] = 0.0 + ai * xs[0, j]
            for m in range(1, order):
                am = a[i * order + m]
                for j in range(n):
                    xn[i, j] += am * xs[m, j]
            bi = b[i]
            for j in range(n):
                xn[i, j] += bi * u[j]
        for i in range(order):
            for j in range(n):
                xs[i, j] = xn[i, j]
        slot = slot + 1 if slot + 1 < slots else 0
    if measure:
        for j in range(n):
            track_finish((t10[j], t90[j], t_out[j], y_max[j], itae[j], iae[j], ise[j],
                           itse[j], duty_max[j], at_limit[j], err[j]), dt_s, table,
                          j * METRICS)


@jit.kernel
def quantise_q4(y_q4):
    """A speed in rpm_q4 as the estimator reports it: clamped, rounded half to even."""
    y_q4 = RPM_MAX_Q4 if y_q4 > RPM_MAX_Q4 else -RPM_MAX_Q4 if y_q4 < -RPM_MAX_Q4 else y_q4
    return round(y_q4)


@jit.kernel
def plant_step(a, b, x, xo, order, duty):
    """x <- A x + B duty for the state at ``x[xo:xo+order]`` (scratch right after it)."""
    for i in range(order):
        s = 0.0
        for m in range(order):
            s += a[i * order + m] * x[xo + m]
        x[xo + order + i] = s + b[i] * duty
    for i in range(order):
        x[xo + i] = x[xo + order + i]


@jit.kernel
def schedule_index(sched, x_q4):
    """`firmware.schedule.index` on ``sched`` = (steps per segment, points, their rpm_q4...):
    the grid entry for the scheduling speed ``x_q4``."""
    k, n = sched[0], sched[1]
    if x_q4 <= sched[2]:
        return 0
    if x_q4 >= sched[1 + n]:
        return (n - 1) * k
    j = 0
    while x_q4 >= sched[3 + j]:
        j += 1
    r = sched[2 + j]
    d = sched[3 + j] - r
    return j * k + ((x_q4 - r) * 2 * k + d) // (2 * d)


@jit.kernel
def slewed(sp_q12, setpoint_q4, slew):
    """The slewed setpoint (rpm_q12) `pid_step` moves ``sp_q12`` to for ``setpoint_q4``."""
    setpoint_q4 = RPM_MAX_Q4 if setpoint_q4 > RPM_MAX_Q4 else -RPM_MAX_Q4 if (
        setpoint_q4 < -RPM_MAX_Q4) else setpoint_q4
    target = setpoint_q4 << SP_SHIFT
    if slew > 0 and target - sp_q12 > slew:
        return sp_q12 + slew
    if slew > 0 and sp_q12 - target > slew:
        return sp_q12 - slew
    return target


@jit.kernel
def pid_step(coefs, pole, slew, lo, hi, sp_q12, prev_q4, d_q27, i_q27, setpoint_q4, rpm_q4):
    """`firmware.pid.Pid.step`, line for line, on one candidate's ``coefs`` (a tuple of the
    `COEFS` integers, in `SwarmGains.packed` order).

    Returns ``(duty_q27, sp_q12, rpm_prev_q4, d_q27, i_q27)``: the output and the state.
    """
    kp, ki_step, ki_shift, ki_round, kd_step, e_lim_p, e_lim_i, dy_lim = coefs
    rpm_q4 = RPM_MAX_Q4 if rpm_q4 > RPM_MAX_Q4 else -RPM_MAX_Q4 if (
        rpm_q4 < -RPM_MAX_Q4) else rpm_q4
    sp_q12 = slewed(sp_q12, setpoint_q4, slew)
    e = ((sp_q12 + _SP_ROUND) >> SP_SHIFT) - rpm_q4
    lim = e_lim_p
    p = kp * (lim if e > lim else -lim if e < -lim else e)
    dy = rpm_q4 - prev_q4
    lim = dy_lim
    dy = lim if dy > lim else -lim if dy < -lim else dy
    d = pole * (d_q27 >> POLE_Q) + ((pole * (d_q27 & _POLE_MASK)) >> POLE_Q) - kd_step * dy
    d = TERM_MAX_Q27 if d > TERM_MAX_Q27 else -TERM_MAX_Q27 if d < -TERM_MAX_Q27 else d
    u = p + i_q27 + d
    sat = 1 if u > hi else -1 if u < lo else 0
    if not ((sat > 0 and e > 0) or (sat < 0 and e < 0)):
        lim = e_lim_i
        ei = lim if e > lim else -lim if e < -lim else e
        i = i_q27 + ((ki_step * ei + ki_round) >> ki_shift)
        i_q27 = hi if i > hi else lo if i < lo else i
    return (hi if sat > 0 else lo if sat < 0 else u), sp_q12, rpm_q4, d, i_q27


@jit.kernel
def output(duty_q27, prev_q27, duty_max_q27, slew_q27):
    """`firmware.failsafe.Failsafe.output` without a cut: the requested duty -> the applied
    one, limited, slew-limited from the previous applied duty, 0 at once for a request <= 0."""
    if duty_q27 <= 0:
        return 0
    d = duty_max_q27 if duty_q27 > duty_max_q27 else duty_q27
    if d > prev_q27 + slew_q27:
        return prev_q27 + slew_q27
    if d < prev_q27 - slew_q27:
        return prev_q27 - slew_q27
    return d


@jit.kernel
def track_start():
    """The figures' running state: t10, t90, last time outside the band, max y, itae, iae,
    ise, itse, peak duty, steps at a limit, last error."""
    return (math.inf, math.inf, -1.0, -math.inf, 0.0, 0.0, 0.0, 0.0, 0, 0, 0.0)


@jit.kernel
def track(acc, k, t_s, y, duty_q27, lo, hi):
    """One sample (time ``t_s``, speed ``y`` as a fraction of the step) into the figures."""
    t10, t90, t_out, y_max, itae, iae, ise, itse, duty_max, at_limit, _ = acc
    err = 1.0 - y
    abs_err = abs(err)
    if t10 == math.inf and y >= 0.1:
        t10 = t_s
    if t90 == math.inf and y >= 0.9:
        t90 = t_s
    if abs_err > _SETTLE_BAND:
        t_out = t_s
    if k > 0 and (duty_q27 >= hi or duty_q27 <= lo):  # step 0 starts at the lower limit
        at_limit += 1
    return (t10, t90, t_out, max(y_max, y), itae + t_s * abs_err, iae + abs_err,
            ise + err * err, itse + t_s * err * err, max(duty_max, duty_q27), at_limit, err)


@jit.kernel
def track_finish(acc, dt_s, table, o):
    """The figures (`StepMetrics` field order) into ``table[o:o+10]``."""
    t10, t90, t_out, y_max, itae, iae, ise, itse, duty_max, at_limit, err = acc
    table[o] = t90 - t10 if t90 < math.inf else math.inf
    if abs(err) > _SETTLE_BAND:
        table[o + 1] = math.inf
    else:
        table[o + 1] = t_out + dt_s if t_out >= 0.0 else 0.0
    table[o + 2] = max(0.0, y_max - 1.0) * 100.0
    table[o + 3] = err
    table[o + 4] = itae * dt_s
    table[o + 5] = iae * dt_s
    table[o + 6] = ise * dt_s
    table[o + 7] = itse * dt_s
    table[o + 8] = duty_max * _DUTY_LSB
    table[o + 9] = at_limit * dt_s


@jit.kernel
def measure(rpm, duty_q27, n, step_rpm, from_rpm, dt_s, lo, hi, table):
    """`track` over recorded traces (flat (T, N) arrays) into ``table``."""
    steps = len(rpm) // n
    step_size = step_rpm - from_rpm
    for j in range(n):
        acc = track_start()
        for k in range(steps):
            measured = quantise_q4(rpm[k * n + j] * RPM_ONE) / RPM_ONE
            acc = track(acc, k, k * dt_s, (measured - from_rpm) / step_size,
                         duty_q27[k * n + j], lo, hi)
        track_finish(acc, dt_s, table, j * METRICS)
