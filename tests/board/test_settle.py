"""`host.board.settle.Steady` on synthetic telemetry at 200 Hz, speeds quantised to the
board's 1/16 rpm.

A speed inside its band is not yet steady: the paper plant's loop creeps towards its setpoint
with a time constant of ~9 s (its slow pole, nearly cancelled by a zero), inside a 2 rpm band
from the first second on.  The tolerance on the window's mean and on its drift sees the creep;
noise widens the tolerance instead of blocking it; an offset that never goes away (a loop
without integral action) never settles, and the status says by how much it missed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from host.board.settle import STEADY, Steady, duty_noise
from host.board.telemetry import Row

RATE_HZ = 200


def _rows(rpm_of_t, seconds: float):
    for k in range(round(seconds * RATE_HZ)):
        t = k / RATE_HZ
        rpm = round(rpm_of_t(t) * 16) / 16
        yield Row(t, k, 200.0, rpm, 0.5, 0.0, 0.0, 0.0, 0, 0)


def _steady_at(watch: Steady, rpm_of_t, seconds: float) -> float | None:
    for row in _rows(rpm_of_t, seconds):
        if watch(row) == STEADY:
            return row.t_s
    return None


def creep(t: float) -> float:
    return 200.0 + 1.0 * math.exp(-t / 9.0)


def test_a_band_alone_calls_a_slow_creep_steady_the_tolerance_waits_it_out():
    assert _steady_at(Steady(1.0, 2.0, near_rpm=200.0), creep, 60) < 1.01
    tight = Steady(1.0, 2.0, near_rpm=200.0, near_tol_rpm=0.01, drift_rpm=0.01)
    t = _steady_at(tight, creep, 60)
    # the reading stays at 200.0 once the creep is below 1/32 rpm: 9 ln 32 = 31.2 s
    assert 9 * math.log(32) - 2 < t < 9 * math.log(32) + 3
    # the last 1/16 rpm flicker widens 0.01 to ~0.02 (3 standard errors of the mean)
    assert abs(tight.rpm - 200.0) <= 0.025 and tight.duty == 0.5


def test_noise_widens_the_tolerance_to_what_the_window_can_tell():
    noise = np.random.default_rng(3).normal(0.0, 0.5, 20 * RATE_HZ)
    watch = Steady(1.0, 4.0, near_rpm=200.0, near_tol_rpm=0.01, drift_rpm=0.01)
    t = _steady_at(watch, lambda t: 200.0 + noise[round(t * RATE_HZ)], 20)
    assert t is not None and t < 5  # 3 standard errors of a 1 s mean: ~0.1 rpm


def test_a_lasting_offset_never_settles_and_the_status_says_why():
    watch = Steady(0.5, 2.0, near_rpm=200.0, near_tol_rpm=0.03)
    assert _steady_at(watch, lambda t: 198.8125, 5) is None
    assert "-1.1875 from 200" in watch.status and "tolerance 0.03" in watch.status


def test_a_drift_through_the_setpoint_is_not_steady():
    def ramp(t: float) -> float:  # 0.4 rpm/s, through 200 rpm at t = 5 s
        return 198.0 + 0.4 * t

    watch = Steady(1.0, 2.0, near_rpm=200.0, near_tol_rpm=1.0, drift_rpm=0.05)
    statuses = set()
    for row in _rows(ramp, 10):
        assert watch(row) is None
        statuses.add(watch.status)
    # 0.4 rpm/s over the 0.5 s between the halves' centres
    assert any(s.startswith("the mean moves +0.2") for s in statuses)
    loose = Steady(1.0, 2.0, near_rpm=200.0, near_tol_rpm=1.0)
    assert _steady_at(loose, ramp, 10) is not None  # what the band alone accepts


def test_a_noisy_speed_widens_the_band_a_ramp_does_not():
    # a 20 us hall edge jitter at 200 rpm (23 pole pairs, 6 edges averaged) is 0.43 rpm of
    # noise: 2 s of it span ~2.6 rpm, more than the 2 rpm band at 200 rpm
    noise = np.random.default_rng(4).normal(0.0, 0.434, 20 * RATE_HZ)
    watch = Steady(2.0, 2.0, near_rpm=200.0, near_tol_rpm=0.2, drift_rpm=0.2)
    t = _steady_at(watch, lambda t: 200.0 + noise[round(t * RATE_HZ)], 20)
    assert t is not None and t < 2.1, watch.status  # the first full window

    def ramp(t: float) -> float:  # 1.5 rpm/s: 3 rpm over the window, row steps of 1/16 rpm
        return 195.0 + 1.5 * t

    watch = Steady(2.0, 2.0, near_rpm=200.0, near_tol_rpm=5.0)
    assert _steady_at(watch, ramp, 6.6) is None and "band 2 " in watch.status + " "


def test_the_duty_noise_is_the_std_about_the_windows_line():
    rng = np.random.default_rng(5)
    t = np.arange(400) / RATE_HZ
    noise = rng.normal(0.0, 0.01, t.size)
    creep = 0.5 + 0.02 * t  # the integrator's last creep: not noise
    assert duty_noise(list(t), list(creep + noise)) == pytest.approx(np.std(noise), rel=0.01)
    assert duty_noise(list(t), list(creep)) == pytest.approx(0.0, abs=1e-9)
    watch = Steady(2.0, 2.0, near_rpm=200.0)
    for k in range(t.size + 1):
        row = Row(k / RATE_HZ, k, 200.0, 200.0, float(creep[k % t.size] + noise[k % t.size]),
                  0.0, 0.0, 0.0, 0, 0)
        if watch(row) == STEADY:
            break
    assert watch.duty_noise == pytest.approx(0.01, rel=0.1)
