"""The speed loop the board runs, simulated for a whole swarm of gain sets at once.

What is modelled, per control period ``dt = 1/rate_hz``:

* the plant: the continuous duty -> rpm model under a zero-order hold, discretised exactly
  (`host.tuning.discrete.discretise`); its state update is float64 (the plant is physics),
  started at rest (0 rpm, 0 duty) or in steady state at an operating point
  (`host.tuning.operating`);
* the measurement: rpm quantised to ``rpm_q4`` (round half to even, clamped to the firmware's
  range) and ``delay_samples`` control periods old when the controller uses it (default 1: the
  board measures, then computes, and the duty it computes from one period's speed acts during
  the next; 1 stands for one sample of measurement or of computation delay, 2 for both);
* the controller: `firmware.pid.Pid.step` line by line (`kernels.pid_step`) on the firmware's
  own per-step integers (`firmware.pid.step_coefficients`, `firmware.pid.slew_step_q12`):
  clamps, conditional-integration anti-windup, derivative on measurement with its filter,
  output limits and setpoint slew;
* the output stage: `firmware.failsafe.Failsafe.output` without a cut (`kernels.output`): the
  duty limit, then the duty slew from the previous applied duty, except that a request <= 0 is
  0 at once.  The limit and slew are `firmware.config.duty_limits_q27` of the firmware's `Config`
  (95 %, 1000 %/s: 5 % per step at 200 Hz), as in the board's speed mode
  ``fs.output(pid.step(target, rpm), 0)``.  ``tests/tuning/test_closedloop.py`` proves every
  applied duty equal to the firmware modules'.  Not modelled: the failsafes' cuts (brake,
  over-speed, stall), which end a step test rather than shape it.

The step itself is `host.tuning.kernels`; `simulate` runs it compiled (`kernels.lockstep`) or
as plain Python (`kernels.loop`) on the same arguments (`_kernel_args`), to the same bits.
A run from an operating point R0 (`host.tuning.operating.OperatingPoint`) starts as the board
is after holding R0 for long: the plant at the equilibrium of the duty u0 = R0 / DC gain,
every pending measurement at R0, the Pid as after ``Pid.reset(rpm_q4(R0), duty_q27(u0))``
(integral u0, D state 0) and the failsafe's last applied duty u0.  Its figures are of the
change R0 -> R1 (see `host.tuning.metrics.StepMetrics`).
"""

from __future__ import annotations

import math

import numpy as np

from firmware.fixedpoint import RPM_ONE
from firmware.pid import slew_step_q12
from host import jit
from host.tuning import kernels, loopconfig, metrics, operating
from host.tuning.discrete import DiscretePlant


def current_headroom_duty(plant: DiscretePlant, accel_limit_rpm_per_s: float | None) -> float:
    """The power stage's current limit as a headroom on the plant's input (duty; inf: none).

    A motor at its current limit accelerates at a fixed rate (its torque at the limit less
    the load, over the inertia): ``accel_limit_rpm_per_s``, read off a log.  On the model's
    dominant first order, rpm' = (K u - rpm) / tau, so a current-limited input is
    u <= rpm / K + a tau / K: the headroom, with K the DC gain and tau the slowest pole's time
    constant.  For a DC motor that is the physics itself (the current is (v - Ke w) / R, and
    K u - rpm is proportional to v - Ke w); for other models, an approximation.
    """
    if accel_limit_rpm_per_s is None:
        return math.inf
    if not (math.isfinite(accel_limit_rpm_per_s) and accel_limit_rpm_per_s > 0):
        raise ValueError("the acceleration limit must be a positive number of rpm/s")
    z = np.abs(np.linalg.eigvals(plant.a))
    z = z[(z > 0) & (z < 1)]
    k = operating.dc_gain(plant)
    if z.size == 0 or not (math.isfinite(k) and k > 0):
        raise ValueError("an acceleration limit needs a stable plant with a positive DC gain")
    tau_s = -plant.dt_s / math.log(float(z.max()))
    return accel_limit_rpm_per_s * tau_s / k


