"""`host tune`'s default (ride) search: it starts from the textbook sets and finds the ride's
best basin from every seed, on a plant the benchmark does not report."""

import dataclasses
import json
import math

import numpy as np
import pytest

from bench import bench_tune
from host.tuning import choice, engine, firefly


def test_every_swarm_starts_from_the_given_sets_and_the_rest_is_random():
    bounds = firefly.Bounds.from_ranges([0.0, 0.0], [1.0, 1.0])
    first = []

    def cost(g):
        if not first:
            first.append(g.copy())
        return np.sum((g - 0.3) ** 2, axis=1)

    given = np.array([[0.1, 0.2], [0.7, 0.9]])
    settings = firefly.Settings(starts=3, n_fireflies=5, generations=2, polish_steps=0)
    firefly.minimise(cost, bounds, settings, seed=4, given=given)
    swarms = first[0].reshape(3, 5, 2)
    for swarm in swarms:
        np.testing.assert_allclose(swarm[:2], given)
    plain = []
    firefly.minimise(lambda g: plain.append(g.copy()) or cost(g), bounds, settings, seed=4)
    # the random fireflies are those of the same seed without starts
    np.testing.assert_array_equal(swarms[:, 2:], plain[0].reshape(3, 5, 2)[:, 2:])


def test_the_ride_starts_are_the_qualifying_textbook_sets_and_zn():
    problem = bench_tune.ride_problem(bench_tune.TUNING_PLANTS["dead2"])
    starts = engine.ride_starts(problem)
    assert len(problem.ride.starts) >= 1 and len(starts) == len(problem.ride.starts) + 1
    _, z = engine.ziegler_nichols(problem)
    np.testing.assert_allclose(starts[-1], [z.kp, z.ki, z.kd])
    model = bench_tune.ride_model(bench_tune.TUNING_PLANTS["dead2"])
    rules = {k: engine.evaluate(problem, [g], full=True)
             for k, g in choice.baseline_gains(problem, model).items()}
    qualifying = [tuple(rules[k].gains[0]) for k in choice.BASELINES if rules[k].feasible[0]]
    np.testing.assert_allclose(np.array(problem.ride.starts), np.array(qualifying))


def _without_noise_limit(problem: engine.Problem) -> engine.Problem:
    return dataclasses.replace(problem, limits=dataclasses.replace(problem.limits,
                                                                   max_duty_noise=math.inf))


def test_the_ride_search_lands_in_the_best_basin_from_every_seed():
    """dead2 (a settings plant, not reported by the benchmark): the ride's cost has a PI
    plateau near 0.295 and a narrow PID valley near 0.225 behind the Ms limit; three random
    swarms of 17 without starts ended on the plateau from seeds 0, 1 and 5 of these, six
    swarms with the starts and one DE population from seed 1009 (0.294), which the DE's PID
    island (`engine.island_floors`) now keeps from the plateau.

    The duty noise limit lifted: the valley's floor has a duty noise of 0.057, above the
    default limit, which leaves of it a needle between the Ms limit and the noise limit
    (0.267) that these seeds reach from 3 of 7 (0.267-0.271), the others ending at 0.282 (a
    PID at lower kp) or on the plateau (docs/tuning.md, "The duty's noise: a hard limit");
    this is the search's test on the basins the Ms limit walls apart."""
    problem = _without_noise_limit(bench_tune.ride_problem(bench_tune.TUNING_PLANTS["dead2"]))
    found = [engine.search(problem, seed=s).result for s in [*range(6), 1009]]
    costs = np.array([r.cost for r in found])
    assert costs.max() <= 1.01 * costs.min(), costs
    assert all(r.gains[2] > 1e-4 for r in found), [r.gains for r in found]  # a PID, not a PI


