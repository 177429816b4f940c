"""Firefly: reproducible, normalised, and better than Ziegler–Nichols on the board's loop."""

import numpy as np
import pytest

from bench import bench_tune
from firmware.fixedpoint import DUTY_ONE, RPM_MAX_Q4
from host.tuning import discrete, engine, firefly, loopconfig

MOTOR = ([400.0], np.polymul([0.5, 1.0], [0.05, 1.0]))


def _problem(horizon_s=3.0):
    config = loopconfig.LoopConfig()
    plant = discrete.discretise(*MOTOR, config.rate_hz)
    return engine.Problem(plant, config, setpoint_rpm=200.0, horizon_s=horizon_s)


def test_bounds_map_both_ways_and_log_scale_spans_decades():
    b = firefly.Bounds.from_ranges([1e-4, 0.0, 1e-3], [1e-1, 5.0, 5e-3])
    assert list(b.log) == [True, False, False]
    g = np.array([[1e-3, 2.5, 2e-3]])
    assert np.allclose(b.to_gains(b.to_unit(g)), g)
    assert b.to_unit(g)[0, 0] == pytest.approx(1 / 3)
    with pytest.raises(ValueError):
        firefly.Bounds.from_ranges([1.0], [0.5])


def test_sphere_is_found_and_runs_are_reproducible():
    b = firefly.Bounds.from_ranges([0, 0, 0], [1, 1, 1])
    settings = firefly.Settings.table1(n_fireflies=20, generations=30)
    calls = []

    def sphere(g):
        calls.append(len(g))
        return np.sum((g - 0.3) ** 2, axis=1)

    r1 = firefly.minimise(sphere, b, settings, seed=4)
    r2 = firefly.minimise(sphere, b, settings, seed=4)
    r3 = firefly.minimise(sphere, b, settings, seed=5)
    assert np.array_equal(r1.gains, r2.gains) and r1.cost == r2.cost
    assert not np.array_equal(r1.gains, r3.gains)
    assert r1.cost < 5e-3  # random search with 620 samples gets ~5e-3
    assert calls[:31] == [20] * 31 and r1.evaluations == 20 * 31
    assert np.all(np.diff(r1.best_cost_per_generation) <= 0)


def test_progress_is_reported_every_generation():
    b = firefly.Bounds.from_ranges([0, 0], [1, 1])
    seen = []
    firefly.minimise(lambda g: g[:, 0], b, firefly.Settings.table1(n_fireflies=5, generations=4),
                     progress=lambda done, total: seen.append((done, total)))
    assert seen == [(k, 5) for k in range(1, 6)]
    seen.clear()
    settings = firefly.Settings(n_fireflies=5, generations=4, polish_steps=30, polish_points=4)
    firefly.minimise(lambda g: g[:, 0] + g[:, 1], b, settings,
                     progress=lambda done, total: seen.append((done, total)))
    assert seen == [(k, 35) for k in range(1, 36)]  # every step, converged or not
    assert settings.progress_steps == 35


def test_starts_run_side_by_side_and_each_is_a_single_run():
    """Each swarm its own stream, one call of the cost per generation for all of them: the
    first swarm is exactly the single run of the same swarm settings and seed, the others
    differ; the polish then only improves on them, within its budget."""
    problem = _problem()
    calls = []

    def cost(g):
        calls.append(len(g))
        return engine.evaluate(problem, g).cost

    bounds = engine.default_bounds(problem)
    default = firefly.Settings()
    single = firefly.minimise(cost, bounds, firefly.Settings(starts=1, polish_steps=0), seed=7)
    calls.clear()
    three = firefly.minimise(cost, bounds, firefly.Settings(polish_steps=0), seed=7)
    n = default.n_fireflies
    assert calls == [3 * n] * (default.generations + 1)
    assert three.evaluations == 3 * n * (default.generations + 1)
    assert three.swarm_costs[0] == single.cost
    assert len(set(three.swarm_costs)) == 3
    assert three.cost == min(three.swarm_costs)
    calls.clear()
    polished = firefly.minimise(cost, bounds, default, seed=7)
    assert calls[default.generations + 1:] == [default.polish_points] * default.polish_steps
    assert np.array_equal(polished.swarm_costs, three.swarm_costs)
    assert polished.cost <= three.cost
    assert polished.evaluations == sum(calls) == default.evaluations
    assert engine.evaluate(problem, polished.gains[None, :]).cost[0] == polished.cost


