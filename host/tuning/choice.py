"""Which scored gain set is chosen: the lowest cost among those that meet every hard limit and,
for the ride, that no qualifying SIMC/AMIGO set beats on both the step and the hill."""

from __future__ import annotations

import dataclasses
import math

from host.tuning import engine, plant, rules

BASELINES = ("simc-pi", "simc-pid", "amigo-pi", "amigo-pid")


def baseline_gains(problem: engine.Problem, model: plant.Model) -> dict[str, list[float]]:
    """SIMC and AMIGO from the model, with the loop's and the plant's dead time."""
    rate = problem.config.rate_hz
    theta = (round(model.dead_time_s * rate) / rate
             + rules.loop_dead_time_s(problem.config.delay_samples, rate))
    return {g.rule: [g.kp, g.ki, g.kd] for g in rules.baselines(model.num, model.den, theta)}


def with_reference(problem: engine.Problem, results: dict) -> engine.Problem:
    """The ride problem with its reference: the best step ITAE and the best hill IAE among the
    SIMC and AMIGO sets that meet the hard limits (each may come from another set); those
    sets are also where the search starts (`engine.Ride.starts`)."""
    ok = [results[k] for k in BASELINES if k in results and results[k].feasible[0]]
    if not ok:
        return problem
    ref = (min(float(e.metrics.itae[0]) for e in ok),
           min(float(e.hill.iae_rpm_s[0]) for e in ok))
    starts = tuple(tuple(float(v) for v in e.gains[0]) for e in ok)
    return dataclasses.replace(problem, ride=dataclasses.replace(problem.ride, reference=ref,
                                                                 starts=starts))


def choose(problem, results) -> str | None:
    """The lowest cost among the sets that meet every hard limit and, for the ride, that no
    qualifying SIMC/AMIGO set beats on both the step and the hill; None if none does."""
    ok = [k for k, ev in results.items() if ev.feasible[0] and math.isfinite(ev.cost[0])]
    if problem.objective == "ride":
        ok = [k for k in ok if not dominated_by(problem, results, k)]
    return min(ok, key=lambda k: results[k].cost[0]) if ok else None


def figures(ev: engine.Evaluation) -> tuple[float, float]:
    return float(ev.metrics.itae[0]), float(ev.hill.iae_rpm_s[0])


def dominated_by(problem, results, name) -> list[str]:
    """The qualifying SIMC/AMIGO sets at least as good as ``name`` on both the step ITAE and
    the hill IAE and better on one."""
    mine = figures(results[name])
    out = []
    for k in BASELINES:
        if k == name or k not in results or not results[k].feasible[0]:
            continue
        theirs = figures(results[k])
        if all(t <= m for t, m in zip(theirs, mine, strict=True)) and theirs != mine:
            out.append(k)
    return out


def beats_rules(results, name) -> list[str]:
    """The qualifying SIMC/AMIGO sets that ``name`` is not at least as good as on both."""
    mine = figures(results[name])
    return [k for k in BASELINES if k != name and k in results and results[k].feasible[0]
            and not all(m <= t for m, t in zip(mine, figures(results[k]), strict=True))]
