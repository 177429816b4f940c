"""Gain scheduling by speed: the single set that serves every surveyed speed, the schedule
scored on the board's scheduled loop, and the rule that says whether the schedule pays.

A survey gives one model per speed; `host tune --schedule` tunes each for the ride at its own
speed (the table's points) and, here, searches the one gain set best over all of them
(`single_search`: the sum over speeds of the ride cost relative to that of the speed's own
set).
`figures_single` and `figures_schedule` score both at every surveyed speed, on that speed's
model, and halfway between two, on the mean of their models (`mean_plant`): the ride's small
step, hill and duty noise from that operating point, the schedule run as the firmware runs it
(`firmware.schedule`'s grid, its entry picked by the slewed setpoint: `kernels.scheduled`).
`decide` applies the rule of docs/tuning.md ("Gain scheduling: when it pays").
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from host.tuning import closedloop, discrete, engine, firefly, loopconfig, metrics

MARGIN = 0.10  # the schedule pays if 10 % better on a figure somewhere ...
TOLERANCE = 0.05  # ... and nowhere more than 5 % worse on either
FIGURES = ("itae", "hill_iae_rpm_s")  # what a rider feels of the speed held: step and hill
_RPM_LSB = 1.0 / 16.0  # the speed's resolution (rpm_q4)
NOISE_FLOOR = 0.005  # duty std: half a percent of duty is no difference


@dataclass(frozen=True)
class Point:
    """A table point: the speed (rpm) and the gains tuned for it there (q23), with the method
    that gave them."""

    rpm: float
    q23: tuple[int, int, int]
    method: str


@dataclass(frozen=True)
class Figures:
    """One gain set (or the schedule) at one operating point on one model: the step's ITAE
    (s^2 of e/r), the hill's IAE (rpm s), Ms, the duty noise (std) and whether every hard
    limit holds (margins, Ms and duty noise of the gains in force there; the step settles)."""

    itae: float
    hill_iae_rpm_s: float
    ms: float
    duty_noise: float
    feasible: bool


@dataclass(frozen=True)
class Row:
    """One row of the comparison: the operating point (rpm), the plant it was scored on
    (a surveyed speed's model, or between two the mean of theirs: ``model``, e.g. "100" or
    "100|200"), the step's size (rpm) and the figures."""

    rpm: float
    model: str
    step_rpm: float
    single: Figures
    schedule: Figures

    def floor(self, key: str) -> float:
        """The smallest difference of figure ``key`` that counts: what the board's speed
        resolution (1/16 rpm) makes of an error held for the first second -- ITAE of e/r
        (1/16)/r x 1/2 s^2, hill IAE 1/16 rpm s -- and `NOISE_FLOOR` of duty std."""
        if key == "itae":
            return _RPM_LSB / self.step_rpm * 0.5
        return _RPM_LSB * 1.0 if key == "hill_iae_rpm_s" else NOISE_FLOOR

    def change(self, key: str) -> float:
        """schedule / single - 1 for figure ``key``; 0 where the difference is under
        `floor`."""
        a, b = getattr(self.schedule, key), getattr(self.single, key)
        if not (math.isfinite(a) and math.isfinite(b)):
            return 0.0 if a == b else math.inf if a > b else -1.0
        if abs(a - b) <= self.floor(key):
            return 0.0
        return a / b - 1.0 if b > 0 else math.inf


@dataclass(frozen=True)
class Decision:
    """Whether the schedule pays, and the one-line reason."""

    pays: bool
    reason: str