def test_table1_is_the_papers_single_run():
    t1 = firefly.Settings.table1()
    assert (t1.n_fireflies, t1.generations, t1.alpha, t1.beta0, t1.gamma) == (50, 50, 0.5,
                                                                              0.5, 0.5)
    assert t1.swarms == 1 and t1.polish_budget == 0 and t1.evaluations == 2550
    with pytest.raises(ValueError):
        firefly.Settings(polish_method="simplex")


@pytest.mark.parametrize("method, floor", [("de", 1e-2), ("cmaes", 5e-3)])
def test_the_polish_converges_where_the_swarm_stops(method, floor):
    """On a narrow curved valley the swarms alone stop short; either polish takes them at
    least ten times lower, CMA-ES (which learns the valley's direction) further."""
    b = firefly.Bounds.from_ranges([0, 0, 0], [1, 1, 1])

    def valley(g):
        return (g[:, 0] - 0.3) ** 2 + 1e4 * (g[:, 1] - g[:, 0] ** 2) ** 2 + np.abs(g[:, 2] - 0.7)

    settings = firefly.Settings(polish_method=method)
    swarm = firefly.minimise(valley, b, firefly.Settings(polish_steps=0), seed=3)
    polished = firefly.minimise(valley, b, settings, seed=3)
    assert polished.cost < 0.1 * swarm.cost
    assert polished.cost < floor


def test_the_de_polish_is_best_1_bin_with_greedy_selection():
    """One step by hand: best + F (x_r1 - x_r2) with r1 != r2 != i, binomial crossover, a
    coordinate outside the box redrawn, and a trial kept only where it is not dearer."""
    settings = firefly.Settings(polish_steps=1, polish_points=6, polish_f=(0.7, 0.7),
                                polish_cr=0.5)
    rng = np.random.default_rng(5)
    x, c = rng.random((8, 3)), rng.random(8)
    b = firefly.Bounds.from_ranges([0, 0, 0], [1, 1, 1])
    seen = []

    def cost(g):
        seen.append(g.copy())
        return np.sum(g, axis=1)

    best_x, best_c, used = firefly._polish_de(cost, b, x[None], c[None], settings,
                                              np.zeros((1, 3)), np.random.default_rng(11), None)
    r = np.random.default_rng(11)
    pop = x[np.argsort(c, kind="stable")[:6]]
    f = 0.7 + 0.0 * r.random()
    keys = r.random((6, 6))
    np.fill_diagonal(keys, 2.0)
    pick = np.argsort(keys, axis=1)[:, :2]
    assert np.all(pick[:, 0] != pick[:, 1]) and np.all(pick != np.arange(6)[:, None])
    mutant = pop[np.argmin(np.sort(c)[:6])] + f * (pop[pick[:, 0]] - pop[pick[:, 1]])
    cross = r.random((6, 3)) < 0.5
    cross[np.arange(6), r.integers(0, 3, 6)] = True
    trial = np.where(cross, mutant, pop)
    trial = np.where((trial < 0) | (trial > 1), r.random((6, 3)), trial)
    assert used == 6 and np.array_equal(seen[0], trial)
    kept = np.where((np.sum(trial, axis=1) <= np.sort(c)[:6])[:, None], trial, pop)
    kept_c = np.minimum(np.sum(trial, axis=1), np.sort(c)[:6])
    assert best_c == kept_c.min() and np.array_equal(best_x, kept[np.argmin(kept_c)])


def _attract(x, i, j, beta0, gamma):
    return x[i] + beta0 * np.exp(-gamma * np.sum((x[i] - x[j]) ** 2)) * (x[j] - x[i])


