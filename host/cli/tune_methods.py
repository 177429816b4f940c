"""What `host tune` and `host tune --schedule` share: the model loader, the fit gate, every
method run and scored on one problem, and the gains document of a choice."""

from __future__ import annotations

from typing import NamedTuple

import click
import numpy as np

from firmware.fixedpoint_host import gain_to_q23
from host.errors import HostError
from host.files import gainsfile
from host.tuning import choice, engine, objectives, plant, zn


def load_model(path: str) -> plant.Model:
    """Read model.json through `host.files.modelfile` (its one parser: it checks ``dead_time_s``,
    0 in files that do not hold it) and hash the file."""
    from host.files import modelfile
    from host.files.readfile import JSON_MAX_BYTES, read_bytes, sha256_hex

    read_bytes(path, "model file", JSON_MAX_BYTES)  # a FIFO or a huge file: refused as a model file
    model = modelfile.read_model(path)
    return plant.Model(np.asarray(model.num, float), np.asarray(model.den, float),
                       sha256_hex(path), float(model.operating_point_rpm),
                       float(model.dead_time_s), modelfile.gate_refusal(model, path))


def check_gate(model: plant.Model, force: bool) -> None:
    """Refuse a model that failed `host identify`'s fit gate unless ``force`` (then warn)."""
    if model.gate_refusal and not force:
        raise HostError(f"{model.gate_refusal}; --force tunes it anyway")
    if model.gate_refusal:
        click.echo(f"host: warning: {model.gate_refusal}", err=True)


def limits_text(problem: engine.Problem) -> str:
    lim = problem.limits
    return (f"Ms <= {lim.max_ms:g}, GM >= {lim.min_gain_margin_db:g} dB, PM >= "
            f"{lim.min_phase_margin_deg:g} deg, duty noise <= {lim.max_duty_noise:g} std, "
            f"the step settles within {problem.horizon_s:g} s")


class FireflyRuns(NamedTuple):
    """The firefly's runs: cost per seed, and the seed whose gains were kept (lowest cost)."""

    costs: dict[int, float]
    kept_seed: int


def run_methods(problem, model, method, bounds, seed, runs, relay, quiet):
    """The problem as scored (the ride's with its reference), each method's evaluation, the
    firefly's `FireflyRuns` (None without it) and the bounds it widened."""
    results, ff_runs, widened = {}, None, ()
    sets: dict[str, list[float]] = {}
    try:
        if method in ("zn", "all"):
            for name, rule in (("zn", "pid"), ("zn-some-overshoot", "pid-some-overshoot")):
                _, z = engine.ziegler_nichols(problem, rule)
                sets[name] = [z.kp, z.ki, z.kd]
        if relay is not None:
            z = zn.tune(relay, "pid")
            sets["relay-zn"] = [z.kp, z.ki, z.kd]
        if method in ("rules", "all") or (method == "firefly" and problem.objective == "ride"):
            sets.update(choice.baseline_gains(problem, model))
        results = {k: engine.evaluate(problem, [g], record=True, full=True)
                   for k, g in sets.items()}
        if problem.objective == "ride":
            problem = choice.with_reference(problem, results)
            results = {k: engine.evaluate(problem, v.gains, record=True, full=True)
                       for k, v in results.items()}  # the same figures, costs with reference
        if method in ("firefly", "all"):
            settings = engine.search_settings(problem)
            found = {}
            with click.progressbar(length=runs * settings.progress_steps, label="firefly",
                                   file=None if not quiet else Null()) as bar:
                for s in range(seed, seed + runs):
                    found[s] = engine.search(problem, bounds, settings, s,
                                             progress=lambda done, total: bar.update(1))
            costs = {s: r.result.cost for s, r in found.items()}
            ff_runs = FireflyRuns(costs, min(costs, key=costs.get))
            kept = found[ff_runs.kept_seed]
            widened = kept.widened
            results["firefly"] = engine.evaluate(problem, kept.result.gains[None, :],
                                                 record=True, full=True)
    except ValueError as exc:
        raise HostError(f"cannot tune: {exc}") from exc
    if method == "firefly" and problem.objective == "ride":
        results = {k: v for k, v in results.items() if k == "firefly" or k in choice.BASELINES}
    return problem, results, ff_runs, widened


class Null:
    def write(self, _):
        return 0

    def flush(self):
        pass


def gains_doc(problem, results, best, sha, ff_runs: FireflyRuns | None, widened,
               plant_delay) -> gainsfile.Gains:
    methods = {}
    for name, ev in results.items():
        row = ev.row(0)
        methods[name] = {k: row[k] for k in gainsfile.METHOD_FIELDS + gainsfile.RIDE_FIELDS}
    q = [gain_to_q23(g) for g in results[best].gains[0]]
    objective = {"name": problem.objective, "horizon_s": problem.horizon_s,
                 "setpoint_rpm": problem.setpoint_rpm, "from_rpm": problem.from_rpm,
                 "units": objectives.OBJECTIVES[problem.objective],
                 "max_ms": problem.limits.max_ms,
                 "max_duty_noise": problem.limits.max_duty_noise,
                 "min_gain_margin_db": problem.limits.min_gain_margin_db,
                 "min_phase_margin_deg": problem.limits.min_phase_margin_deg,
                 "hill_duty": problem.ride.hill_duty, "noise_rpm": problem.ride.noise_rpm,
                 "plant_delay_samples": plant_delay,
                 "loop_delay_samples": problem.config.delay_samples}
    if problem.accel_limit_rpm_per_s is not None:
        objective["accel_limit_rpm_per_s"] = problem.accel_limit_rpm_per_s
    if problem.objective == "ride":
        objective.update(hill_weight=problem.ride.hill_weight,
                         noise_weight=problem.ride.noise_weight)
        if problem.ride.reference is not None:
            objective.update(reference_itae=problem.ride.reference[0],
                             reference_hill_iae_rpm_s=problem.ride.reference[1],
                             behind_rules=choice.beats_rules(results, best))
    if ff_runs:  # which firefly run the gains are, so that `host tune --seed` repeats it
        objective.update(firefly_seed=ff_runs.kept_seed, firefly_runs=len(ff_runs.costs),
                         widened_bounds=list(widened))
    c = problem.config
    return gainsfile.Gains(int(q[0]), int(q[1]), int(q[2]), best, c.rate_hz, c.d_filter_hz,
                           objective, sha, methods, c.duty_max_pct, c.duty_slew_pct_per_s)