def simulate(plant: DiscretePlant, gains: loopconfig.SwarmGains, setpoint_q4,
             config: loopconfig.LoopConfig, step_rpm: float | None = None,
             record: bool | str = True,
             compiled: bool | None = None, start: operating.OperatingPoint | None = None,
             load_duty=None, headroom_duty: float = math.inf,
             schedule=None) -> metrics.LoopRun:
    """Run the loop for every gain set in ``gains`` over the setpoint sequence.

    Parameters
    ----------
    plant : DiscretePlant
        Discretised at ``config.rate_hz`` (checked).
    gains : loopconfig.SwarmGains
        N gain sets, from `loopconfig.swarm_gains` with the same ``config``.
    setpoint_q4 : array_like of int
        Setpoint per control step in rpm_q4, shape (T,) (shared) or (T, N).
    config : loopconfig.LoopConfig
    step_rpm : float, optional
        When given (> 0), the run is a step from ``start`` (rest by default) to ``step_rpm``
        and its `metrics.StepMetrics` are measured as it runs (``metrics.LoopRun.metrics``).
    record : bool or "rpm"
        Keep the (T, N) traces; False saves their memory when only the metrics are wanted,
        "rpm" keeps only the true speed's (the measurement's and the duty's are None).
    compiled : bool, optional
        False runs the reference `kernels.loop` as plain Python, candidate by candidate (the
        same results; for tests and the benchmark's baseline), as True does without numba;
        None lets `host.jit.compiled` decide from the run's size.
    start : operating.OperatingPoint, optional
        The steady state the run starts in (`operating.operating_point`); None: at rest.
    load_duty : float or array_like of float, optional
        A load at the plant's input, in duty (fraction): added to the applied duty before the
        plant, per control step (shape (T,)) or from step 0 on (a scalar).  A hill is a
        negative step of it: the motor needs more duty for the same speed.  None: no load.
    headroom_duty : float
        The power stage's current limit (`current_headroom_duty`): the plant's input (duty
        and load) is at most its speed over the DC gain plus this.  inf: no limit.
    schedule : array_like of int, optional
        A gain schedule run as the firmware runs it (`kernels.run_candidate`): (steps per
        segment, number of points, the points' rpm_q4...) of `firmware.schedule`'s table;
        ``gains`` are then its grid's entries, in order, and the run is one candidate, on the
        reference driver (`kernels.scheduled`, compiled when numba is).
    """
    if abs(plant.dt_s - config.dt_s) > 1e-12:
        raise ValueError("the plant was discretised at another rate than the loop's")
    start = operating.operating_point(plant, config, 0.0) if start is None else start
    if step_rpm is not None and not (step_rpm > 0 and step_rpm != start.rpm):
        raise ValueError("the step's setpoint must be > 0 rpm and differ from its start")
    config.firmware_pid()  # validates the configuration like the board would
    config.firmware_output()
    sp = np.asarray(setpoint_q4, dtype=np.int64)
    grid = np.zeros(0, dtype=np.int64)
    sched = np.asarray([] if schedule is None else schedule, dtype=np.int64)
    if schedule is not None:
        k, points = int(sched[0]), int(sched[1])
        if not (points >= 2 and sched.size == 2 + points and gains.size == (points - 1) * k + 1):
            raise ValueError("a schedule needs its table and one gain set per grid entry")
        grid = gains.packed()
        gains = _first(gains)
    steps, n = sp.shape[0], gains.size
    n_sp = 1 if sp.ndim == 1 else sp.shape[1]
    if n_sp not in (1, n):
        raise ValueError("setpoint_q4 must have shape (T,) or (T, N)")
    if record not in (True, False, "rpm"):
        raise ValueError(f"record {record!r}: want True, False or 'rpm'")
    traces = steps * n if record else 0
    rpm_only = record == "rpm"
    load = np.zeros(steps) if load_duty is None else np.broadcast_to(
        np.asarray(load_duty, dtype=float), (steps,)).copy()
    if not np.all(np.isfinite(load)):
        raise ValueError("load_duty must be finite")
    if not headroom_duty > 0:
        raise ValueError("headroom_duty must be > 0")
    args = _kernel_args(plant, gains, sp, n_sp, config, step_rpm, traces, start, load,
                        headroom_duty, 0 if rpm_only else traces)
    if compiled is None:
        compiled = jit.compiled(steps * n)  # a few candidates: plain Python, numba not loaded
    if compiled and jit.COMPILED and schedule is None:
        kernels.lockstep(*args)
    elif compiled and jit.COMPILED:
        kernels.scheduled(*args, grid, sched)
    elif schedule is None:  # in plain Python, candidate by candidate on Python numbers is
        args = [a.tolist() for a in args]  # the fastest: Python ints and floats, not numpy's
        jit.plain(kernels.loop)(*args)
    else:
        args = [a.tolist() for a in args]
        jit.plain(kernels.scheduled)(*args, grid.tolist(), sched.tolist())
    rpm, meas, duty, table = (np.asarray(a) for a in args[6:10])
    figures = (metrics.StepMetrics.from_table(table.reshape(n, kernels.METRICS)) if step_rpm
               else None)
    shape = (steps, n)
    return metrics.LoopRun(np.arange(steps) * config.dt_s,
                           rpm.reshape(shape) if record else None,
                           meas.reshape(shape).astype(np.int64, copy=False)
                           if record and not rpm_only else None,
                           duty.reshape(shape).astype(np.int64, copy=False)
                           if record and not rpm_only else None,
                           config, figures)


