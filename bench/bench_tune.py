"""`host tune`'s search against scipy DE over 40 seeds, and the paper's single run.

* reliability (`_reliability`): on every plant of PLANTS, seeds 0-39, `host tune`'s search
  (``firefly.Settings()``: three small swarms, then differential evolution from their
  fireflies) on `engine.Problem`'s default objective, against scipy's differential_evolution
  given the same evaluation budget and against the paper's single run
  (``Settings.table1()``): median and 90th percentile of the best cost, same-seed wins,
  evaluations, time per search.  The settings were chosen on TUNING_PLANTS and TUNING_SEEDS,
  which are not reported here; `docs_table` is docs/tuning.md's table of them
  (``python -m bench.bench_tune docs`` writes it there from bench/results.json);
* the ride's reliability (`ride_reliability`): on every plant of PLANTS, seeds 0-39,
  `host tune MODEL.json`'s own search (`ride_problem`, `engine.search`) against scipy's
  differential_evolution on the same ride cost with at most its evaluations (`_compare`, as
  the paper's objective above): median, 90th percentile and worst over the median, time per
  search, evaluations; `ride_docs_table` is docs/tuning.md's table of them
  (``python -m bench.bench_tune ride`` prints the same on TUNING_PLANTS and TUNING_SEEDS);
* timing (`_timing`): `host tune`'s own search (`ride_problem`, `engine.search`: the ride
  objective, as `host tune MODEL.json` runs it), the default search and one Table 1 run
  (50 fireflies x (50 + 1) generations = 2 550 evaluations) on the motor
  K/((0.5 s + 1)(0.05 s + 1)), K = 400 rpm/duty, 200 rpm step, on the board's loop,
  numba-compiled, warm, timed alternately (median of several runs, wall and CPU: the machine
  is shared), the first call apart;
* (a) the same closed loop and step figures candidate by candidate as plain Python: the
  reference driver `kernels.loop` run without numba (`closedloop.simulate(...,
  compiled=False)`; the compiled run's `kernels.lockstep` runs the same step functions
  time-major, to the same bits), on a few candidates, extrapolated per evaluation (median of 3
  runs; the margins left out);
* (b) python-control's step_response per candidate for the ideal continuous PID;
* the paper's configuration (`_quality`): best cost at 2 550 evaluations, median over 5
  seeds, on the motor and the paper's plant (output read as 100 rpm per unit, so that rpm_q4
  resolves it): Table 1 (and with ``fa_ndim.m``'s moves, ``table1(reference=True)``, alpha
  damped to 0.1) against scipy's differential_evolution, NiaPy's FireflyAlgorithm and mealpy's
  OriginalFFA (from /tmp/bench-opt when installed there: ``pip install --target
  /tmp/bench-opt niapy mealpy``; never package dependencies), all on the same normalised
  [0, 1]^3 space and cost.
"""

from __future__ import annotations

import json
import pathlib
import statistics
import sys
import time
from typing import NamedTuple

import numpy as np
from scipy import optimize

from host.tuning import closedloop, discrete, engine, firefly, kernels, loopconfig

SEEDS = range(5)
WARM_RUNS = 5
PLAIN_RUNS = 3
OPT_DIR = "/tmp/bench-opt"
MOTOR = ([400.0], np.polymul([0.5, 1.0], [0.05, 1.0]), 200.0)
PAPER = ([886.0, 95.37], [1.0, 1.069, 5.199, 0.5215], 0.5 * 95.37 / 0.5215)  # x100 rpm


class Plant(NamedTuple):
    """A benchmark plant: duty -> rpm G(s), the step's setpoint, the loop's delay in periods."""

    num: list
    den: list
    setpoint_rpm: float
    delay_samples: int = 1


def _poly(*factors) -> list:
    out = np.array([1.0])
    for f in factors:
        out = np.polymul(out, f)
    return [float(v) for v in out]


