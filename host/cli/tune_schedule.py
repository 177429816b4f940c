"""``host tune --schedule survey.json``: a gain table by speed, and whether it pays.

Each surveyed speed's model is tuned for the ride at that speed (every method, chosen as
`host tune` chooses); the single set best over all speeds is searched; both are scored at
every speed and between them (`host.tuning.schedule`) and the rule says which to run.  The
gains file holds the single set always (a board without scheduling runs it) and the table
under ``schedule`` only when it pays; ``objective.schedule_decision`` records the comparison.
"""

from __future__ import annotations

import dataclasses
import math

import click
import numpy as np

from firmware.fixedpoint_host import gain_to_q23
from host.cli import tune_methods as tune
from host.errors import HostError
from host.files import gainsfile, surveyfile
from host.tuning import choice, engine, firefly, loopconfig, plant, schedule


@dataclasses.dataclass(frozen=True)
class Options:
    """`host tune`'s options that shape each speed's problem and search."""

    horizon_s: float
    max_ms: float
    max_duty_noise: float
    hill_duty: float
    noise_rpm: float | None
    pole_pairs: int
    hall_avg: int
    edge_jitter_us: float
    seed: int
    runs: int
    config: loopconfig.LoopConfig
    bounds: firefly.Bounds | None
    max_overshoot: float
    force: bool
    quiet: bool


@dataclasses.dataclass(frozen=True)
class _Speed:
    rpm: float
    model: plant.Model
    plant_delay: int


def run(survey_path: str, opts: Options) -> tuple[gainsfile.Gains, list[str]]:
    """Tune the survey's speeds and decide: (the gains file, the report's lines)."""
    speeds = _speeds(survey_path, opts)
    points, problems, per_speed = [], [], {}
    for sp in speeds:
        problem = _problem(sp, sp.rpm, opts)
        problem, results, _, _ = tune.run_methods(problem, sp.model, "all", opts.bounds,
                                                   opts.seed, opts.runs, None, opts.quiet)
        best = choice.choose(problem, results)
        if best is None:
            raise HostError(f"at {sp.rpm:g} rpm no gain set meets the hard limits "
                            f"({tune.limits_text(problem)}): no schedule, no gains written")
        q = tuple(gain_to_q23(g) for g in results[best].gains[0])
        points.append(schedule.Point(sp.rpm, q, best))
        problems.append(problem)
        per_speed[sp.rpm] = results[best]
    settings = firefly.Settings()
    try:
        with click.progressbar(length=settings.progress_steps, label="single set",
                               file=None if not opts.quiet else tune.Null()) as bar:
            single = schedule.single_search(
                problems, [per_speed[p.rpm].gains[0] for p in points], settings, opts.seed,
                progress=lambda done, total: bar.update(1))
        rows = [_row(speeds, rpm, i, j, single, points, opts)
                for rpm, i, j in schedule.evaluation_points([s.rpm for s in speeds])]
    except ValueError as exc:
        raise HostError(f"cannot tune the schedule: {exc}") from exc
    decision = schedule.decide(rows)
    gains = _gains(speeds, problems, points, per_speed, single, rows, decision, opts)
    return gains, _report(points, single, rows, decision)


def _speeds(survey_path: str, opts: Options) -> list[_Speed]:
    entries = surveyfile.read(survey_path)
    if len(entries) < 2:
        raise HostError(f"survey file {survey_path}: one speed only "
                        f"({entries[0].setpoint_rpm:g} rpm): a schedule needs two or more")
    if len(entries) > gainsfile.POINTS_MAX:
        raise HostError(f"survey file {survey_path}: {len(entries)} speeds; the board's table "
                        f"holds at most {gainsfile.POINTS_MAX}")
    out = []
    for e in entries:
        model = tune.load_model(str(e.model_path))
        tune.check_gate(model, opts.force)
        out.append(_Speed(e.setpoint_rpm, model,
                          int(round(model.dead_time_s * opts.config.rate_hz))))
    return out


def _problem(sp: _Speed, rpm: float, opts: Options) -> engine.Problem:
    """The ride at ``rpm`` on ``sp``'s model (its step 5 % up, its hill, its noise there)."""
    ride = plant.ride(sp.model, opts.hill_duty, opts.noise_rpm, opts.pole_pairs,
                      opts.hall_avg, opts.edge_jitter_us, rpm)
    try:
        return plant.problem(sp.model, "ride", None, opts.horizon_s, opts.config,
                             opts.max_overshoot, rpm, opts.max_ms, ride, sp.plant_delay,
                             opts.max_duty_noise)
    except HostError as exc:
        raise HostError(f"the ride at {rpm:g} rpm on the {sp.rpm:g} rpm model: {exc}") from None


