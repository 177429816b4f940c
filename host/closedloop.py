"""The speed loop the board runs, simulated for a whole swarm of gain sets at once.

What is modelled, per control period ``dt = 1/rate_hz``:

* the plant: the continuous duty -> rpm model under a zero-order hold, discretised exactly
  (`host.discrete.discretise`); its state update is float64 (the plant is physics), started at
  rest (0 rpm, 0 duty) or in steady state at an operating point (`operating_point`);
* the measurement: rpm quantised to ``rpm_q4`` (round half to even, clamped to the firmware's
  range) and ``delay_samples`` control periods old when the controller uses it (default 1: the
  board measures, then computes, and the duty it computes from one period's speed acts during
  the next; 1 stands for one sample of measurement or of computation delay, 2 for both);
* the controller: `firmware.pid.Pid.step` line by line (`_pid_step`) on the firmware's own
  per-step integers (`firmware.pid.step_coefficients`, `firmware.pid.slew_step_q12`): clamps,
  conditional-integration anti-windup, derivative on measurement with its filter, output
  limits and setpoint slew;
* the output stage: `firmware.failsafe.Failsafe.output` without a cut (`_output`): the duty
  limit, then the duty slew from the previous applied duty, except that a request <= 0 is 0 at
  once.  The limit and slew are `firmware.app.duty_limits_q27` of the firmware's
  `Config` (95 %, 1000 %/s: 5 % per step at 200 Hz), as in the board's speed mode
  ``fs.output(pid.step(target, rpm), 0)``.  ``tests/test_closedloop.py`` proves every applied
  duty equal to the firmware modules'.  Not modelled: the failsafes' cuts (brake, over-speed,
  stall), which end a step test rather than shape it.

The step is written once, as scalar functions valid in Python and in numba (`host.jit`):
`_quantise_q4`, `_pid_step`, `_output`, `_track` (the step-response figures, accumulated as the
loop runs; the same `_track` measures recorded or logged runs, `step_metrics`).  Two drivers run
them over candidates and time, on the same arguments (`_kernel_args`) and to the same bits:

* `_loop`, candidate by candidate, each over the whole horizon: the reference, and as plain
  Python the benchmark's baseline (`simulate(..., compiled=False)`);
* `_lockstep`, compiled (`simulate`'s default): step k of every candidate, then step k + 1, each
  part of the step (measurement, PID and output, figures, plant) a loop across the candidates
  over arrays of their states, which LLVM vectorises, four candidates at a time; the plant's
  sums are written out there in `_plant_step`'s order.  A 50-candidate, 2 000-step swarm takes
  ~0.65 ms (`_loop` compiled: ~2.8 ms, each step waiting on the one before).

A run from an operating point R0 (`OperatingPoint`) starts as the board is after holding R0 for
long: the plant at the equilibrium of the duty u0 = R0 / DC gain, every pending measurement at
R0, the Pid as after ``Pid.reset(rpm_q4(R0), duty_q27(u0))`` (integral u0, D state 0) and the
failsafe's last applied duty u0.  Its figures are of the change R0 -> R1 (see `StepMetrics`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from firmware.app import Config as FirmwareConfig
from firmware.app import duty_limits_q27
from firmware.failsafe import Failsafe
from firmware.fixedpoint import DUTY_ONE, GAIN_Q, RPM_MAX_Q4, RPM_ONE, duty_to_q27
from firmware.pid import (
    POLE_Q,
    SP_SHIFT,
    TERM_MAX_Q27,
    Pid,
    period_us,
    slew_step_q12,
    step_coefficients,
)
from host import jit
from host.discrete import ControllerTf, DiscretePlant

_DUTY_LSB = 1.0 / DUTY_ONE
_SP_ROUND = 1 << (SP_SHIFT - 1)
_POLE_MASK = (1 << POLE_Q) - 1
_COEFS = 8  # per candidate: kp, ki_step, ki_shift, ki_round, kd_step, e_lim_p, e_lim_i, dy_lim
_SETTLE_BAND = 0.02  # settling: inside +-2 % of the step


@dataclass(frozen=True)
class LoopConfig:
    """How the board runs the loop: rate, derivative filter, delay, duty limit and slew.

    The defaults are the firmware's (`firmware.app.Config`), in its units; ``delay_samples``
    is the loop's delay (see the module docstring); ``out_min_q27`` the Pid's lower output
    limit (0 on the board).
    """

    rate_hz: int = FirmwareConfig.rate_hz
    d_filter_hz: int = FirmwareConfig.d_filter_hz
    delay_samples: int = 1
    out_min_q27: int = 0
    duty_max_pct: int = FirmwareConfig.duty_max_pct
    duty_slew_pct_per_s: int = FirmwareConfig.duty_slew_pct_per_s
    slew_rpm_per_s: int = FirmwareConfig.slew_rpm_per_s

    @property
    def out_max_q27(self) -> int:
        """The duty limit (the Pid's upper output limit and the failsafe's) in duty_q27."""
        return self._duty_limits()[0]

    @property
    def duty_slew_q27(self) -> int:
        """The applied duty's largest change per control step, in duty_q27."""
        return self._duty_limits()[1]

    def _duty_limits(self) -> tuple[int, int]:
        return duty_limits_q27(self.duty_max_pct, self.duty_slew_pct_per_s, self.rate_hz)

    def firmware_pid(self) -> Pid:
        """A `firmware.pid.Pid` configured like this loop (validates the settings)."""
        if self.delay_samples < 0:
            raise ValueError("delay_samples must be >= 0")
        return Pid(rate_hz=self.rate_hz, d_filter_hz=self.d_filter_hz,
                   slew_rpm_per_s=self.slew_rpm_per_s, out_min_q27=self.out_min_q27,
                   out_max_q27=self.out_max_q27)

    def firmware_output(self) -> Failsafe:
        """A `firmware.failsafe.Failsafe` whose ``output(duty, 0)`` is this loop's output
        stage (validates the limit and slew; its checks are not used)."""
        return Failsafe(period_us(self.rate_hz), self.out_max_q27, self.duty_slew_q27,
                        RPM_MAX_Q4, RPM_MAX_Q4, DUTY_ONE, 1, 1)

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class SwarmGains:
    """The firmware's per-step integers for N gain sets (int64 arrays of shape (N,))."""

    kp_q23: np.ndarray
    ki_q23: np.ndarray
    kd_q23: np.ndarray
    kp: np.ndarray
    ki_step: np.ndarray
    ki_shift: np.ndarray
    ki_round: np.ndarray
    pole_q14: int
    kd_step: np.ndarray
    e_lim_p: np.ndarray
    e_lim_i: np.ndarray
    dy_lim: np.ndarray

    @property
    def size(self) -> int:
        return self.kp.size

    def controller_tf(self) -> ControllerTf:
        """The same coefficients as floats in physical units, for linear analysis."""
        return ControllerTf(kp=self.kp / 2.0**GAIN_Q,
                            ki_dt=self.ki_step / 2.0 ** (GAIN_Q + self.ki_shift),
                            b=self.kd_step / 2.0**GAIN_Q, a=self.pole_q14 / 2.0**POLE_Q)

    def packed(self) -> np.ndarray:
        """The kernel's layout: ``_COEFS`` int64 per candidate, candidate after candidate."""
        cols = (self.kp, self.ki_step, self.ki_shift, self.ki_round, self.kd_step,
                self.e_lim_p, self.e_lim_i, self.dy_lim)
        return np.ascontiguousarray(np.stack(cols, axis=1), dtype=np.int64).ravel()