# The plants the benchmark reports, firefly against scipy DE over SEEDS_40.  The first four are
# docs/tuning.md's (motor, paper x100, and the two held out there); the last four were written
# down before any optimiser setting was chosen (issue 16's held-out shapes, DC gain 400).
PLANTS = {
    "motor": Plant(*MOTOR),
    "paper_x100": Plant(*PAPER),
    "fast": Plant([300.0], _poly([0.2, 1.0], [0.01, 1.0]), 100.0),
    "reson": Plant([1600.0], _poly([1.0, 0.8, 4.0], [0.3, 1.0]), 150.0),
    "third": Plant([400.0], _poly([2.0, 1.0], [0.15, 1.0], [0.05, 1.0]), 200.0),
    "nmp": Plant(_poly([-0.25, 1.0], [400.0]), _poly([1.0, 1.0], [0.1, 1.0]), 200.0),
    "dead": Plant([400.0], [0.5, 1.0], 200.0, delay_samples=5),  # 20 ms dead time + 1 period
    "lightly_damped": Plant([400.0 * 25.0], [1.0, 1.0, 25.0], 200.0),  # zeta 0.1, 5 rad/s
}
# The plants (and seeds) the optimiser's settings were chosen on; never reported by the bench.
TUNING_PLANTS = {
    "road": Plant([350.0], _poly([6.0, 1.0], [0.05, 1.0]), 200.0),
    "p3z1": Plant(_poly([0.2, 1.0], [400.0]), _poly([0.8, 1.0], [0.05, 1.0], [0.02, 1.0]),
                  150.0),
    "fast2": Plant([250.0], _poly([0.1, 1.0], [0.02, 1.0]), 100.0),
    "reson2": Plant([900.0], _poly([1.0, 0.6, 2.25], [0.2, 1.0]), 150.0),
    "nmp2": Plant(_poly([-0.1, 1.0], [400.0]), _poly([0.5, 1.0], [0.05, 1.0]), 200.0),
    "dead2": Plant([400.0], _poly([1.0, 1.0], [0.05, 1.0]), 200.0, delay_samples=3),
}
SEEDS_40 = range(40)
TUNING_SEEDS = range(1000, 1040)


def _problem(plant: Plant = PLANTS["motor"]) -> engine.Problem:
    """The step `host tune` scores by default (`engine.Problem`'s defaults) on ``plant``."""
    config = loopconfig.LoopConfig(delay_samples=plant.delay_samples)
    discrete_plant = discrete.discretise(plant.num, plant.den, config.rate_hz)
    return engine.Problem(discrete_plant, config, setpoint_rpm=plant.setpoint_rpm)


def ride_model(plant: Plant):
    """``plant`` as `host tune` reads a model: its dead time the plant's delay beyond the
    loop's one period."""
    from firmware.config import Config
    from host.tuning import plant as tplant

    return tplant.Model(np.asarray(plant.num, float), np.asarray(plant.den, float), "bench",
                        dead_time_s=(plant.delay_samples - 1) / Config.rate_hz)


def ride_problem(plant: Plant = PLANTS["motor"]) -> engine.Problem:
    """The problem `host tune MODEL.json` searches by default for ``plant`` (the ride at half
    the speed at full duty, the hall estimator's noise, the SIMC/AMIGO reference and starts),
    built as `host.cli.tune` builds it from `ride_model`."""
    from firmware.config import Config
    from host.tuning import choice
    from host.tuning import plant as tplant

    model = ride_model(plant)
    config = loopconfig.LoopConfig()
    ride = tplant.ride(model, -0.05, None, Config.pole_pairs, Config.hall_n_avg, 20.0, None)
    problem = tplant.problem(model, "ride", None, 10.0, config, 10.0, None,
                             engine.Limits().max_ms, ride, plant.delay_samples - 1)
    rules = {k: engine.evaluate(problem, [g], full=True)
             for k, g in choice.baseline_gains(problem, model).items()}
    return choice.with_reference(problem, rules)


def _plain_python_s(problem: engine.Problem, q23: np.ndarray) -> float:
    """Seconds per candidate of the loop and its figures as plain Python."""
    sg = loopconfig.swarm_gains(q23[:, 0], q23[:, 1], q23[:, 2], problem.config)
    t0 = time.perf_counter()
    closedloop.simulate(problem.plant, sg, problem.setpoint_q4(), problem.config,
                        step_rpm=problem.setpoint_rpm, record=False, compiled=False)
    return (time.perf_counter() - t0) / len(q23)