def _first(gains: loopconfig.SwarmGains) -> loopconfig.SwarmGains:
    """The first of ``gains`` alone (a schedule's run: one candidate)."""
    return loopconfig.SwarmGains(
        **{f: (v[:1] if isinstance(v, np.ndarray) else v) for f, v in vars(gains).items()})


def _kernel_args(plant, gains, sp, n_sp, config, step_rpm, traces, start, load,
                 headroom_duty=math.inf, other_traces=None) -> list:
    """`kernels.loop`'s arguments: flat arrays, outputs and scratch included: ``traces``
    values of the true speed's trace, ``other_traces`` (default ``traces``) of the
    measurement's and the duty's, uninitialised (the kernels write every one).  No step
    (``step_rpm`` None) is passed as a step to the start's own speed, which the kernel does not
    measure."""
    other = traces if other_traces is None else other_traces
    if len(load) < sp.shape[0]:  # the kernels index it unchecked, one value a step
        raise ValueError(f"load_duty: {len(load)} values for {sp.shape[0]} steps")
    n, order, delay = gains.size, plant.order, config.delay_samples
    cfg = np.array([sp.shape[0], delay, config.out_min_q27, config.out_max_q27,
                    gains.pole_q14, slew_step_q12(config.slew_rpm_per_s, config.rate_hz),
                    n_sp, config.duty_slew_q27, start.rpm_q4, start.duty_q27], dtype=np.int64)
    x = np.zeros((n, 2, order))
    x[:, 0, :] = start.x  # each candidate's plant state; its scratch copy stays 0
    return [np.ascontiguousarray(plant.a, dtype=float).ravel(),
            np.ascontiguousarray(plant.b[:, 0], dtype=float),
            np.ascontiguousarray(plant.c[0], dtype=float),
            np.ascontiguousarray(sp).ravel(), gains.packed(), cfg,
            np.empty(traces), np.empty(other, dtype=np.int64), np.empty(other, dtype=np.int64),
            np.full(n * kernels.METRICS, np.nan), x.ravel(),
            np.full(n * (delay + 1), start.rpm_q4, dtype=np.int64),
            np.array([start.rpm if step_rpm is None else step_rpm, config.dt_s, start.rpm,
                      1.0 / operating.dc_gain(plant) if math.isfinite(headroom_duty) else 0.0,
                      headroom_duty]),
            np.ascontiguousarray(load, dtype=float)]


def step_setpoint_q4(setpoint_rpm: float, horizon_s: float,
                     config: loopconfig.LoopConfig) -> np.ndarray:
    """The setpoint ``setpoint_rpm`` from t = 0 on, in rpm_q4, one value per control step: a
    step from wherever the run starts (`simulate`'s ``start``)."""
    steps = int(round(horizon_s * config.rate_hz))
    q4 = int(round(setpoint_rpm * RPM_ONE))
    return np.full(steps, q4, dtype=np.int64)