def swarm_gains(kp_q23, ki_q23, kd_q23, config: LoopConfig) -> SwarmGains:
    """Per-step integers for each gain set, from `firmware.pid.step_coefficients`.

    Raises ValueError (from the firmware) for a gain set the board would refuse.
    """
    kp_q23, ki_q23, kd_q23 = (np.atleast_1d(np.asarray(g, dtype=np.int64)).tolist()
                              for g in (kp_q23, ki_q23, kd_q23))  # Python ints: faster here
    rate_hz, d_filter_hz = config.rate_hz, config.d_filter_hz
    rows = [step_coefficients(p, i, d, rate_hz, d_filter_hz)
            for p, i, d in zip(kp_q23, ki_q23, kd_q23, strict=True)]
    cols = np.array(rows, dtype=np.int64).reshape(len(rows), 12).T.copy()
    return SwarmGains(*cols[:7], pole_q14=int(cols[7][0]), kd_step=cols[8], e_lim_p=cols[9],
                      e_lim_i=cols[10], dy_lim=cols[11])


@dataclass(frozen=True)
class OperatingPoint:
    """The loop in steady state at ``rpm``: what the board has after holding it for long.

    ``x`` is the plant's state (the equilibrium of ``duty_q27``), ``rpm_q4`` the measurement
    (every pending one), ``duty_q27`` the applied duty and the Pid's integral.
    """

    rpm: float
    x: np.ndarray
    rpm_q4: int
    duty_q27: int