def _python_control_itae(problem: engine.Problem, gains) -> float:
    import control

    s = control.tf("s")
    plant = control.tf(*PLANTS["motor"][:2])
    kp, ki, kd = gains
    loop = control.feedback((kp + ki / s + kd * s) * plant)
    t = np.linspace(0.0, problem.horizon_s, round(problem.horizon_s * 200) + 1)
    y = control.step_response(loop, t).outputs
    return float(np.trapezoid(t * np.abs(1.0 - y), t))


def _unit_cost(problem: engine.Problem, bounds: firefly.Bounds):
    """The tuner's cost on points of [0, 1]^3 (rows), with an evaluation counter."""
    count = [0]

    def cost(unit: np.ndarray) -> np.ndarray:
        unit = np.atleast_2d(unit)
        count[0] += len(unit)
        return engine.evaluate(problem, bounds.to_gains(unit)).cost

    return cost, count


def de_search(problem, bounds, seed: int, budget: int = 2550) -> tuple[float, np.ndarray]:
    """scipy's differential_evolution within ``budget`` evaluations of the tuner's cost: the
    best cost and its gains."""
    cost, count = _unit_cost(problem, bounds)
    per_generation = 17 * 3
    res = optimize.differential_evolution(
        lambda cols: cost(cols.T), [(0.0, 1.0)] * 3, popsize=17,
        maxiter=budget // per_generation - 1, tol=0.0, seed=seed, vectorized=True,
        updating="deferred", polish=False, init="random")
    assert count[0] <= budget, count[0]  # 51 per generation, the initial one included
    return float(res.fun), bounds.to_gains(np.atleast_2d(res.x))[0]


def _de_best(problem, bounds, seed: int, budget: int = 2550) -> float:
    """scipy's differential_evolution, best cost within ``budget`` evaluations."""
    return de_search(problem, bounds, seed, budget)[0]


def _niapy_best(problem, bounds, seed: int) -> float:
    from niapy.algorithms.basic import FireflyAlgorithm
    from niapy.problems import Problem
    from niapy.task import Task

    cost, count = _unit_cost(problem, bounds)

    class Tuning(Problem):
        def __init__(self):
            super().__init__(dimension=3, lower=0.0, upper=1.0)

        def _evaluate(self, x):
            return float(cost(x)[0])

    algo = FireflyAlgorithm(population_size=50, alpha=0.5, beta0=0.5, gamma=0.5, seed=seed)
    _, best = algo.run(Task(problem=Tuning(), max_evals=2550))
    return float(best)


def _mealpy_best(problem, bounds, seed: int) -> float:
    from mealpy import FFA, FloatVar

    cost, _ = _unit_cost(problem, bounds)
    spec = {"obj_func": lambda x: float(cost(x)[0]), "bounds": FloatVar(lb=[0.0] * 3,
            ub=[1.0] * 3), "minmax": "min", "log_to": None}
    model = FFA.OriginalFFA(epoch=10000, pop_size=50, gamma=0.5, beta_base=0.5, alpha=0.5)
    best = model.solve(spec, termination={"max_fe": 2550}, seed=seed)
    return float(best.target.fitness)


def _others() -> dict:
    """The reference optimisers that can run here: name -> best-cost function."""
    if OPT_DIR not in sys.path:
        sys.path.append(OPT_DIR)  # appended: the venv's numpy and scipy stay first
    found = {"scipy_de": _de_best}
    for name, fn, module in (("niapy_fa", _niapy_best, "niapy"),
                             ("mealpy_ffa", _mealpy_best, "mealpy")):
        try:
            __import__(module)
            found[name] = fn
        except ImportError:
            pass
    return found


def _quality(tag: str, problem: engine.Problem) -> dict:
    """The paper's configuration (Table 1, one run) against the other optimisers at its
    budget, 5 seeds."""
    bounds = engine.default_bounds(problem)
    table1 = firefly.Settings.table1()
    reference = firefly.Settings.table1(reference=True, alpha_final_fraction=0.1)
    costs = {name: [engine.tune_firefly(problem, settings=run, seed=s).cost for s in SEEDS]
             for name, run in (("firefly_table1", table1), ("firefly_fa_ndim_moves", reference))}
    for name, fn in _others().items():
        costs[name] = [fn(problem, bounds, s) for s in SEEDS]
    return {f"{tag}_{name}_median_cost_{len(SEEDS)}_seeds": round(statistics.median(c), 6)
            for name, c in costs.items()}