def single_search(problems: Sequence[engine.Problem], own: Sequence[np.ndarray],
                  settings: firefly.Settings | None = None, seed: int | None = 0,
                  progress: Callable[[int, int], None] | None = None) -> np.ndarray:
    """The one gain set (kp, ki, kd) best over every speed's ride problem (as each speed was
    tuned: its reference and penalties): the fewest speeds where it misses a hard limit, then
    the lowest sum over speeds of the cost relative to that of the speed's ``own`` set (a set
    that meets them everywhere, if one is found, beats any that does not, however much its
    sum), among the firefly's optimum over the union of the speeds' default bounds and the
    ``own`` sets."""
    problems = list(problems)
    sets = np.vstack([np.atleast_2d(g) for g in own])
    if len(problems) != sets.shape[0] or not problems:
        raise ValueError("a single set needs one own set per speed")
    scale = np.array([engine.evaluate(p, g[None, :]).cost[0]
                      for p, g in zip(problems, sets, strict=True)])
    if not np.all(np.isfinite(scale) & (scale > 0)):
        raise ValueError("a speed's own set has no finite ride cost")

    def cost(g: np.ndarray) -> np.ndarray:
        """Speeds missed + the relative sum squashed into [0, 1): lexicographic, and the
        search compares costs only, so the squashing changes no choice among equals."""
        total = np.zeros(np.atleast_2d(g).shape[0])
        missed = np.zeros_like(total)
        for p, c in zip(problems, scale, strict=True):
            ev = engine.evaluate(p, g)
            total += ev.cost / c
            missed += ~ev.feasible
        with np.errstate(invalid="ignore"):
            squashed = np.where(np.isfinite(total), total / (1.0 + total), 1.0)
        return missed + squashed

    bounds = [engine.default_bounds(p) for p in problems]
    union = firefly.Bounds.from_ranges(np.min([b.lower for b in bounds], axis=0),
                                       np.max([b.upper for b in bounds], axis=0))
    found = firefly.minimise(cost, union, settings, seed, progress).gains
    sets = engine.quantise(np.vstack([found[None, :], sets])) / float(1 << 23)
    return sets[int(np.argmin(cost(sets)))]


def table(points: Sequence[Point]) -> list[tuple[int, int, int, int]]:
    """The points as the board takes them: (rpm_q4, kp_q23, ki_q23, kd_q23)."""
    from firmware.fixedpoint_host import rpm_to_q4

    return [(rpm_to_q4(p.rpm), *p.q23) for p in points]


def grid(points: Sequence[Point], config: loopconfig.LoopConfig):
    """The firmware's grid for the table ``points`` (`firmware.schedule`): its entries'
    gains (G, 3) q23, their `loopconfig.SwarmGains` and the table as `closedloop.simulate`
    takes it (steps per segment, points, their rpm_q4...)."""
    from firmware import schedule as fw

    t = table(points)
    q = np.array(fw.grid(t), dtype=np.int64)
    sched = np.array([fw.steps(len(t)), len(t), *(p[0] for p in t)], np.int64)
    return q, loopconfig.swarm_gains(q[:, 0], q[:, 1], q[:, 2], config), sched


def entry_q23(board_points, rpm_q4: int) -> tuple[int, int, int]:
    """The q23 gains the firmware's grid for ``board_points`` ((rpm_q4, kp_q23, ki_q23, kd_q23)
    each) runs at a steady setpoint ``rpm_q4`` (`firmware.schedule`'s rule)."""
    from firmware import schedule as fw

    entry = fw.index(tuple(p[0] for p in board_points), fw.steps(len(board_points)), rpm_q4)
    return fw.grid(board_points)[entry]


def held(points: Sequence[Point], rpm_q4: int) -> np.ndarray:
    """The gains (kp, ki, kd) the schedule runs at a steady setpoint ``rpm_q4``."""
    return np.array(entry_q23(table(points), rpm_q4), float) / float(1 << 23)


def figures_single(problem: engine.Problem, gains: np.ndarray) -> Figures:
    """A single set's figures at ``problem``'s operating point."""
    return _figures(problem, engine.evaluate(problem, np.atleast_2d(gains), full=True), None)


def figures_schedule(problem: engine.Problem, points: Sequence[Point]) -> Figures:
    """The schedule's figures at ``problem``'s operating point: its step run on the
    scheduled loop (the gains follow the setpoint as on the board); the hill, Ms, margins and
    noise of the gains in force at the operating point (the hill holds the setpoint, so the
    schedule does not move)."""
    _, sg, sched = grid(points, problem.config)
    start = problem.start()
    ev = engine.evaluate(problem, held(points, start.rpm_q4)[None, :], full=True)
    run = closedloop.simulate(problem.plant, sg, problem.setpoint_q4(), problem.config,
                              step_rpm=problem.setpoint_rpm, record=False, start=start,
                              headroom_duty=problem.headroom_duty(), schedule=sched)
    return _figures(problem, ev, run.metrics)