def operating_point(plant: DiscretePlant, config: LoopConfig, rpm: float) -> OperatingPoint:
    """The steady state at ``rpm`` (0: at rest): duty u0 = rpm / DC gain, the plant at its
    equilibrium.  ValueError if the model has no positive DC gain or u0 is outside the duty
    limits (the loop could not hold ``rpm``)."""
    if rpm == 0:
        return OperatingPoint(0.0, np.zeros(plant.order), 0, 0)
    x_per_duty = _equilibrium_per_duty(plant)
    dc_rpm_per_duty = float(plant.c[0] @ x_per_duty)
    if not (math.isfinite(dc_rpm_per_duty) and dc_rpm_per_duty > 0):
        raise ValueError(f"the model's DC gain is {dc_rpm_per_duty:.4g} rpm/duty: "
                         f"no steady state at {rpm:g} rpm")
    duty_q27 = duty_to_q27(rpm / dc_rpm_per_duty)
    lo, hi = config.out_min_q27, config.out_max_q27
    if not lo <= duty_q27 <= hi:
        raise ValueError(f"holding {rpm:g} rpm needs duty {duty_q27 / DUTY_ONE:.3f} "
                         f"(DC gain {dc_rpm_per_duty:.4g} rpm/duty), outside the loop's "
                         f"{lo / DUTY_ONE:.3g}..{hi / DUTY_ONE:.3g}")
    x = x_per_duty * (duty_q27 * _DUTY_LSB)
    return OperatingPoint(float(rpm), x, int(_quantise_q4(float(plant.c[0] @ x) * RPM_ONE)),
                          duty_q27)


def dc_gain(plant: DiscretePlant) -> float:
    """The plant's steady-state rpm per unit duty (inf or nan for a pole at z = 1)."""
    return float(plant.c[0] @ _equilibrium_per_duty(plant))


def _equilibrium_per_duty(plant: DiscretePlant) -> np.ndarray:
    """x = (I - A)^-1 B: the steady state per unit duty (inf where A has a pole at 1)."""
    try:
        return np.linalg.solve(np.eye(plant.order) - plant.a, plant.b[:, 0])
    except np.linalg.LinAlgError:
        return np.full(plant.order, math.inf)


OBJECTIVES = {
    "itae": "integral of t |e| dt / r (s^2)",
    "iae": "integral of |e| dt / r (s)",
    "ise": "integral of (e / r)^2 dt (s)",
    "itse": "integral of t (e / r)^2 dt (s^2)",
}


