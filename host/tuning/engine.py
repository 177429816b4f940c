"""Tuning methods judged on the loop the board runs: the rules, Ziegler–Nichols and firefly.

Every method's gains are quantised to the firmware's q23 integers and scored by the same
fixed-point closed-loop simulation (`host.tuning.closedloop`) and the same discrete-loop analysis
(`host.tuning.discrete`).  The firefly's cost is the stated objective times a penalty factor for
each violated constraint (see `Constraints`) and each missed hard limit (`Limits`).

The ride objective (``"ride"``, `Ride`) scores what a rider feels, at the operating point:
a small setpoint step (ITAE of e/r), a hill (a duty step at the plant's input: IAE of the
speed), and the duty's noise from the speed measurement's (H2 gain of C/(1+L) times the
estimator's noise), under hard limits on Ms, the margins, the duty noise and settling.
docs/tuning.md explains the weights and the limits.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from firmware.fixedpoint import DUTY_ONE, GAIN_Q, KD_MAX, KI_MAX, KP_MAX, RPM_MAX_Q4
from host import jit
from host.tuning import closedloop, discrete, firefly, limits, loopconfig, metrics, operating, zn

_GAIN_MAX = np.array([KP_MAX, KI_MAX, KD_MAX], float)
_Q23 = float(1 << GAIN_Q)


@dataclass(frozen=True)
class Constraints:
    """Penalised, not forbidden: cost *= 1 + weight * (relative violation) for each.

    ``max_saturated_s`` is the time the duty may sit at a limit in the step (None: no limit).
    """

    max_overshoot_percent: float = 10.0
    max_saturated_s: float | None = None
    min_gain_margin_db: float = limits.MIN_GAIN_MARGIN_DB
    min_phase_margin_deg: float = limits.MIN_PHASE_MARGIN_DEG
    weight: float = 10.0


@dataclass(frozen=True)
class Limits:
    """Hard limits: a gain set that misses one is never chosen (`Evaluation.feasible`).

    ``max_ms`` is the peak sensitivity max |1/(1+L)|; the margins are those of the discrete
    loop; ``max_duty_noise`` the duty's std from the speed measurement's noise (`Ride`'s
    ``noise_rpm`` through C/(1+L)); and the step must settle (inside +-2 %, so with no
    offset) within the horizon.
    """

    max_ms: float = limits.MAX_MS
    min_gain_margin_db: float = limits.MIN_GAIN_MARGIN_DB
    min_phase_margin_deg: float = limits.MIN_PHASE_MARGIN_DEG
    max_duty_noise: float = limits.MAX_DUTY_NOISE


# The ride objective's weights, chosen on training plants the benchmark does not report
# (docs/tuning.md, "The ride objective"): an IAE of the hill's normalised deviation of 0.1 s
# costs as much as a step ITAE of 0.1 s^2 x HILL_WEIGHT; a duty noise std of 0.01 as much as
# a step ITAE of 0.01 s^2 x NOISE_WEIGHT.
HILL_WEIGHT = 1.0  # per s: hill IAE (of the deviation over K |hill|, s) -> ITAE units
NOISE_WEIGHT = 3.0  # s^2 per unit duty std
_HARD_WEIGHT = 100.0  # the search's penalty factor per unit of a hard limit's violation
HILL_RECOVERY_BAND = 0.1  # recovered: within 10 % of the uncontrolled drop K |hill|


@dataclass(frozen=True)
class Ride:
    """The ride scenario: a hill of ``hill_duty`` at the plant's input from t = 0, the speed
    measurement's noise (std ``noise_rpm`` per control period), the weights, and the
    ``reference`` (step ITAE, hill IAE in rpm s) that the search must match or beat on both
    (the best qualifying textbook set's; None: none), and the gain sets (kp, ki, kd) the
    search starts from beside its random ones, ``starts`` (the qualifying textbook sets: the
    ride's cost can have a broad PI plateau and a narrow PID valley that the Ms limit walls
    apart, docs/tuning.md)."""

    hill_duty: float = -0.05
    noise_rpm: float = 0.0
    hill_weight: float = HILL_WEIGHT
    noise_weight: float = NOISE_WEIGHT
    reference: tuple[float, float] | None = None
    starts: tuple[tuple[float, float, float], ...] = ()


def hall_noise_rpm(rpm: float, pole_pairs: int, n_avg: int, edge_jitter_us: float) -> float:
    """Std of the hall estimator's speed at ``rpm`` (rpm), from the time stamps' jitter.

    The firmware (`firmware.hall.HallRpm`) turns the span of the last ``n_avg`` edges into
    rpm; with 6 p edges a revolution the span is ``n_avg 10 / (rpm p)`` s, and the jitter of
    its two ends (``edge_jitter_us`` each: the standard deviation of one stamp's error, the
    IRQ's latency and the us clock; the emulator's `hil_sim.halls.HallSensors` ``jitter_us``
    means the same) gives ``rpm sqrt(2) jitter / span``; added in quadrature, the 1/16 rpm
    quantisation of rpm_q4.  At fewer edges than one a control period the estimate repeats,
    which this white-noise figure does not model.
    """
    if not (rpm > 0 and pole_pairs > 0 and n_avg > 0 and edge_jitter_us >= 0):
        raise ValueError("hall noise needs rpm, pole pairs and edges averaged > 0, jitter >= 0")
    span_s = n_avg * 10.0 / (rpm * pole_pairs)
    jitter = rpm * math.sqrt(2.0) * edge_jitter_us * 1e-6 / span_s
    return math.hypot(jitter, (1.0 / 16.0) / math.sqrt(12.0))


@dataclass(frozen=True)
class Problem:
    """A tuning problem: plant, loop, step, objective and constraints.

    The step goes from ``from_rpm`` to ``setpoint_rpm``: from rest (0) or from the loop held
    steady at ``from_rpm`` (`operating.operating_point`); the figures are of the change.
    ``limits`` are the hard limits, in the cost as a steep penalty and in
    `Evaluation.feasible` (None: the paper's problem, no hard limits, every stable set
    feasible); ``ride`` the ride objective's scenario (its noise and hill are also what
    ``evaluate(..., full=True)`` reports); ``accel_limit_rpm_per_s`` the power stage's current
    limit as the motor's acceleration at it (`closedloop.current_headroom_duty`; None: none).
    """

    plant: discrete.DiscretePlant
    config: loopconfig.LoopConfig
    setpoint_rpm: float
    horizon_s: float = 10.0
    objective: str = "itae"
    constraints: Constraints = field(default_factory=Constraints)
    from_rpm: float = 0.0
    limits: Limits | None = None
    ride: Ride = field(default_factory=Ride)
    accel_limit_rpm_per_s: float | None = None

    def setpoint_q4(self) -> np.ndarray:
        return closedloop.step_setpoint_q4(self.setpoint_rpm, self.horizon_s, self.config)

    def headroom_duty(self) -> float:
        """The current limit's headroom on the plant's input (duty; inf: no limit)."""
        return closedloop.current_headroom_duty(self.plant, self.accel_limit_rpm_per_s)

    def start(self) -> operating.OperatingPoint:
        """The steady state the step starts in (ValueError if the loop cannot hold it)."""
        return operating.operating_point(self.plant, self.config, self.from_rpm)


@dataclass(frozen=True)
class HillMetrics:
    """The hill's figures per candidate (arrays (N,)): the speed as measured (rpm_q4) against
    the operating point's, over the horizon.  ``iae_rpm_s`` the integral of |deviation| (rpm s),
    ``max_dev_rpm`` its peak (rpm), ``recovery_s`` the time from which it stays inside
    `HILL_RECOVERY_BAND` of the uncontrolled drop (inf: not within the horizon)."""

    iae_rpm_s: np.ndarray
    max_dev_rpm: np.ndarray
    recovery_s: np.ndarray


@dataclass(frozen=True)
class Evaluation:
    """Quantised gains (N, 3) with their step metrics, margins and penalised cost.

    ``hill`` is computed for the ride objective and when `evaluate` is asked for ``full``
    figures, ``duty_noise`` (duty std from the measurement's noise) then and wherever there
    are hard limits (None otherwise); ``feasible`` says where every hard limit (`Limits`)
    holds.
    """

    gains: np.ndarray
    metrics: metrics.StepMetrics
    margins: discrete.Margins
    cost: np.ndarray
    run: metrics.LoopRun = field(repr=False)
    hill: HillMetrics | None = None
    duty_noise: np.ndarray | None = None
    feasible: np.ndarray | None = None
    hill_run: metrics.LoopRun | None = field(default=None, repr=False)

    def row(self, j: int) -> dict:
        """Candidate ``j``'s figures as floats: step metrics, margins, Ms, hill and noise."""
        out = self.metrics.row(j)
        out.update(kp=float(self.gains[j, 0]), ki=float(self.gains[j, 1]),
                   kd=float(self.gains[j, 2]),
                   gain_margin_db=float(self.margins.gain_margin_db[j]),
                   phase_margin_deg=float(self.margins.phase_margin_deg[j]),
                   ms=float(self.margins.ms[j]), cost=float(self.cost[j]))
        if self.hill is not None and self.duty_noise is not None:
            out.update(hill_iae_rpm_s=float(self.hill.iae_rpm_s[j]),
                       hill_max_dev_rpm=float(self.hill.max_dev_rpm[j]),
                       hill_recovery_s=float(self.hill.recovery_s[j]),
                       duty_noise=float(self.duty_noise[j]))
        return out


def quantise(gains: np.ndarray) -> np.ndarray:
    """Gains (N, 3) -> q23 integers (N, 3), clipped into the firmware's ranges."""
    q = np.rint(np.asarray(gains, float) * _Q23)
    return np.clip(q, 0, _GAIN_MAX * _Q23 - 1).astype(np.int64)


def predict_step(num, den, config: loopconfig.LoopConfig, gains: np.ndarray, from_rpm: float,
                 to_rpm: float, horizon_s: float, record: bool = False,
                 dead_time_s: float = 0.0) -> Evaluation:
    """One gain set (kp, ki, kd) on the continuous model num/den, behind its ``dead_time_s``
    (whole control periods, as the tuner scores it), in the board's loop: the step
    ``from_rpm`` (held steady; 0: rest) -> ``to_rpm``.  ValueError for a model or a loop the
    board could not run."""
    plant = discrete.with_input_delay(discrete.discretise(num, den, config.rate_hz),
                                      int(round(dead_time_s * config.rate_hz)))
    problem = Problem(plant, config, to_rpm, horizon_s, from_rpm=from_rpm)
    return evaluate(problem, np.asarray(gains, float).reshape(1, 3), record=record)


def evaluate(problem: Problem, gains: np.ndarray, record: bool = False,
             full: bool = False) -> Evaluation:
    """Score gain sets (rows kp, ki, kd in physical units) on the fixed-point loop.

    ``record`` keeps the runs' traces (``Evaluation.run``), for plots; ``full`` adds the hill
    and the duty noise to a paper objective's figures (the ride objective always has them).
    """
    q = quantise(np.atleast_2d(gains))
    sg = loopconfig.swarm_gains(q[:, 0], q[:, 1], q[:, 2], problem.config)
    start = problem.start()
    run = closedloop.simulate(problem.plant, sg, problem.setpoint_q4(), problem.config,
                              step_rpm=problem.setpoint_rpm, record=record, start=start,
                              headroom_duty=problem.headroom_duty())
    m = run.metrics
    ctl = sg.controller_tf()
    mg = discrete.margins(problem.plant, ctl, problem.config.delay_samples)
    hill = noise = hill_run = None
    ride = problem.objective == "ride"
    if ride or full:
        try:
            hill, hill_run = _hill(problem, sg, start, record)
        except ValueError:  # a paper step to a speed the loop cannot hold on a hill
            if ride:
                raise
            nan = np.full(sg.size, np.nan)
            hill = HillMetrics(nan, nan, nan)
    if ride or full or problem.limits is not None:  # the noise limit is a hard limit
        gain = discrete.duty_noise_gain(problem.plant, ctl, problem.config.delay_samples)
        noise = np.full_like(gain, np.inf)
        np.multiply(problem.ride.noise_rpm, gain, out=noise, where=np.isfinite(gain))
    cost, feasible = score(problem, m, mg, hill, noise)
    return Evaluation(q / _Q23, m, mg, cost, run, hill, noise, feasible,
                      hill_run if record else None)


def score(problem: Problem, m: metrics.StepMetrics, mg: discrete.Margins,
          hill: HillMetrics | None, noise: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """(the penalised cost, where every hard limit holds) of figures already measured: the
    objective (the ride's with its reference) times the constraints' and hard limits'
    penalties; inf where the closed loop is unstable."""
    if problem.objective == "ride":
        base = (m.itae + problem.ride.hill_weight * hill.iae_rpm_s
                / (operating.dc_gain(problem.plant) * abs(problem.ride.hill_duty))
                + problem.ride.noise_weight * noise)
        cost = base * _penalty(m, mg, problem) * _reference_penalty(m, hill, problem)
    else:
        cost = m.objective(problem.objective) * _penalty(m, mg, problem)
    misses = _hard_misses(m, mg, noise, problem)
    cost = cost * (1.0 + _HARD_WEIGHT * misses)  # 1 where there are no limits
    return np.where(mg.stable, cost, np.inf), mg.stable & (misses == 0)


def _hill(problem: Problem, sg: loopconfig.SwarmGains, start: operating.OperatingPoint,
          record: bool = True) -> tuple[HillMetrics, metrics.LoopRun]:
    """The hill from the operating point ``start`` (the step's start; rest has no hill to
    hold, so a step from rest takes its hill at the setpoint's operating point); ``record``
    False keeps only the speed's trace in the run (all the figures need)."""
    if start.rpm == 0:
        start = operating.operating_point(problem.plant, problem.config, problem.setpoint_rpm)
    if not 0 <= start.duty_q27 / DUTY_ONE - problem.ride.hill_duty <= (
            problem.config.out_max_q27 / DUTY_ONE):
        raise ValueError(f"holding {start.rpm:g} rpm on the hill needs more than the duty "
                         "limit")
    steps = int(round(problem.horizon_s * problem.config.rate_hz))
    run = closedloop.simulate(problem.plant, sg, np.full(steps, start.rpm_q4), problem.config,
                              start=start, load_duty=problem.ride.hill_duty,
                              headroom_duty=problem.headroom_duty(),
                              record=True if record else "rpm")
    band = hill_band_rpm(operating.dc_gain(problem.plant), problem.ride.hill_duty)
    return _hill_figures(run.rpm, start.rpm_q4 / 16.0, band, problem.config.dt_s, True), run


def hill(problem: Problem, gains: np.ndarray) -> tuple[HillMetrics, metrics.LoopRun]:
    """The hill of ``problem.ride`` for gain sets (rows kp, ki, kd, quantised as `evaluate`
    does), from the step's operating point: the figures and the run."""
    q = quantise(np.atleast_2d(gains))
    sg = loopconfig.swarm_gains(q[:, 0], q[:, 1], q[:, 2], problem.config)
    return _hill(problem, sg, problem.start())


def hill_band_rpm(dc_gain_rpm_per_duty: float, hill_duty: float) -> float:
    """The recovery band: `HILL_RECOVERY_BAND` of the uncontrolled drop K |hill| (rpm)."""
    return HILL_RECOVERY_BAND * abs(dc_gain_rpm_per_duty * hill_duty)


def hill_metrics(measured_rpm: np.ndarray, hold_rpm: float, band_rpm: float,
                 dt_s: float) -> HillMetrics:
    """A hill's figures from the measured speed (rpm, (T,) or (T, N), one row a control
    period from the load's first step) against the speed held, ``band_rpm`` the recovery band:
    the tuner's prediction and `host step --hill`'s measurement are this one function."""
    return _hill_figures(measured_rpm, hold_rpm, band_rpm, dt_s, False)


def _hill_figures(rpm: np.ndarray, hold_rpm: float, band_rpm: float, dt_s: float,
                  measure: bool) -> HillMetrics:
    """`hill_metrics` of ``rpm`` ((T,) or (T, N)); ``measure``: of the true speed, first
    quantised to rpm_q4 as the board measures it."""
    rpm = np.asarray(rpm, float)
    trace = np.ascontiguousarray(rpm[:, None] if rpm.ndim == 1 else rpm)
    if not trace.shape[0]:
        raise ValueError("a hill's figures need at least one sample")
    n = trace.shape[1]
    iae, peak, last = np.zeros(n), np.zeros(n), np.full(n, -1, dtype=np.int64)
    jit.call(_hill_kernel, trace.size, trace, float(hold_rpm), float(band_rpm), measure, iae,
             peak, last)
    recovery = np.where(last >= trace.shape[0] - 1, np.inf, (last + 1) * dt_s)
    return HillMetrics(iae * dt_s, peak, recovery)


@jit.kernel
def _hill_kernel(rpm, hold, band, measure, iae, peak, last):
    """One pass over the trace, time-major: per candidate the sum and the peak of |rpm - hold|
    and the last sample outside ``band`` (-1: none)."""
    for k in range(rpm.shape[0]):
        for j in range(rpm.shape[1]):
            v = rpm[k, j]
            if measure:
                v = np.rint(min(max(v * 16.0, -RPM_MAX_Q4), RPM_MAX_Q4)) / 16.0
            dev = abs(v - hold)
            iae[j] += dev
            peak[j] = max(peak[j], dev)
            if dev > band:
                last[j] = k


def _hard_misses(m: metrics.StepMetrics, mg: discrete.Margins, noise: np.ndarray | None,
                 problem: Problem) -> np.ndarray:
    """Each candidate's relative violation of the hard limits (0 where all hold); ``noise``
    the duty noise std (needed when there are limits)."""
    lim = problem.limits
    if lim is None:
        return np.zeros_like(m.itae)
    each = _limit_misses(m, mg, noise, lim)
    with np.errstate(invalid="ignore"):
        miss = each["Ms"] + each["GM"] + each["PM"] + each["noise"]
    miss = np.where(np.isfinite(miss), miss, 1e6)
    return miss + each["settle"]


def _limit_misses(m: metrics.StepMetrics, mg: discrete.Margins, noise: np.ndarray,
                  lim: Limits) -> dict[str, np.ndarray]:
    """Each hard limit's relative violation per candidate, by the name the report gives it
    (0 where it holds; nan or inf where a figure is not finite)."""
    with np.errstate(invalid="ignore"):
        return {"Ms": np.maximum(0.0, mg.ms - lim.max_ms) / lim.max_ms,
                "GM": np.maximum(0.0, lim.min_gain_margin_db - mg.gain_margin_db) / max(
                    lim.min_gain_margin_db, 1.0),
                "PM": np.maximum(0.0, lim.min_phase_margin_deg - mg.phase_margin_deg) / max(
                    lim.min_phase_margin_deg, 1.0),
                "noise": np.maximum(0.0, noise - lim.max_duty_noise) / lim.max_duty_noise,
                "settle": np.where(np.isfinite(m.settling_time_s), 0.0, 1.0)}


def missed_limits(problem: Problem, ev: Evaluation, j: int = 0) -> list[str]:
    """The names of the hard limits candidate ``j`` of ``ev`` misses ([] where all hold or
    there are no limits): the same figures `score` penalises."""
    if problem.limits is None:
        return []
    each = _limit_misses(ev.metrics, ev.margins, ev.duty_noise, problem.limits)
    return [name for name, v in each.items() if not v[j] == 0]


def _reference_penalty(m: metrics.StepMetrics, hill: HillMetrics,
                       problem: Problem) -> np.ndarray:
    """A search's penalty for being worse than the reference on the step or the hill."""
    ref = problem.ride.reference
    if ref is None:
        return np.ones_like(m.itae)
    worse = (np.maximum(0.0, m.itae / ref[0] - 1.0)
             + np.maximum(0.0, hill.iae_rpm_s / ref[1] - 1.0))
    # a step, not a slope, at the reference: slightly worse than it is never cheaper
    return np.where(worse > 0, 2.0 + _HARD_WEIGHT * worse, 1.0)


def _penalty(m: metrics.StepMetrics, mg: discrete.Margins, problem: Problem) -> np.ndarray:
    c = problem.constraints
    over = np.maximum(0.0, m.overshoot_percent - c.max_overshoot_percent) / 100.0
    over += np.maximum(0.0, c.min_gain_margin_db - mg.gain_margin_db) / c.min_gain_margin_db
    over += np.maximum(0.0, c.min_phase_margin_deg - mg.phase_margin_deg) / (
        c.min_phase_margin_deg)
    if c.max_saturated_s is not None:
        over += np.maximum(0.0, m.saturated_s - c.max_saturated_s) / problem.horizon_s
    return 1.0 + c.weight * over


def ziegler_nichols(problem: Problem, rule: str = "pid") -> tuple[zn.Ultimate, zn.ZnGains]:
    """Ku, Pu of the discrete loop and the gains of ``rule`` (clipped to the firmware's range)."""
    ult = zn.discrete_ultimate(problem.plant, problem.config.delay_samples)
    return ult, zn.tune(ult, rule)


def default_bounds(problem: Problem) -> firefly.Bounds:
    """Search bounds around the loop's scale: Ku and Pu of the discrete loop.

    kp in [Ku/1000, Ku], ki in [Ku/(1000 Pu), 10 Ku/Pu], kd in [Ku Pu/10**5, Ku Pu/2], each
    inside the firmware's range: wide enough to hold every classic tuning with decades to
    spare, so the answer is not decided by the bounds.
    """
    ult = zn.discrete_ultimate(problem.plant, problem.config.delay_samples)
    if not ult.finite:
        raise ValueError("the discrete loop has no finite ultimate gain: give --bounds")
    ku, pu = ult.ku, ult.pu_s
    lower = np.array([ku / 1e3, ku / (1e3 * pu), ku * pu / 1e5])
    upper = np.array([ku, 10.0 * ku / pu, ku * pu / 2.0])
    top = _GAIN_MAX * (1.0 - 1e-6)
    return firefly.Bounds.from_ranges(np.minimum(lower, top / 1e3), np.minimum(upper, top))


@dataclass(frozen=True)
class Search:
    """A firefly search with the bounds it ended on: ``widened`` names each bound that the
    optimum landed on and that was widened (x10) before the search went on, e.g. "kp upper";
    ``evaluations`` counts every search's (``result.evaluations`` is the last one's)."""

    result: firefly.Result
    bounds: firefly.Bounds
    widened: tuple[str, ...]
    evaluations: int


_EDGE = 0.01  # "on a bound": within 1 % of the range (in the search's own, log, units)
_WIDEN = 10.0
_NAMES = ("kp", "ki", "kd")


# The ride's search: six swarms of nine, each from the given starts (`ride_starts`) and six
# random fireflies, then DE in two islands of three swarms each, the second kept to PIDs
# (`island_floors`).  The ride's cost on some plants has a broad PI plateau beside a narrow
# curved PID valley walled off by the Ms limit (docs/tuning.md, "The ride's basins"): more,
# smaller swarms, each with the textbook sets, reach the valley from most seeds, and an island
# that the plateau cannot hold reaches it from the rest.
RIDE_SETTINGS = firefly.Settings(starts=6, n_fireflies=9, polish_islands=2, polish_points=54,
                                 polish_steps=36)
PID_KD_FLOOR = 1e-2  # the PID island's kd floor, in units of Ku Pu (ZN's PID kd is Ku Pu / 8)
_PID_FLOOR_MAX = 0.75  # the floor's highest place in kd's unit range (a narrow --bounds)


def search_settings(problem: Problem) -> firefly.Settings:
    """The search `host tune` runs on ``problem``: `RIDE_SETTINGS` for the ride, else the
    default (`firefly.Settings()`)."""
    return RIDE_SETTINGS if problem.objective == "ride" else firefly.Settings()


def search(problem: Problem, bounds: firefly.Bounds | None = None,
           settings: firefly.Settings | None = None, seed: int | None = 0,
           progress: Callable[[int, int], None] | None = None,
           max_widen: int = 3) -> Search:
    """`tune_firefly`, then, wherever the optimum lands on a bound, that bound widened x10 and
    the search continued in the wider box (up to ``max_widen`` times; never past the
    firmware's range), so that the bounds do not decide the answer.  Given ``bounds`` are the
    user's and are kept as they are; no ``settings``: `search_settings`; the ride's search
    also starts from `ride_starts`.  A continued search (`continued_settings`) starts from the
    best gains so far and is kept only where it is not dearer; a search of the wider box from
    scratch would cost as much again as the first."""
    b = default_bounds(problem) if bounds is None else bounds
    settings = search_settings(problem) if settings is None else settings
    widened: list[str] = []
    top = _GAIN_MAX * (1.0 - 1e-6)
    starts = ride_starts(problem)
    onward = continued_settings(settings)
    result = tune_firefly(problem, b, settings, seed, progress, starts)
    evaluations = result.evaluations
    for _ in range(0 if bounds is not None else max_widen):
        unit = b.to_unit(result.gains[None, :])[0]
        lower, upper = b.lower.copy(), b.upper.copy()
        for i in range(lower.size):
            if unit[i] >= 1.0 - _EDGE and upper[i] < top[i]:
                upper[i] = min(upper[i] * _WIDEN, top[i])
                widened.append(f"{_NAMES[i]} upper")
            elif unit[i] <= _EDGE and i < 2 and lower[i] > 0:  # kd -> 0 is a PI: fine
                lower[i] = lower[i] / _WIDEN
                widened.append(f"{_NAMES[i]} lower")
        if np.array_equal(lower, b.lower) and np.array_equal(upper, b.upper):
            break
        b = firefly.Bounds.from_ranges(lower, upper)
        if onward is None:
            result = tune_firefly(problem, b, settings, seed, progress, starts)
            evaluations += result.evaluations
        else:
            more = tune_firefly(problem, b, onward, seed, progress, result.gains[None, :])
            evaluations += more.evaluations
            result = more if more.cost <= result.cost else result
    return Search(result, b, tuple(widened), evaluations)


# a continued search: 20 CMA-ES steps of 25 samples (a fifth of a ride search's evaluations)
_CONTINUED_STEPS, _CONTINUED_POINTS, _CONTINUED_STEP = 20, 25, 0.05


def continued_settings(settings: firefly.Settings) -> firefly.Settings | None:
    """How `search` continues in a widened box: a CMA-ES (`firefly.Settings`' "cmaes" polish)
    from the best gains so far, ``_CONTINUED_STEPS`` steps of ``_CONTINUED_POINTS`` samples
    from a deviation of ``_CONTINUED_STEP`` of the unit box: the optimum beyond the old bound
    lies along the valley that led there.  None where ``settings`` have no DE step
    (`firefly.Settings.table1`, ``reference``): those search the wider box again."""
    if settings.reference or not settings.polish_steps or settings.polish_method != "de":
        return None
    return dataclasses.replace(settings, starts=1, n_fireflies=1, generations=0, polish_islands=1,
                               polish_method="cmaes", polish_centres=1,
                               polish_points=_CONTINUED_POINTS, polish_step=_CONTINUED_STEP,
                               polish_steps=_CONTINUED_STEPS)


def ride_starts(problem: Problem) -> np.ndarray | None:
    """The ride search's given starts: ``problem.ride.starts`` and Ziegler–Nichols' PID (a
    high-gain PID, so the PID's basin is searched even when no qualifying rule is a PID);
    None for the paper's objectives, which start at random only."""
    if problem.objective != "ride":
        return None
    sets = [list(g) for g in problem.ride.starts]
    ult, z = ziegler_nichols(problem)
    if ult.finite:
        sets.append([z.kp, z.ki, z.kd])
    return np.array(sets, float).reshape(-1, 3)


def tune_firefly(problem: Problem, bounds: firefly.Bounds | None = None,
                 settings: firefly.Settings | None = None, seed: int | None = 0,
                 progress: Callable[[int, int], None] | None = None,
                 starts: np.ndarray | None = None) -> firefly.Result:
    """Firefly search of the penalised objective on the fixed-point loop, from ``starts``
    (gain sets, rows) beside its random fireflies (`firefly.minimise`)."""
    b = default_bounds(problem) if bounds is None else bounds
    settings = firefly.Settings() if settings is None else settings
    return firefly.minimise(lambda g: evaluate(problem, g).cost, b, settings, seed, progress,
                            starts, island_floors(problem, b, settings))


def island_floors(problem: Problem, bounds: firefly.Bounds,
                  settings: firefly.Settings) -> np.ndarray | None:
    """The islands' floors in ``bounds``' unit box (`firefly.minimise`): for the ride with two
    islands or more, every island but the first keeps kd at ``PID_KD_FLOOR`` Ku Pu or above
    (a PID: below it the derivative's gain at the ultimate frequency is under 6.3 % of Ku, the
    PI plateau and its slopes, which the first island searches), and at most
    ``_PID_FLOOR_MAX`` of its unit range, so that a narrow ``--bounds`` kd range still leaves
    that island a box; None (no floors) otherwise."""
    if problem.objective != "ride" or settings.polish_islands < 2:
        return None
    ult = zn.discrete_ultimate(problem.plant, problem.config.delay_samples)
    floors = np.zeros((settings.polish_islands, 3))
    if ult.finite:
        kd = np.array([[bounds.lower[0], bounds.lower[1], PID_KD_FLOOR * ult.ku * ult.pu_s]])
        floors[1:, 2] = min(float(bounds.to_unit(kd)[0, 2]), _PID_FLOOR_MAX)
    return floors