def test_moves_are_the_documented_update():
    rng = np.random.default_rng(2)
    x0 = rng.random((6, 2))
    costs = np.array([0.0, 0.0, 1.0, 2.0, 2.0, 3.0])  # sorted, with ties
    eps = 2.0 * rng.random((6, 2)) - 1.0
    want = x0.copy()
    for j in range(6):  # sequential: towards where j is now
        for i in range(6):
            if costs[i] > costs[j]:
                want[i] = _attract(want, i, j, 0.5, 0.5)
    want[2:] += 0.1 * eps[2:]  # one random step for each that moved
    want[0] += 0.1 / 20 * eps[0]  # the brightest's small walk; its tie (1) stays put
    got = x0.copy()
    firefly._move(got, costs, 0.1, 0.5, 0.5, eps)
    assert np.allclose(got, np.clip(want, 0.0, 1.0), rtol=0, atol=1e-15)

    jitter = rng.random((6, 6, 2)) - 0.5  # fa_ndim.m: start positions, a kick per move
    want = x0.copy()
    for j in range(6):
        for i in range(6):
            if costs[i] > costs[j]:
                beta = 0.5 * np.exp(-0.5 * np.sum((want[i] - x0[j]) ** 2))
                want[i] += beta * (x0[j] - want[i]) + 0.1 * jitter[j, i]
    got = x0.copy()
    firefly._move_reference(got, costs, 0.1, 0.5, 0.5, jitter)
    assert np.allclose(got, np.clip(want, 0.0, 1.0), rtol=0, atol=1e-15)


def test_sequential_moves_beat_fa_ndims_on_the_board_loop():
    problem = _problem()
    fa_ndim = firefly.Settings.table1(reference=True, alpha_final_fraction=0.1)
    ours = [engine.tune_firefly(problem, settings=firefly.Settings.table1(), seed=s).cost
            for s in range(3)]
    theirs = [engine.tune_firefly(problem, settings=fa_ndim, seed=s).cost for s in range(3)]
    assert np.median(ours) < np.median(theirs)


@pytest.mark.parametrize("name", ["reson2", "p3z1", "nmp2"])
def test_the_default_search_is_reliable_and_no_worse_than_scipy_de_on_seeds_not_chosen(name):
    """On plants the settings were chosen on (`bench.bench_tune.TUNING_PLANTS`; the benchmark
    reports the others), over ten consecutive seeds fixed before the test first ran (2000-2009:
    neither the benchmark's 0-39 nor the 1000-1039 the settings were chosen on): the default
    search's 90th percentile of best cost within 1 % of its median, and that median no worse
    than scipy DE's given the same evaluations.  The paper's single run fails the first on
    reson2 and p3z1, the search of before (three Table 1 swarms and CMA-ES, 9 650 evaluations)
    the second on p3z1 and nmp2 (see docs/tuning.md)."""
    problem = bench_tune._problem(bench_tune.TUNING_PLANTS[name])
    bounds = engine.default_bounds(problem)
    budget = firefly.Settings().evaluations
    seeds = range(2000, 2010)
    costs = np.array([engine.tune_firefly(problem, bounds, seed=s).cost for s in seeds])
    de = np.array([bench_tune._de_best(problem, bounds, s, budget) for s in seeds])
    assert np.percentile(costs, 90) <= 1.01 * np.median(costs), costs
    assert np.median(costs) <= np.median(de), (costs, de)


def test_firefly_beats_ziegler_nichols_on_the_fixed_point_loop():
    problem = _problem()
    best = engine.tune_firefly(problem, seed=0)  # the paper's Table 1 settings
    ff = engine.evaluate(problem, best.gains[None, :])
    for rule in ("pid", "pid-some-overshoot", "pid-no-overshoot"):
        _, z = engine.ziegler_nichols(problem, rule)
        ref = engine.evaluate(problem, [[z.kp, z.ki, z.kd]])
        assert ff.cost[0] < ref.cost[0], rule
        if ref.cost[0] == ref.metrics.itae[0]:  # ZN met every constraint: compare raw ITAE
            assert ff.metrics.itae[0] < ref.metrics.itae[0], rule
    assert ff.metrics.overshoot_percent[0] <= problem.constraints.max_overshoot_percent
    assert ff.margins.phase_margin_deg[0] >= problem.constraints.min_phase_margin_deg


def test_penalties_raise_the_cost_of_violating_gains():
    problem = _problem()
    ult, _ = engine.ziegler_nichols(problem)
    ev = engine.evaluate(problem, [[0.9 * ult.ku, 1.0, 0.0], [0.01, 0.05, 0.0]])
    assert ev.margins.gain_margin_db[0] < problem.constraints.min_gain_margin_db
    assert ev.cost[0] > ev.metrics.itae[0] * 1.5
    assert ev.cost[1] == pytest.approx(ev.metrics.itae[1])