@dataclass(frozen=True)
class StepMetrics:
    """Step-response figures per candidate (arrays of shape (N,)).

    Measured on the speed as the board measures and logs it -- the true rpm quantised to
    rpm_q4 when taken, before the loop's delay -- so that a prediction is scored as `host step`
    scores the board's log.  (On the true speed, a residual below the measurement's 1/16 rpm,
    which neither the controller nor the log can see, decided up to ~10 % of an ITAE over 10 s:
    docs/tuning.md.)  Over the run's horizon, for the step of the setpoint
    from ``r0`` (0: from rest) to ``r``: every figure is of the change, the speed as the
    fraction ``(rpm - r0) / (r - r0)`` of the step.  Error integrals are rectangle sums at the
    control period of the error normalised by the step, ``e / (r - r0)``, so they compare
    across plants, setpoints and operating points (see `OBJECTIVES` for the units; ``r`` there
    is the step ``r - r0``).  Times are inf where the response never gets there within the
    horizon.  ``steady_state_error`` is ``(r - rpm_end) / (r - r0)`` (a fraction);
    ``peak_duty`` a fraction; ``saturated_s`` the time the duty sat at a limit.
    """

    rise_time_s: np.ndarray
    settling_time_s: np.ndarray
    overshoot_percent: np.ndarray
    steady_state_error: np.ndarray
    itae: np.ndarray
    iae: np.ndarray
    ise: np.ndarray
    itse: np.ndarray
    peak_duty: np.ndarray
    saturated_s: np.ndarray

    @classmethod
    def from_table(cls, table: np.ndarray) -> StepMetrics:
        """From the kernel's (N, 10) table, columns in field order."""
        return cls(*(np.ascontiguousarray(table[:, k]) for k in range(table.shape[1])))

    def objective(self, name: str) -> np.ndarray:
        if name not in OBJECTIVES:
            raise ValueError(f"unknown objective {name!r} (have: {', '.join(OBJECTIVES)})")
        return getattr(self, name)

    def row(self, j: int) -> dict:
        """Candidate ``j`` as a dict of floats."""
        return {k: float(getattr(self, k)[j]) for k in self.__dataclass_fields__}


_METRICS = len(StepMetrics.__dataclass_fields__)


@dataclass(frozen=True)
class LoopRun:
    """One run: arrays of shape (T, N), row k at ``t_s[k] = k dt``.

    ``rpm`` is the plant's true speed, ``rpm_q4`` the measurement the controller used at step
    k (quantised, delayed), ``duty_q27`` the duty applied (the Pid's output after the duty
    limit and slew), held over the period that follows.  The
    traces are None when `simulate` was asked for ``metrics`` only.
    """

    t_s: np.ndarray
    rpm: np.ndarray | None
    rpm_q4: np.ndarray | None
    duty_q27: np.ndarray | None
    config: LoopConfig = field(repr=False)
    metrics: StepMetrics | None = field(default=None, repr=False)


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
    k = dc_gain(plant)
    if z.size == 0 or not (math.isfinite(k) and k > 0):
        raise ValueError("an acceleration limit needs a stable plant with a positive DC gain")
    tau_s = -plant.dt_s / math.log(float(z.max()))
    return accel_limit_rpm_per_s * tau_s / k