def _row(speeds, rpm, i, j, single, points, opts) -> schedule.Row:
    """The comparison at ``rpm`` on speed ``i``'s model, or (``j != i``) halfway between
    speeds ``i`` and ``j`` on the mean of their plants."""
    problem = _problem(speeds[i], rpm, opts)
    name = f"{speeds[i].rpm:g}"
    if j != i:
        other = _problem(speeds[j], rpm, opts)
        problem = dataclasses.replace(problem, plant=schedule.mean_plant(problem.plant,
                                                                         other.plant))
        name += f"|{speeds[j].rpm:g}"
    return schedule.Row(rpm, name, problem.setpoint_rpm - problem.from_rpm,
                        schedule.figures_single(problem, single),
                        schedule.figures_schedule(problem, points))


def _gains(speeds, problems, points, per_speed, single, rows, decision,
           opts) -> gainsfile.Gains:
    """The single set with its figures at the speed where its gain margin is least (what
    `host push` checks), each speed's own set at its speed, the decision, and the table when
    it pays."""
    singles = [engine.evaluate(p, single[None, :], full=True) for p in problems]
    worst = int(np.argmin([ev.margins.gain_margin_db[0] for ev in singles]))
    results = {"single": singles[worst]}
    for p in points:
        results[f"{p.method}@{p.rpm:g}rpm"] = per_speed[p.rpm]
    doc = tune.gains_doc(problems[worst], results, "single", speeds[worst].model.sha256, None,
                          (), speeds[worst].plant_delay)
    doc.objective["speeds_rpm"] = [s.rpm for s in speeds]
    doc.objective["schedule_decision"] = {
        "pays": decision.pays, "reason": decision.reason, "margin": schedule.MARGIN,
        "tolerance": schedule.TOLERANCE, "by": "setpoint",
        "points": [{"rpm": p.rpm, "method": p.method, "kp_q23": p.q23[0], "ki_q23": p.q23[1],
                    "kd_q23": p.q23[2]} for p in points],
        "rows": [{"rpm": r.rpm, "model": r.model, "step_rpm": r.step_rpm,
                  "single": _json(r.single), "schedule": _json(r.schedule)} for r in rows]}
    table = None
    if decision.pays:
        table = {"by": "setpoint", "points": [{"rpm": p.rpm, "kp_q23": p.q23[0],
                                               "ki_q23": p.q23[1], "kd_q23": p.q23[2]}
                                              for p in points]}
    return dataclasses.replace(doc, schedule=table)


def _json(f: schedule.Figures) -> dict:
    return {k: (v if not isinstance(v, float) or math.isfinite(v) else None)
            for k, v in dataclasses.asdict(f).items()}


def _report(points, single, rows, decision) -> list[str]:
    lines = ["schedule points (the ride at each surveyed speed, chosen as host tune chooses):",
             f"{'speed rpm':>10}  {'method':>10}  {'kp':>10}  {'ki':>10}  {'kd':>10}"]
    for p in points:
        g = [q / float(1 << 23) for q in p.q23]
        lines.append(f"{p.rpm:>10g}  {p.method:>10}  " + "  ".join(f"{v:>10.4g}" for v in g))
    lines.append("single set (the best over every surveyed speed): kp {:.4g}, ki {:.4g}, "
                 "kd {:.4g}".format(*single))
    head = ("rpm", "model", "ITAE single", "ITAE sched", "hill single", "hill sched",
            "noise single", "noise sched", "Ms single", "Ms sched")
    lines.append("  ".join(f"{h:>12}" for h in head))
    for r in rows:
        a, b = r.single, r.schedule
        cells = (a.itae, b.itae, a.hill_iae_rpm_s, b.hill_iae_rpm_s, a.duty_noise,
                 b.duty_noise, a.ms, b.ms)
        flags = "" if a.feasible and b.feasible else "  (misses a hard limit: " + ", ".join(
            n for n, f in (("single", a), ("schedule", b)) if not f.feasible) + ")"
        lines.append(f"{r.rpm:>12g}  {r.model:>12}  "
                     + "  ".join(f"{v:>12.4g}" for v in cells) + flags)
    lines.append("units: step ITAE s^2 (of e/r, the ride's 5 % step), hill IAE rpm s, duty noise "
                 "std; model A|B: between two surveyed speeds, the mean of their models")
    lines.append(f"decision: {decision.reason} (rule: at least {100 * schedule.MARGIN:g} % "
                 "better on the step or the hill somewhere, nowhere more than "
                 f"{100 * schedule.TOLERANCE:g} % worse on either, every hard limit met; "
                 "differences within the speed's 1/16 rpm resolution are ties)")
    lines.append("the gains file holds " + ("the schedule and the single set" if decision.pays
                                            else "the single set only (one set is enough)"))
    return lines
