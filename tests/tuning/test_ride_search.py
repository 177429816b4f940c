"""`host tune`'s default (ride) search: it starts from the textbook sets and finds the ride's
best basin from every seed, on a plant the benchmark does not report."""

import dataclasses
import math

import numpy as np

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


def test_the_ride_search_lands_in_the_best_basin_from_every_seed():
    """dead2 (a settings plant, not reported by the benchmark): the ride's cost has a PI
    plateau near 0.295 and a narrow PID valley near 0.225 behind the Ms limit; three random
    swarms of 17 without starts ended on the plateau from seeds 0, 1 and 5 of these.

    The duty noise limit lifted: the valley's floor has a duty noise of 0.057, above the
    default limit, which leaves of it a needle between the Ms limit and the noise limit
    (0.267) that the search reaches from 1 seed of 6 (docs/tuning.md, "The duty's noise: a
    hard limit"); this is the search's test on the basins the Ms limit walls apart."""
    problem = bench_tune.ride_problem(bench_tune.TUNING_PLANTS["dead2"])
    problem = dataclasses.replace(problem, limits=dataclasses.replace(
        problem.limits, max_duty_noise=math.inf))
    found = [engine.search(problem, seed=s).result for s in range(6)]
    costs = np.array([r.cost for r in found])
    assert costs.max() <= 1.01 * costs.min(), costs
    assert all(r.gains[2] > 1e-4 for r in found), [r.gains for r in found]  # a PID, not a PI