def simulate(plant: DiscretePlant, gains: SwarmGains, setpoint_q4, config: LoopConfig,
             step_rpm: float | None = None, record: bool = True,
             compiled: bool = True, start: OperatingPoint | None = None,
             load_duty=None, headroom_duty: float = math.inf) -> LoopRun:
    """Run the loop for every gain set in ``gains`` over the setpoint sequence.

    Parameters
    ----------
    plant : DiscretePlant
        Discretised at ``config.rate_hz`` (checked).
    gains : SwarmGains
        N gain sets, from `swarm_gains` with the same ``config``.
    setpoint_q4 : array_like of int
        Setpoint per control step in rpm_q4, shape (T,) (shared) or (T, N).
    config : LoopConfig
    step_rpm : float, optional
        When given (> 0), the run is a step from ``start`` (rest by default) to ``step_rpm``
        and its `StepMetrics` are measured as it runs (``LoopRun.metrics``).
    record : bool
        Keep the (T, N) traces; False saves their memory when only the metrics are wanted.
    compiled : bool
        False runs the reference `_loop` as plain Python, candidate by candidate (the same
        results; for tests and the benchmark's baseline), as True does without numba.
    start : OperatingPoint, optional
        The steady state the run starts in (`operating_point`); None: at rest.
    load_duty : float or array_like of float, optional
        A load at the plant's input, in duty (fraction): added to the applied duty before the
        plant, per control step (shape (T,)) or from step 0 on (a scalar).  A hill is a
        negative step of it: the motor needs more duty for the same speed.  None: no load.
    headroom_duty : float
        The power stage's current limit (`current_headroom_duty`): the plant's input (duty
        and load) is at most its speed over the DC gain plus this.  inf: no limit.
    """
    if abs(plant.dt_s - config.dt_s) > 1e-12:
        raise ValueError("the plant was discretised at another rate than the loop's")
    start = operating_point(plant, config, 0.0) if start is None else start
    if step_rpm is not None and not (step_rpm > 0 and step_rpm != start.rpm):
        raise ValueError("the step's setpoint must be > 0 rpm and differ from its start")
    config.firmware_pid()  # validates the configuration like the board would
    config.firmware_output()
    sp = np.asarray(setpoint_q4, dtype=np.int64)
    steps, n = sp.shape[0], gains.size
    n_sp = 1 if sp.ndim == 1 else sp.shape[1]
    if n_sp not in (1, n):
        raise ValueError("setpoint_q4 must have shape (T,) or (T, N)")
    traces = steps * n if record else 0
    load = np.zeros(steps) if load_duty is None else np.broadcast_to(
        np.asarray(load_duty, dtype=float), (steps,)).copy()
    if not np.all(np.isfinite(load)):
        raise ValueError("load_duty must be finite")
    if not headroom_duty > 0:
        raise ValueError("headroom_duty must be > 0")
    args = _kernel_args(plant, gains, sp, n_sp, config, step_rpm, traces, start, load,
                        headroom_duty)
    if compiled and jit.COMPILED:
        _lockstep(*args)
    else:  # in plain Python, candidate by candidate on Python numbers is the fastest
        args = [a.tolist() for a in args]  # Python ints and floats, not numpy scalars
        jit.plain(_loop)(*args)
    rpm, meas, duty, table = (np.asarray(a) for a in args[6:10])
    metrics = StepMetrics.from_table(table.reshape(n, _METRICS)) if step_rpm else None
    shape = (steps, n)
    return LoopRun(np.arange(steps) * config.dt_s,
                   rpm.reshape(shape) if record else None,
                   meas.reshape(shape).astype(np.int64) if record else None,
                   duty.reshape(shape).astype(np.int64) if record else None, config, metrics)


def _kernel_args(plant, gains, sp, n_sp, config, step_rpm, traces, start, load,
                 headroom_duty=math.inf) -> list:
    """`_loop`'s arguments: flat arrays, outputs and scratch included.  No step (``step_rpm``
    None) is passed as a step to the start's own speed, which the kernel does not measure."""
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
            np.zeros(traces), np.zeros(traces, dtype=np.int64), np.zeros(traces, dtype=np.int64),
            np.full(n * _METRICS, np.nan), x.ravel(),
            np.full(n * (delay + 1), start.rpm_q4, dtype=np.int64),
            np.array([start.rpm if step_rpm is None else step_rpm, config.dt_s, start.rpm,
                      1.0 / dc_gain(plant) if math.isfinite(headroom_duty) else 0.0,
                      headroom_duty]),
            np.ascontiguousarray(load, dtype=float)]


@jit.kernel
def _loop(a, b, c, sp_q4, coef, cfg, rpm_out, meas_out, duty_out, table, x, pending, rt,
          load):
    """Every candidate's run, one after the other (flat arrays; see `_kernel_args`, `_run`)."""
    n = len(coef) // _COEFS
    for j in range(n):
        _run(j, n, a, b, c, sp_q4, coef, cfg, rpm_out, meas_out, duty_out, table, x, pending,
             rt[0], rt[1], rt[2], load, rt[3], rt[4])


