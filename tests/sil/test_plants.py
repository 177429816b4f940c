"""hil_sim.plants: the common interface, and the paper plant's exact ZOH and scaling."""

import math

import control
import numpy as np
import pytest

from hil_sim.plants import (
    PAPER_DEN,
    PAPER_NUM,
    PAPER_U_FS,
    PAPER_Y_FS_RPM,
    make_plant,
    paper_gains_to_duty,
    parse_options,
)


@pytest.mark.parametrize("name", ["bench", "road", "paper"])
def test_every_plant_speaks_the_same_interface(name):
    p = make_plant(name, seed=5)
    edges = []
    for _ in range(200):
        edges += p.advance(0.9, 5000)
    assert p.t_us == 1_000_000 and p.rpm > 10
    assert edges and all(isinstance(t, int) and 0 < t <= p.t_us for t, _ in edges)
    assert edges[-1][1] == p.hall_state
    assert p.pole_pairs == 23 and p.halls is not None


def test_options_reach_their_part_and_bad_ones_are_refused():
    road = make_plant("road", grade_percent=5.0, mass_kg=80.0, i_max_a=15.0, jitter_us=2.0)
    assert road.load.grade_percent == 5.0 and road.params.i_max_a == 15.0
    assert road.halls.jitter_us == 2.0
    with pytest.raises(ValueError, match="no plant"):
        make_plant("moon")
    with pytest.raises(ValueError, match="grade_percent"):
        make_plant("bench", grade_percent=3.0)
    with pytest.raises(ValueError, match="r_ohm"):
        make_plant("paper", r_ohm=0.1)


def test_parameters_from_text_are_typed_checked_and_change_the_physics():
    opts = parse_options("road", ["v_bus_v=18", "synchronous=false", "pole_pairs=20",
                                  "grade_percent=-2.5"])
    assert opts == {"v_bus_v": 18.0, "synchronous": False, "pole_pairs": 20,
                    "grade_percent": -2.5}
    assert parse_options("paper", ["pole_pairs=4"]) == {"pole_pairs": 4}
    # the hall stamps' jitter (a std, us) is set like the physics, on every plant
    assert parse_options("paper", ["jitter_us=20"]) == {"jitter_us": 20.0}
    assert make_plant("bench", **parse_options("bench", ["jitter_us=20"])).halls.jitter_us == 20
    for name, text, words in (("bench", "grade_percent=1", "no parameter 'grade_percent'"),
                              ("bench", "r_ohm", "not NAME=VALUE"),
                              ("bench", "r_ohm=low", "takes a number"),
                              ("bench", "pole_pairs=2.5", "whole number"),
                              ("bench", "synchronous=yes", "true or false")):
        with pytest.raises(ValueError, match=words):
            parse_options(name, [text])
    for name, bad, words in (("bench", {"r_ohm": -0.1}, "r_ohm must be > 0"),
                             ("bench", {"l_h": float("nan")}, "l_h must be a finite"),
                             ("bench", {"dead_band_duty": 1.0}, "dead_band_duty"),
                             ("bench", {"pole_pairs": 0}, "pole_pairs"),
                             ("road", {"mass_kg": 0.0}, "mass_kg must be > 0"),
                             ("road", {"crr": -0.01}, "crr must be >= 0"),
                             ("paper", {"pole_pairs": 0}, "pole_pairs")):
        with pytest.raises(ValueError, match=words):
            make_plant(name, **bad)

    def top_rpm(**options):  # full duty for 3 s, the wheel lifted: ~Kv x V less friction
        motor = make_plant("bench", **options)
        for _ in range(600):
            motor.advance(1.0, 5000)
        return motor.rpm

    full, half = top_rpm(), top_rpm(**parse_options("bench", ["v_bus_v=18"]))
    assert half == pytest.approx(full / 2, rel=0.05)


def test_seed_fixes_the_initial_angle_and_the_faults():
    a = make_plant("bench", seed=7, glitch_hz=50.0)
    b = make_plant("bench", seed=7, glitch_hz=50.0)
    assert a.theta_e_rad == b.theta_e_rad
    assert [a.advance(0.6, 5000) for _ in range(100)] == [b.advance(0.6, 5000) for _ in range(100)]


def test_paper_plant_is_the_exact_zoh_discretisation():
    dt_s = 0.005
    g = control.tf(PAPER_NUM, PAPER_DEN)
    gd = control.sample_system(g, dt_s, method="zoh")
    rng = np.random.default_rng(0)
    duty = np.repeat(rng.uniform(0, 1, 40), 10)
    _, y_ref = control.forced_response(gd, U=duty * PAPER_U_FS)
    p = make_plant("paper", theta_e0_rad=0.0)
    rpm = []
    for d in duty:
        rpm.append(p.rpm)  # the output at the start of the period, as forced_response gives
        p.advance(float(d), 5000)
    np.testing.assert_allclose(rpm, y_ref * PAPER_Y_FS_RPM, rtol=1e-9, atol=1e-9)


def test_paper_scaling_full_duty_is_400_rpm_and_keeps_its_dynamics():
    settled = make_plant("paper")
    for _ in range(600):  # 60 s
        settled.advance(1.0, 100_000)
    assert settled.rpm == pytest.approx(400.0, rel=1e-3)
    p = make_plant("paper")
    t, rpm = [], []
    for k in range(2000):  # 2 s at 1 kHz
        p.advance(1.0, 1000)
        t.append((k + 1) * 1e-3)
        rpm.append(p.rpm)
    rpm = np.array(rpm)
    # the reference on a fine grid: 0.563 s (step_info's 0.556 s comes from its coarse grid)
    t_ref = np.linspace(0.0, 2.0, 20_001)
    _, y_ref = control.step_response(control.tf(PAPER_NUM, PAPER_DEN), t_ref)
    y_ref *= PAPER_U_FS * PAPER_Y_FS_RPM

    def rise_s(tt, yy):
        return tt[np.argmax(yy >= 0.9 * 400)] - tt[np.argmax(yy >= 0.1 * 400)]

    assert rise_s(t, rpm) == pytest.approx(rise_s(t_ref, y_ref), abs=0.002)
    assert rpm.max() == pytest.approx(y_ref.max(), rel=1e-3)  # the model's 43 % overshoot


def test_paper_hall_edges_follow_its_integrated_speed():
    p = make_plant("paper", theta_e0_rad=0.0)
    n = sum(len(p.advance(0.5, 5000)) for _ in range(2000))
    assert abs(n - 6 * p.pole_pairs * p.theta_rad / (2 * math.pi)) <= 1


def test_paper_gains_map_to_duty_per_rpm():
    kp, ki, kd = paper_gains_to_duty(8.61, 9.95, 1.79)
    scale = 400.0 / (PAPER_NUM[-1] / PAPER_DEN[-1])  # U_FS * Y_FS
    assert (kp, ki, kd) == pytest.approx((8.61 / scale, 9.95 / scale, 1.79 / scale))