def _independent_step(num, den, q23, setpoint_rpm: float, horizon_s: float = 10.0):
    """A step from rest scored without the tuner's loop: `firmware.pid.Pid` and the failsafe's
    output stage (as `App` builds them) around python-control's ZOH sampling of num/den, the
    speed measured as the board does (rpm_q4, round half to even) and used one period later.
    Returns the ITAE of e/r on the measured speed (s^2) and the overshoot (%)."""
    import control

    config = loopconfig.LoopConfig()
    plant = control.c2d(control.ss(control.tf(num, den)), config.dt_s, "zoh")
    a, b, c = np.asarray(plant.A), np.asarray(plant.B)[:, 0], np.asarray(plant.C)[0]
    pid, fs = config.firmware_pid(), config.firmware_output()
    pid.set_gains(*(int(g) for g in q23))
    pid.reset(0, config.out_min_q27)
    x, used_q4, duty = np.zeros(len(a)), 0, 0
    sp_q4 = int(round(setpoint_rpm * 16))
    itae, peak = 0.0, 0.0
    for k in range(int(round(horizon_s * config.rate_hz))):
        taken_q4 = round(min(max(float(c @ x) * 16, -RPM_MAX_Q4), RPM_MAX_Q4))
        duty = fs.output(pid.step(sp_q4, used_q4), 0)
        used_q4 = taken_q4  # one period of measurement delay
        y = taken_q4 / 16 / setpoint_rpm
        itae += k * config.dt_s * abs(1 - y) * config.dt_s
        peak = max(peak, y)
        x = a @ x + b * (duty / DUTY_ONE)
    return itae, max(0.0, peak - 1) * 100


def test_the_chosen_gains_are_as_good_as_scipy_des_on_a_loop_that_is_not_the_tuners():
    """On a tuning plant (nmp2) over five seeds, the default search's gains and scipy DE's at
    the same budget, scored by `_independent_step`: ours meet the overshoot limit, and their
    median ITAE is no worse than DE's (the margins of the same gains are checked against
    python-control in tests/tuning/test_closedloop.py)."""
    plant = bench_tune.TUNING_PLANTS["nmp2"]
    problem = bench_tune._problem(plant)
    bounds = engine.default_bounds(problem)
    ours, theirs = [], []
    for seed in range(3000, 3005):
        found = engine.tune_firefly(problem, bounds, seed=seed)
        _, de_gains = bench_tune.de_search(problem, bounds, seed, firefly.Settings().evaluations)
        for gains, out in ((found.gains, ours), (de_gains, theirs)):
            out.append(_independent_step(plant.num, plant.den, engine.quantise(gains[None])[0],
                                         plant.setpoint_rpm))
    assert all(o <= problem.constraints.max_overshoot_percent for _, o in ours), ours
    assert np.median([i for i, _ in ours]) <= np.median([i for i, _ in theirs]), (ours, theirs)


def test_islands_search_their_own_boxes_and_never_mix():
    """Two islands (swarms 0, 2 and 1, 3), the second's floor 0.6 on the last coordinate: every
    point it evaluates keeps that coordinate at 0.6 or above, the first's roams [0, 1], and
    each island's DE draws only on its own members, so the second never reaches the optimum
    below its floor while the search as a whole does."""
    b = firefly.Bounds.from_ranges([0, 0], [1, 1])
    settings = firefly.Settings(starts=4, n_fireflies=6, generations=3, polish_islands=2,
                                polish_points=24, polish_steps=20)
    seen = []

    def cost(g):
        seen.append(g.copy())
        return np.sum((g - 0.2) ** 2, axis=1)

    found = firefly.minimise(cost, b, settings, seed=3, floors=[[0.0, 0.0], [0.0, 0.6]])
    swarms = [g.reshape(4, 6, 2) for g in seen[:settings.generations + 1]]
    assert all(np.all(s[1::2, :, 1] >= 0.6) for s in swarms)
    assert any(np.any(s[0::2, :, 1] < 0.6) for s in swarms)
    de = [g.reshape(2, 12, 2) for g in seen[settings.generations + 1:]]
    assert len(de) == settings.polish_steps and all(np.all(d[1, :, 1] >= 0.6) for d in de)
    assert found.cost < 1e-3 and found.evaluations == 4 * 6 * 4 + 20 * 24
    with pytest.raises(ValueError):
        firefly.minimise(cost, b, settings, floors=[[0.0, 1.0], [0.0, 0.0]])
    with pytest.raises(ValueError):
        firefly.Settings(starts=2, polish_islands=3)