@jit.kernel
def _run(j, n, a, b, c, sp_q4, coef, cfg, rpm_out, meas_out, duty_out, table, x, pending,
         step_rpm, dt_s, from_rpm, load, inv_gain, headroom):
    """Candidate ``j`` from its start (rest, or steady at ``from_rpm``): plant, quantised and
    delayed measurement, `_pid_step`, `_output`, the load added before the plant, the power
    stage's current limit (``headroom`` over ``rpm * inv_gain``); figures of the step to
    ``step_rpm``."""
    steps, delay, lo, hi, n_sp, duty_slew = cfg[0], cfg[1], cfg[2], cfg[3], cfg[6], cfg[7]
    order = len(b)
    xo = 2 * j * order  # this candidate's plant state, then its scratch copy
    slots = delay + 1  # ring buffer: a measurement is used `delay` steps after it is taken
    po = j * slots
    sp_col = j if n_sp > 1 else 0
    record = len(duty_out) > 0
    start_q4, start_q27 = cfg[8], cfg[9]
    sp_q12, prev_q4, d_q27 = start_q4 << SP_SHIFT, start_q4, 0  # Pid.reset(start_q4, start_q27)
    i_q27 = hi if start_q27 > hi else lo if start_q27 < lo else start_q27
    duty = start_q27  # the applied duty: Failsafe's last (0 at boot)
    measure = step_rpm != from_rpm
    step_size = step_rpm - from_rpm if measure else 1.0
    acc = _track_start()
    o = j * _COEFS
    coef_j = (coef[o], coef[o + 1], coef[o + 2], coef[o + 3], coef[o + 4], coef[o + 5],
              coef[o + 6], coef[o + 7])
    slot = 0  # pending[po + slot] is read now and refilled, so it is read again `slots` later
    for k in range(steps):
        rpm = 0.0
        for m in range(order):
            rpm += c[m] * x[xo + m]
        taken_q4 = _quantise_q4(rpm * RPM_ONE)  # measured now, used `delay` steps later
        pending[po + (slot + delay if slot + delay < slots else slot + delay - slots)] = (
            taken_q4)
        y_q4 = pending[po + slot]
        slot = slot + 1 if slot + 1 < slots else 0
        request, sp_q12, prev_q4, d_q27, i_q27 = _pid_step(
            coef_j, cfg[4], cfg[5], lo, hi, sp_q12, prev_q4, d_q27, i_q27,
            sp_q4[k * n_sp + sp_col], y_q4)
        duty = _output(request, duty, hi, duty_slew)
        if record:
            rpm_out[k * n + j] = rpm
            meas_out[k * n + j] = y_q4
            duty_out[k * n + j] = duty
        if measure:
            acc = _track(acc, k, k * dt_s, (taken_q4 / RPM_ONE - from_rpm) / step_size, duty,
                         lo, hi)
        u = duty * _DUTY_LSB + load[k]
        top = rpm * inv_gain + headroom
        _plant_step(a, b, x, xo, order, top if u > top else u)
    if measure:
        _track_finish(acc, dt_s, table, j * _METRICS)