def test_under_the_noise_limit_the_pid_island_keeps_off_the_pi_plateau():
    """dead2 under the default limits: beside the PI plateau (kd ~ 0, cost 0.294-0.296) the
    PID basins sit between the Ms and the noise limits (0.264-0.283); with the PID island's kd
    floor at 10**-3 Ku Pu (at most half kd's range) these seeds ended on the plateau
    (0.2954-0.2956); at 10**-2 Ku Pu (`engine.PID_KD_FLOOR`) they end in a PID basin."""
    problem = bench_tune.ride_problem(bench_tune.TUNING_PLANTS["dead2"])
    found = [engine.search(problem, seed=s).result for s in (1005, 1013, 1020)]
    assert all(r.cost < 0.285 and r.gains[2] > 1e-4 for r in found), [
        (r.cost, r.gains) for r in found]


def test_a_widened_ride_search_continues_from_its_best_instead_of_searching_again():
    """reson2 (a settings plant): the ride's optimum lies above kp's default upper bound (its
    Ku: the derivative's lead lets kp pass it); the search widens kp's bound and continues from
    its best (`engine.continued_settings`: a fifth of a search's evaluations), where it used to
    search the wider box again from scratch (twice the evaluations and the time), and ends
    within 0.5 % of such a second search.  The duty noise limit lifted: under it (0.05; the
    optimum's is 0.118) the ride's set keeps kp inside the bound and nothing is widened."""
    problem = _without_noise_limit(bench_tune.ride_problem(bench_tune.TUNING_PLANTS["reson2"]))
    settings = engine.search_settings(problem)
    for seed in (2000, 2001):
        found = engine.search(problem, seed=seed)
        assert found.widened == ("kp upper",)
        assert found.result.gains[0] > engine.default_bounds(problem).upper[0]
        assert found.evaluations <= 1.25 * settings.evaluations
        again = engine.tune_firefly(problem, found.bounds, settings, seed, None,
                                    engine.ride_starts(problem))
        assert found.result.cost <= 1.005 * again.cost, (found.result.cost, again.cost)


def test_the_bench_compares_the_ride_search_with_scipy_de_on_the_same_cost():
    """`bench_tune.ride_reliability`: `host tune`'s ride search and scipy DE on the same ride
    cost, DE with at most as many evaluations, both seed by seed."""
    plant = bench_tune.TUNING_PLANTS["dead2"]
    out = bench_tune.ride_reliability("dead2", plant, seeds=range(3000, 3002))
    problem = bench_tune.ride_problem(plant)
    de = [bench_tune._de_best(problem, engine.default_bounds(problem), s,
                              engine.search_settings(problem).evaluations) for s in (3000, 3001)]
    assert out["dead2_ride_scipy_de_median_cost_2_seeds"] == round(float(np.median(de)), 7)
    assert (out["dead2_ride_scipy_de_evaluations_max"]
            <= out["dead2_ride_firefly_evaluations_max"])
    assert out["dead2_ride_firefly_median_over_scipy_de"] == pytest.approx(
        out["dead2_ride_firefly_median_cost_2_seeds"]
        / out["dead2_ride_scipy_de_median_cost_2_seeds"], rel=1e-5)


def test_host_tune_json_is_the_same_for_a_seed_through_a_widened_search(monkeypatch, tmp_path,
                                                                         capsys):
    """`host tune MODEL --json` on reson2 (whose search widens kp's bound and continues, with
    the duty noise limit lifted: under the default nothing is widened): the same document for
    the same seed, and the widening recorded in it."""
    from host.cli import main
    from host.cli import tune as cmd_tune

    monkeypatch.setattr(cmd_tune, "load_model",
                        lambda path: bench_tune.ride_model(bench_tune.TUNING_PLANTS["reson2"]))
    docs = []
    for _ in range(2):
        assert main(["tune", str(tmp_path / "model.json"), "--seed", "7", "--json",
                     "--max-duty-noise", "1"]) == 0
        docs.append(capsys.readouterr().out)
    assert docs[0] == docs[1]
    assert "kp upper" in json.loads(docs[0])["objective"]["widened_bounds"]