def _p90(values) -> float:
    return float(np.percentile(values, 90))


def _compare(tag: str, searches: dict, seeds) -> dict:
    """Each of ``searches`` (name -> search(seed) -> (best cost, evaluations)) over ``seeds``,
    timed (wall and CPU) one after the other seed by seed: median, 90th percentile and worst
    of the best cost, evaluations, time per search; "firefly" against "scipy_de" (median and
    90th percentile ratios, seeds no worse)."""
    runs: dict[str, list[float]] = {name: [] for name in searches}
    seconds: dict[str, list[float]] = {name: [] for name in searches}
    cpu: dict[str, list[float]] = {name: [] for name in searches}
    evaluations: dict[str, list[int]] = {name: [] for name in searches}
    wins = 0
    for seed in seeds:
        for name, search in searches.items():
            t0, c0 = time.perf_counter(), time.process_time()
            cost, used = search(seed)
            seconds[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
            runs[name].append(cost)
            evaluations[name].append(used)
        wins += runs["firefly"][-1] <= runs["scipy_de"][-1]
    n = len(runs["firefly"])
    out: dict = {}
    for name, costs in runs.items():
        median = statistics.median(costs)
        out[f"{tag}_{name}_median_cost_{n}_seeds"] = round(median, 7)
        out[f"{tag}_{name}_p90_cost_{n}_seeds"] = round(_p90(costs), 7)
        out[f"{tag}_{name}_p90_over_median_percent"] = round(100 * (_p90(costs) / median - 1), 3)
        out[f"{tag}_{name}_worst_over_median_percent"] = round(100 * (max(costs) / median - 1),
                                                               3)
        out[f"{tag}_{name}_search_median_s"] = round(statistics.median(seconds[name]), 4)
        out[f"{tag}_{name}_search_cpu_median_s"] = round(statistics.median(cpu[name]), 4)
        out[f"{tag}_{name}_evaluations_max"] = int(max(evaluations[name]))
    de_median = statistics.median(runs["scipy_de"])
    out[f"{tag}_firefly_median_over_scipy_de"] = round(
        statistics.median(runs["firefly"]) / de_median, 6)
    out[f"{tag}_firefly_p90_over_scipy_de_p90"] = round(
        _p90(runs["firefly"]) / _p90(runs["scipy_de"]), 6)
    out[f"{tag}_firefly_no_worse_than_scipy_de_seeds_of_{n}"] = int(wins)
    return out


def _reliability(tag: str, problem: engine.Problem) -> dict:
    """`host tune`'s search (``Settings()``) against scipy DE at the same evaluation budget,
    and the paper's single run, over SEEDS_40 (`_compare`) on the paper's objective."""
    bounds = engine.default_bounds(problem)
    budget = firefly.Settings().evaluations

    def de(seed):
        return _de_best(problem, bounds, seed, budget), budget

    def ours(settings):
        def search(seed):
            r = engine.tune_firefly(problem, settings=settings, seed=seed)
            return r.cost, r.evaluations
        return search

    return _compare(tag, {"firefly": ours(firefly.Settings()),
                          "firefly_table1": ours(firefly.Settings.table1()), "scipy_de": de},
                    SEEDS_40)


def ride_reliability(tag: str, plant: Plant, seeds=SEEDS_40) -> dict:
    """`host tune MODEL.json`'s search (`ride_problem`, `engine.search`: the ride objective,
    its starts, bounds widened as it widens them, every search's evaluations counted) against
    scipy DE on the same cost over the default bounds with at most as many evaluations, over
    ``seeds`` (`_compare`, keys ``<tag>_ride_...``), warm."""
    problem = ride_problem(plant)
    bounds = engine.default_bounds(problem)
    budget = engine.search_settings(problem).evaluations
    engine.search(problem, seed=0)  # warm: compiled kernels, the first call apart
    per_generation = 17 * 3

    def ours(seed):
        found = engine.search(problem, seed=seed)
        return found.result.cost, found.evaluations

    def de(seed):
        return _de_best(problem, bounds, seed, budget), budget // per_generation * per_generation

    return _compare(f"{tag}_ride", {"firefly": ours, "scipy_de": de}, seeds)


def _timing(problem: engine.Problem) -> dict:
    """`host tune`'s search and the paper's single run, warm, alternately (median of
    WARM_RUNS each; wall and CPU time, the machine being shared)."""
    default, table1 = firefly.Settings(), firefly.Settings.table1()
    t0 = time.perf_counter()
    engine.tune_firefly(problem, settings=table1, seed=0)
    first_s = time.perf_counter() - t0
    wall: dict[str, list[float]] = {"default": [], "table1": []}
    cpu: dict[str, list[float]] = {"default": [], "table1": []}
    found = {}
    for _ in range(WARM_RUNS):
        for name, settings in (("default", default), ("table1", table1)):
            t0, c0 = time.perf_counter(), time.process_time()
            found[name] = engine.tune_firefly(problem, settings=settings, seed=0)
            wall[name].append(time.perf_counter() - t0)
            cpu[name].append(time.process_time() - c0)
    ride = ride_problem()
    engine.search(ride, seed=0)  # the ride's kernels warm too
    for seed in range(WARM_RUNS):
        t0, c0 = time.perf_counter(), time.process_time()
        found["ride"] = engine.search(ride, seed=seed)
        wall.setdefault("ride", []).append(time.perf_counter() - t0)
        cpu.setdefault("ride", []).append(time.process_time() - c0)
    warm_s = statistics.median(wall["table1"])
    per_eval_s = warm_s / table1.evaluations
    default_s = statistics.median(wall["default"])

    rng = np.random.default_rng(1)
    sample = engine.default_bounds(problem).to_gains(rng.random((4, 3)))
    plain_runs = [_plain_python_s(problem, engine.quantise(sample)) for _ in range(PLAIN_RUNS)]
    plain_s = statistics.median(plain_runs)
    _python_control_itae(problem, sample[0])  # imports control: not part of a candidate
    t0 = time.perf_counter()
    for row in sample:
        _python_control_itae(problem, row)
    control_s = (time.perf_counter() - t0) / len(sample)
    best = found["table1"]
    return {
        "search_default_warm_median_s": round(default_s, 3),
        "search_default_warm_runs_s": [round(r, 3) for r in wall["default"]],
        "search_default_cpu_median_s": round(statistics.median(cpu["default"]), 3),
        "search_default_evaluations_seed0": int(found["default"].evaluations),
        "search_default_max_evaluations": default.evaluations,
        "search_default_over_table1_time_x": round(default_s / warm_s, 2),
        "search_goal_s": 0.3,
        "search_ride_warm_median_s": round(statistics.median(wall["ride"]), 3),
        "search_ride_warm_runs_s": [round(r, 3) for r in wall["ride"]],
        "search_ride_cpu_median_s": round(statistics.median(cpu["ride"]), 3),
        "search_ride_evaluations_seed4": int(found["ride"].result.evaluations),
        "search_ride_widened_seed4": list(found["ride"].widened),
        "firefly_2550_evals_warm_median_s": round(warm_s, 3),
        "firefly_2550_evals_warm_runs_s": [round(r, 3) for r in wall["table1"]],
        "firefly_2550_evals_cpu_median_s": round(statistics.median(cpu["table1"]), 3),
        "firefly_first_call_s": round(first_s, 3),
        "numba_cache_hits": _cache_hits(),
        "firefly_per_eval_us": round(per_eval_s * 1e6, 1),
        "plain_python_loop_per_eval_ms": round(plain_s * 1e3, 2),
        "plain_python_loop_per_eval_runs_ms": [round(r * 1e3, 2) for r in plain_runs],
        "plain_python_2550_evals_extrapolated_s": round(plain_s * 2550, 2),
        "speedup_over_plain_python_x": round(plain_s / per_eval_s, 1),
        "python_control_per_eval_ms": round(control_s * 1e3, 2),
        "speedup_over_python_control_x": round(control_s / per_eval_s, 1),
        "firefly_best_cost_seed0": round(best.cost, 6),
        "firefly_last_improvement_generation_seed0": best.last_improvement,
    }


def _cache_hits() -> int:
    """Kernels loaded from numba's cache rather than compiled (0 without numba)."""
    from host import jit

    if not jit.COMPILED:
        return 0
    return int(sum(sum(k.stats.cache_hits.values()) for k in (kernels.lockstep,)))


def raw_units_last_improvement(seed: int = 0) -> int:
    """design.md's textbook run: Table 1 settings in raw gain units (alpha = 0.5 of the
    range, gamma = 0.5 per gain unit squared, no damping), bounds kp <= 20, ki <= 20, kd <= 1
    on the motor: the generation of its last improvement."""
    problem = _problem()
    lo, hi = np.array([0.0, 0.0, 0.0]), np.array([20.0, 20.0, 1.0])
    bounds = firefly.Bounds(lo, hi, np.zeros(3, bool))  # linear: no log scaling
    span2 = float(np.mean((hi - lo) ** 2))
    # gamma 0.5 in gain units is gamma * span^2 in the unit space (r_raw^2 = span^2 r_unit^2)
    settings = firefly.Settings.table1(gamma=0.5 * span2, alpha_final_fraction=1.0,
                                       reference=True)
    return firefly.minimise(lambda g: engine.evaluate(problem, g).cost, bounds, settings,
                            seed).last_improvement


def run() -> dict:
    out = _timing(_problem())
    out.update(_quality("motor", _problem()))
    out.update(_quality("paper_x100", _problem(PLANTS["paper_x100"])))
    out["raw_units_textbook_last_improvement_generation_seeds_0_4"] = [
        raw_units_last_improvement(s) for s in SEEDS]
    for tag, plant in PLANTS.items():
        out.update(_reliability(tag, _problem(plant)))
        out.update(ride_reliability(tag, plant))
    out["plants"] = {tag: {"num": [float(v) for v in p.num], "den": [float(v) for v in p.den],
                           "setpoint_rpm": p.setpoint_rpm, "delay_samples": p.delay_samples}
                     for tag, p in PLANTS.items()}
    out["all_plants_firefly_p90_within_1_percent_of_median"] = all(
        out[f"{tag}_firefly_p90_over_median_percent"] <= 1.0 for tag in PLANTS)
    out["all_plants_firefly_median_no_worse_than_scipy_de"] = all(
        out[f"{tag}_firefly_median_over_scipy_de"] <= 1.0 for tag in PLANTS)
    out["all_plants_ride_firefly_p90_within_1_percent_of_median"] = all(
        out[f"{tag}_ride_firefly_p90_over_median_percent"] <= 1.0 for tag in PLANTS)
    out["all_plants_ride_firefly_median_no_worse_than_scipy_de"] = all(
        out[f"{tag}_ride_firefly_median_over_scipy_de"] <= 1.0 for tag in PLANTS)
    out["all_plants_ride_search_cpu_median_within_goal"] = all(
        out[f"{tag}_ride_firefly_search_cpu_median_s"] <= out["search_goal_s"] for tag in PLANTS)
    out["scipy_de_budget_evaluations"] = firefly.Settings().evaluations
    out["cost_units"] = "engine.Problem's default objective (x constraint penalties)"
    missing = {"niapy_fa", "mealpy_ffa"} - set(_others())
    if missing:
        out["not_run"] = f"{', '.join(sorted(missing))}: not importable from {OPT_DIR}"
    return out


DOCS = pathlib.Path(__file__).resolve().parent.parent / "docs" / "tuning.md"
DOCS_BEGIN = "<!-- bench tune reliability: python -m bench.bench_tune docs -->"
DOCS_END = "<!-- end bench tune reliability -->"


def docs_table(tune: dict) -> str:
    """docs/tuning.md's reliability table from bench/results.json's ``tune`` section."""
    n = len(SEEDS_40)
    rows = ["| plant | firefly, median / 90th pct | p90 over median | scipy DE, median / 90th "
            "pct | firefly / DE median | seeds firefly <= DE | Table 1 single run, median / "
            "90th pct | evaluations | CPU s per search: firefly / DE |",
            "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for tag in PLANTS:
        def cost(name, tag=tag):
            return (f"{tune[f'{tag}_{name}_median_cost_{n}_seeds']:.7g} / "
                    f"{tune[f'{tag}_{name}_p90_cost_{n}_seeds']:.7g}")
        rows.append(
            f"| {tag} | {cost('firefly')} | {tune[f'{tag}_firefly_p90_over_median_percent']:.3f}"
            f" % | {cost('scipy_de')} | {tune[f'{tag}_firefly_median_over_scipy_de']:.5f} | "
            f"{tune[f'{tag}_firefly_no_worse_than_scipy_de_seeds_of_{n}']} / {n} | "
            f"{cost('firefly_table1')} | {tune[f'{tag}_firefly_evaluations_max']} | "
            f"{tune[f'{tag}_firefly_search_cpu_median_s']:.3f} / "
            f"{tune[f'{tag}_scipy_de_search_cpu_median_s']:.3f} |")
    ride_cpu, ride_wall = tune["search_ride_cpu_median_s"], tune["search_ride_warm_median_s"]
    itae_cpu, itae_wall = tune["search_default_cpu_median_s"], tune["search_default_warm_median_s"]
    rows += ["", f"`host tune`'s search (the ride on the motor, `ride_problem`, warm, median of "
             f"{WARM_RUNS} seeds): **{ride_cpu:.3f} s of CPU**, {ride_wall:.3f} s wall, "
             f"{tune['search_ride_evaluations_seed4']} evaluations; the benchmark's ITAE search "
             f"{itae_cpu:.3f} s of CPU, {itae_wall:.3f} s wall (goal {tune['search_goal_s']:g} "
             "s)."]
    return "\n".join(rows)


RIDE_BEGIN = "<!-- bench tune ride reliability: python -m bench.bench_tune docs -->"
RIDE_END = "<!-- end bench tune ride reliability -->"


def ride_docs_table(tune: dict) -> str:
    """docs/tuning.md's table of the ride's reliability (`ride_reliability`) from
    bench/results.json's ``tune`` section."""
    n = len(SEEDS_40)
    rows = ["| plant | firefly, median / 90th pct | p90 / worst over median | scipy DE, median / "
            "90th pct | firefly / DE median | seeds firefly <= DE | evaluations: firefly / DE "
            "| CPU s per search: firefly / DE |",
            "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for tag in PLANTS:
        def key(name, what, tag=tag):
            return tune[f"{tag}_ride_{name}_{what}"]

        def cost(name):
            return (f"{key(name, f'median_cost_{n}_seeds'):.7g} / "
                    f"{key(name, f'p90_cost_{n}_seeds'):.7g}")
        rows.append(
            f"| {tag} | {cost('firefly')} | {key('firefly', 'p90_over_median_percent'):.3f} % "
            f"/ {key('firefly', 'worst_over_median_percent'):.3f} % | {cost('scipy_de')} | "
            f"{tune[f'{tag}_ride_firefly_median_over_scipy_de']:.5f} | "
            f"{tune[f'{tag}_ride_firefly_no_worse_than_scipy_de_seeds_of_{n}']} / {n} | "
            f"{key('firefly', 'evaluations_max')} / {key('scipy_de', 'evaluations_max')} | "
            f"{key('firefly', 'search_cpu_median_s'):.3f} / "
            f"{key('scipy_de', 'search_cpu_median_s'):.3f} |")
    return "\n".join(rows)


TABLES = ((DOCS_BEGIN, DOCS_END, docs_table), (RIDE_BEGIN, RIDE_END, ride_docs_table))


def write_docs(results_path: pathlib.Path) -> None:
    """Replace docs/tuning.md's tables (`TABLES`) with those of ``results_path``."""
    tune = json.loads(results_path.read_text())["tune"]
    text = DOCS.read_text()
    for begin, end, table in TABLES:
        head, rest = text.split(begin, 1)
        _, tail = rest.split(end, 1)
        text = f"{head}{begin}\n{table(tune)}\n{end}{tail}"
    DOCS.write_text(text)


if __name__ == "__main__":
    if sys.argv[1:] == ["ride"]:  # the ride's reliability where its settings are chosen
        for tag, plant in TUNING_PLANTS.items():
            print(json.dumps(ride_reliability(tag, plant, TUNING_SEEDS)), flush=True)
        raise SystemExit(0)
    if sys.argv[1:] != ["docs"]:
        raise SystemExit("usage: python -m bench.bench_tune docs|ride  (docs: docs/tuning.md's "
                         "tables from bench/results.json; ride: the ride's reliability on "
                         "TUNING_PLANTS and TUNING_SEEDS; `python -m bench tune` runs the "
                         "benchmark)")
    write_docs(pathlib.Path(__file__).resolve().parent / "results.json")