@jit.kernel
def _lockstep(a, b, c, sp_q4, coef, cfg, rpm_out, meas_out, duty_out, table, x, pending, rt,
              load):
    """`_loop`'s runs, to the same bits, time-major: step k of every candidate, then k + 1.

    Each candidate's state is a column of (part, candidate) arrays, and each part of the step
    a loop over the candidates: LLVM vectorises those of the plant, the measurement and the
    figures, and the PID steps of different candidates overlap.  2-D arrays, because numba's
    negative-index check on ``v[r * n + j]`` hides from LLVM that ``j`` runs through memory in
    order (on ``v[r, j]`` it falls on the loop-invariant ``r`` only).  ``x`` and ``pending``
    are read for the start state (it is the same for every candidate) and left alone.
    """
    n = len(coef) // _COEFS
    order = len(b)
    steps, delay, lo, hi, pole, slew = cfg[0], cfg[1], cfg[2], cfg[3], cfg[4], cfg[5]
    n_sp, duty_slew, start_q4, start_q27 = cfg[6], cfg[7], cfg[8], cfg[9]
    step_rpm, dt_s, from_rpm, inv_gain, headroom = rt[0], rt[1], rt[2], rt[3], rt[4]
    measure = step_rpm != from_rpm
    step_size = step_rpm - from_rpm if measure else 1.0
    record = len(duty_out) > 0
    slots = delay + 1
    kc = np.empty((_COEFS, n), dtype=np.int64)  # the coefficients, one row per kind
    xs = np.empty((order, n))  # the plant states
    xn = np.empty((order, n))  # the next ones
    for j in range(n):
        for i in range(_COEFS):
            kc[i, j] = coef[j * _COEFS + i]
        for m in range(order):
            xs[m, j] = x[2 * j * order + m]
    taken = np.full((slots, n), start_q4, dtype=np.int64)  # the ring buffer of `_run`
    sp_q12 = np.full(n, start_q4 << SP_SHIFT, dtype=np.int64)
    prev_q4 = np.full(n, start_q4, dtype=np.int64)
    d_q27 = np.zeros(n, dtype=np.int64)
    i_q27 = np.full(n, hi if start_q27 > hi else lo if start_q27 < lo else start_q27,
                    dtype=np.int64)
    duty = np.full(n, start_q27, dtype=np.int64)
    setpoint = np.empty(n, dtype=np.int64)
    rpm = np.empty(n)
    u = np.empty(n)
    acc = _track_start()
    t10, t90, t_out, y_max = (np.full(n, acc[0]), np.full(n, acc[1]), np.full(n, acc[2]),
                              np.full(n, acc[3]))
    itae, iae, ise, itse, err = (np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n),
                                 np.zeros(n))
    duty_max, at_limit = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    slot = 0
    for k in range(steps):
        for j in range(n):  # the plant's output: c x, summed as in `_run`
            rpm[j] = 0.0 + c[0] * xs[0, j]
        for m in range(1, order):
            cm = c[m]
            for j in range(n):
                rpm[j] += cm * xs[m, j]
        now = slot + delay if slot + delay < slots else slot + delay - slots
        for j in range(n):  # measured now, used `delay` steps later
            taken[now, j] = _quantise_q4(rpm[j] * RPM_ONE)
        if n_sp == 1:
            for j in range(n):
                setpoint[j] = sp_q4[k]
        else:
            for j in range(n):
                setpoint[j] = sp_q4[k * n_sp + j]
        load_k = load[k]
        for j in range(n):
            request, sp_q12[j], prev_q4[j], d_q27[j], i_q27[j] = _pid_step(
                (kc[0, j], kc[1, j], kc[2, j], kc[3, j], kc[4, j], kc[5, j], kc[6, j],
                 kc[7, j]), pole, slew, lo, hi, sp_q12[j], prev_q4[j], d_q27[j], i_q27[j],
                setpoint[j], taken[slot, j])
            duty[j] = _output(request, duty[j], hi, duty_slew)
            top = rpm[j] * inv_gain + headroom  # the power stage's current limit
            u_j = duty[j] * _DUTY_LSB + load_k
            u[j] = top if u_j > top else u_j
        if measure:
            t_s = k * dt_s
            for j in range(n):
                (t10[j], t90[j], t_out[j], y_max[j], itae[j], iae[j], ise[j], itse[j],
                 duty_max[j], at_limit[j], err[j]) = _track(
                    (t10[j], t90[j], t_out[j], y_max[j], itae[j], iae[j], ise[j], itse[j],
                     duty_max[j], at_limit[j], err[j]),
                    k, t_s, (taken[now, j] / RPM_ONE - from_rpm) / step_size, duty[j], lo, hi)
        if record:
            for j in range(n):
                rpm_out[k * n + j] = rpm[j]
                meas_out[k * n + j] = taken[slot, j]
                duty_out[k * n + j] = duty[j]
        for i in range(order):  # x <- A x + B u, summed as in `_plant_step`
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
            _track_finish((t10[j], t90[j], t_out[j], y_max[j], itae[j], iae[j], ise[j],
                           itse[j], duty_max[j], at_limit[j], err[j]), dt_s, table,
                          j * _METRICS)


@jit.kernel
def _quantise_q4(y_q4):
    """A speed in rpm_q4 as the estimator reports it: clamped, rounded half to even."""
    y_q4 = RPM_MAX_Q4 if y_q4 > RPM_MAX_Q4 else -RPM_MAX_Q4 if y_q4 < -RPM_MAX_Q4 else y_q4
    return round(y_q4)


@jit.kernel
def _plant_step(a, b, x, xo, order, duty):
    """x <- A x + B duty for the state at ``x[xo:xo+order]`` (scratch right after it)."""
    for i in range(order):
        s = 0.0
        for m in range(order):
            s += a[i * order + m] * x[xo + m]
        x[xo + order + i] = s + b[i] * duty
    for i in range(order):
        x[xo + i] = x[xo + order + i]