def _figures(problem: engine.Problem, ev: engine.Evaluation,
             step: metrics.StepMetrics | None) -> Figures:
    """The figures of ``ev``; with ``step``, the scheduled step's in place of the held set's
    (and the hard limits judged on it)."""
    row = ev.row(0)
    feasible = bool(ev.feasible[0])
    if step is not None:
        feasible = bool(engine.score(problem, step, ev.margins, ev.hill, ev.duty_noise)[1][0])
        row["itae"] = float(step.itae[0])
    return Figures(row["itae"], row["hill_iae_rpm_s"], row["ms"], row["duty_noise"], feasible)


def evaluation_points(speeds: Sequence[float]) -> list[tuple[float, int, int]]:
    """(operating rpm, index of the model, index of the other model) for every surveyed speed
    (both indices its own) and every midpoint between two (its neighbours)."""
    out = []
    for i, rpm in enumerate(speeds):
        out.append((rpm, i, i))
        if i + 1 < len(speeds):
            out.append((0.5 * (rpm + speeds[i + 1]), i, i + 1))
    return out


def mean_plant(p: discrete.DiscretePlant, q: discrete.DiscretePlant) -> discrete.DiscretePlant:
    """The plant between two surveyed speeds: the mean of their responses, (P + Q) / 2 --
    its DC gain and step response halfway between theirs -- as P and Q side by side (each
    with its own dead time), their outputs averaged."""
    if abs(p.dt_s - q.dt_s) > 1e-12:
        raise ValueError("the two plants were discretised at different rates")
    n, m = p.order, q.order
    a = np.zeros((n + m, n + m))
    a[:n, :n], a[n:, n:] = p.a, q.a
    b = np.vstack([p.b, q.b])
    c = 0.5 * np.hstack([p.c, q.c])
    num = 0.5 * np.polyadd(np.polymul(p.num_z, q.den_z), np.polymul(q.num_z, p.den_z))
    return discrete.DiscretePlant(a, b, c, num, np.polymul(p.den_z, q.den_z), p.dt_s)


def decide(rows: Sequence[Row], margin: float = MARGIN,
           tolerance: float = TOLERANCE) -> Decision:
    """The rule: the schedule pays when it meets every hard limit at every point, is at least
    ``margin`` better than the single set on the step ITAE or the hill IAE (`FIGURES`) at some
    point, and nowhere more than ``tolerance`` worse on either (differences under `Row.floor`
    are ties) -- or when the single set misses a hard limit somewhere and the schedule does
    not.  Otherwise one set is enough.  The duty noise is not compared: each point's ride
    optimum already traded it against the step and the hill at its speed."""
    bad = [_at(r) for r in rows if not r.schedule.feasible]
    missed = [_at(r) for r in rows if not r.single.feasible]
    if bad and missed:
        return Decision(False, "neither the schedule nor one set meets every hard limit (the "
                               f"schedule misses at {', '.join(bad)}, the single set at "
                               f"{', '.join(missed)}): survey more speeds or relax --max-ms")
    if bad:
        return Decision(False, "one set is enough: the schedule misses a hard limit at "
                               + ", ".join(bad))
    if missed:
        return Decision(True, "the schedule pays: the single set misses a hard limit at "
                              + ", ".join(missed))
    best = min(((r.change(k), k, r) for r in rows for k in FIGURES), key=lambda t: t[0])
    worst = max(((r.change(k), k, r) for r in rows for k in FIGURES), key=lambda t: t[0])
    gain = (f"{_NAMES[best[1]]} {_pct(-best[0])} % lower at {_at(best[2])}"
            if best[0] < 0 else "no figure better anywhere")
    loss = (f"{_NAMES[worst[1]]} {_pct(worst[0])} % higher at {_at(worst[2])}"
            if worst[0] > 0 else "no figure worse anywhere")
    if best[0] > -margin:
        return Decision(False, f"one set is enough: the schedule's best is {gain}, under the "
                               f"{100 * margin:g} % it must gain ({loss})")
    if worst[0] > tolerance:
        return Decision(False, f"one set is enough: the schedule gains ({gain}) but loses "
                               f"more than {100 * tolerance:g} % ({loss})")
    return Decision(True, f"the schedule pays: {gain}, and {loss}")


_NAMES = {"itae": "step ITAE", "hill_iae_rpm_s": "hill IAE"}


def _pct(fraction: float) -> str:
    pct = 100 * fraction
    return f"{pct:.0f}" if pct >= 10 else f"{pct:.1f}"


def _at(row: Row) -> str:
    return f"{row.rpm:g} rpm" + (" (between the surveyed speeds)" if "|" in row.model else "")
