"""The schedule's decision rule on made-up comparisons, and the plant between two speeds."""

import numpy as np
import pytest

from host.tuning import discrete, operating
from host.tuning.schedule import Figures, Row, decide, evaluation_points, mean_plant

BASE = Figures(itae=0.05, hill_iae_rpm_s=1.0, ms=1.5, duty_noise=0.02, feasible=True)


def _row(rpm=100.0, model="100", **schedule) -> Row:
    fields = {**BASE.__dict__, **schedule}
    return Row(rpm, model, 5.0, BASE, Figures(**fields))


def test_better_by_the_margin_somewhere_and_worse_nowhere_pays():
    d = decide([_row(), _row(150.0, "100|200", hill_iae_rpm_s=0.8), _row(200.0, "200")])
    assert d.pays and "hill IAE 20 % lower at 150 rpm" in d.reason, d.reason


def test_a_gain_under_the_margin_is_not_enough():
    d = decide([_row(hill_iae_rpm_s=0.92), _row(200.0, "200")])
    assert not d.pays and "under the 10 %" in d.reason, d.reason


def test_worse_beyond_the_tolerance_anywhere_means_one_set():
    for worse in ({"itae": 0.06}, {"hill_iae_rpm_s": 1.2}):
        d = decide([_row(hill_iae_rpm_s=0.5), _row(200.0, "200", **worse)])
        assert not d.pays and "loses more than 5 %" in d.reason and "200 rpm" in d.reason, (
            worse, d.reason)
    # within the tolerance it still pays
    assert decide([_row(hill_iae_rpm_s=0.5), _row(200.0, "200", itae=0.052)]).pays


def test_the_duty_noise_is_reported_not_compared():
    # each point's ride optimum already traded its noise against the step and the hill
    assert decide([_row(hill_iae_rpm_s=0.5), _row(200.0, "200", duty_noise=0.04)]).pays
    assert not decide([_row(duty_noise=0.001), _row(200.0, "200")]).pays


def test_differences_within_the_speeds_resolution_are_ties():
    # a hill IAE of 0.05 against 0.02 rpm s is 150 % worse, but under 1/16 rpm for a second
    tiny = Figures(itae=0.05, hill_iae_rpm_s=0.02, ms=1.5, duty_noise=0.02, feasible=True)
    rows = [Row(100.0, "100", 5.0, tiny, Figures(**{**tiny.__dict__, "hill_iae_rpm_s": 0.05})),
            Row(200.0, "200", 10.0, BASE, Figures(**{**BASE.__dict__, "itae": 0.04}))]
    assert rows[0].change("hill_iae_rpm_s") == 0.0
    assert decide(rows).pays
    # the step's floor is (1/16 rpm) / r over the first second: 0.00625 s^2 for a 5 rpm step
    near = Row(100.0, "100", 5.0, BASE, Figures(**{**BASE.__dict__, "itae": 0.0562}))
    assert near.change("itae") == 0.0 and Row(100.0, "100", 50.0, BASE, near.schedule).change(
        "itae") == pytest.approx(0.124)


def test_hard_limits_decide_first():
    bad = _row(200.0, "200", feasible=False, hill_iae_rpm_s=0.1)
    d = decide([_row(hill_iae_rpm_s=0.5), bad])
    assert not d.pays and "schedule misses a hard limit at 200 rpm" in d.reason
    weak = Row(100.0, "100", 5.0, Figures(**{**BASE.__dict__, "feasible": False}), BASE)
    d = decide([weak, _row(200.0, "200", itae=0.5)])  # worse, but the single set is not safe
    assert d.pays and "single set misses a hard limit at 100 rpm" in d.reason
    d = decide([weak, bad])
    assert not d.pays and d.reason.startswith("neither")


def test_evaluation_points_are_the_speeds_and_their_midpoints():
    assert evaluation_points([100.0, 200.0, 300.0]) == [
        (100.0, 0, 0), (150.0, 0, 1), (200.0, 1, 1), (250.0, 1, 2), (300.0, 2, 2)]


def test_the_plant_between_two_speeds_is_the_mean_of_their_responses():
    p = discrete.with_input_delay(discrete.discretise([400.0], [0.5, 1.0], 200), 2)
    q = discrete.discretise([100.0, 200.0], [0.1, 0.7, 1.0], 200)
    m = mean_plant(p, q)
    assert operating.dc_gain(m) == pytest.approx(0.5 * (400.0 + 200.0))

    def step(plant, n=300):
        x, out = np.zeros(plant.order), []
        for _ in range(n):
            out.append(float(plant.c[0] @ x))
            x = plant.a @ x + plant.b[:, 0]
        return np.array(out)

    assert np.allclose(step(m), 0.5 * (step(p) + step(q)), rtol=1e-12, atol=1e-9)
    # its transfer function is the same plant
    z = np.exp(1j * 0.3)
    tf = np.polyval(m.num_z, z) / np.polyval(m.den_z, z)
    ss = (m.c @ np.linalg.solve(z * np.eye(m.order) - m.a, m.b))[0, 0]
    assert tf == pytest.approx(ss)
    with pytest.raises(ValueError):
        mean_plant(p, discrete.discretise([400.0], [0.5, 1.0], 100))