@jit.kernel
def _pid_step(coefs, pole, slew, lo, hi, sp_q12, prev_q4, d_q27, i_q27, setpoint_q4, rpm_q4):
    """`firmware.pid.Pid.step`, line for line, on one candidate's ``coefs`` (a tuple of the
    `_COEFS` integers, in `SwarmGains.packed` order).

    Returns ``(duty_q27, sp_q12, rpm_prev_q4, d_q27, i_q27)``: the output and the state.
    """
    kp, ki_step, ki_shift, ki_round, kd_step, e_lim_p, e_lim_i, dy_lim = coefs
    rpm_q4 = RPM_MAX_Q4 if rpm_q4 > RPM_MAX_Q4 else -RPM_MAX_Q4 if (
        rpm_q4 < -RPM_MAX_Q4) else rpm_q4
    setpoint_q4 = RPM_MAX_Q4 if setpoint_q4 > RPM_MAX_Q4 else -RPM_MAX_Q4 if (
        setpoint_q4 < -RPM_MAX_Q4) else setpoint_q4
    target = setpoint_q4 << SP_SHIFT
    if slew > 0 and target - sp_q12 > slew:
        sp_q12 += slew
    elif slew > 0 and sp_q12 - target > slew:
        sp_q12 -= slew
    else:
        sp_q12 = target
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
def _output(duty_q27, prev_q27, duty_max_q27, slew_q27):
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
def _track_start():
    """The figures' running state: t10, t90, last time outside the band, max y, itae, iae,
    ise, itse, peak duty, steps at a limit, last error."""
    return (math.inf, math.inf, -1.0, -math.inf, 0.0, 0.0, 0.0, 0.0, 0, 0, 0.0)


@jit.kernel
def _track(acc, k, t_s, y, duty_q27, lo, hi):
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
def _track_finish(acc, dt_s, table, o):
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
def _measure(rpm, duty_q27, n, step_rpm, from_rpm, dt_s, lo, hi, table):
    """`_track` over recorded traces (flat (T, N) arrays) into ``table``."""
    steps = len(rpm) // n
    step_size = step_rpm - from_rpm
    for j in range(n):
        acc = _track_start()
        for k in range(steps):
            measured = _quantise_q4(rpm[k * n + j] * RPM_ONE) / RPM_ONE
            acc = _track(acc, k, k * dt_s, (measured - from_rpm) / step_size,
                         duty_q27[k * n + j], lo, hi)
        _track_finish(acc, dt_s, table, j * _METRICS)


def step_metrics(run: LoopRun, setpoint_rpm: float, from_rpm: float = 0.0) -> StepMetrics:
    """The figures of a recorded step from ``from_rpm`` (0: rest) to ``setpoint_rpm`` (see
    `StepMetrics`).

    The same code as the figures `simulate` measures as it runs; ``run`` may be a log from a
    board resampled on the control period.
    """
    if not (setpoint_rpm > 0 and setpoint_rpm != from_rpm):
        raise ValueError("the step's setpoint must be > 0 rpm and differ from its start")
    if run.rpm is None or run.duty_q27 is None:
        raise ValueError("the run kept no traces (simulate(..., record=False))")
    n = run.rpm.shape[1]
    table = np.full(n * _METRICS, np.nan)
    _measure(np.ascontiguousarray(run.rpm, dtype=float).ravel(),
             np.ascontiguousarray(run.duty_q27, dtype=np.int64).ravel(), n,
             float(setpoint_rpm), float(from_rpm), run.config.dt_s, run.config.out_min_q27,
             run.config.out_max_q27, table)
    return StepMetrics.from_table(table.reshape(n, _METRICS))


def step_setpoint_q4(setpoint_rpm: float, horizon_s: float, config: LoopConfig) -> np.ndarray:
    """The setpoint ``setpoint_rpm`` from t = 0 on, in rpm_q4, one value per control step: a
    step from wherever the run starts (`simulate`'s ``start``)."""
    steps = int(round(horizon_s * config.rate_hz))
    q4 = int(round(setpoint_rpm * RPM_ONE))
    return np.full(steps, q4, dtype=np.int64)
