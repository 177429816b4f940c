"""hil_sim.halls: the state table, direction, and each fault option."""

import math

import numpy as np
import pytest

from firmware.fixedpoint import RPM_ONE
from firmware.hall import FORWARD_SEQUENCE, HallRpm
from hil_sim.halls import HallSensors
from hil_sim.motor import Motor

DEG = math.pi / 180


def test_healthy_sectors_follow_the_firmware_sequence():
    h = HallSensors()
    states = [h.state_at((60 * j + 30) * DEG) for j in range(6)]
    assert tuple(states) == FORWARD_SEQUENCE
    assert all(h.state_at(a * DEG) not in (0, 7) for a in range(0, 720, 7))


def test_crossings_are_direction_consistent():
    h = HallSensors()
    fwd = h.crossings(10 * DEG, 370 * DEG)
    assert [round(d / DEG) for d, _ in fwd] == [50, 110, 170, 230, 290, 350]
    assert [s for _, s in fwd] == list(FORWARD_SEQUENCE[1:] + FORWARD_SEQUENCE[:1])
    back = h.crossings(370 * DEG, 10 * DEG)
    assert [s for _, s in back] == [FORWARD_SEQUENCE[j] for j in (5, 4, 3, 2, 1, 0)]


def test_misplaced_sensor_moves_its_two_edges_only():
    healthy = sorted(round(d / DEG, 6) for d, _ in HallSensors().crossings(0.5 * DEG, 360.5 * DEG))
    off = HallSensors(offsets_deg=(0.0, 12.0, 0.0))
    moved = sorted(round(d / DEG, 6) for d, _ in off.crossings(0.5 * DEG, 360.5 * DEG))
    # sensor bit 1 rises at 60 deg and falls at 240 deg when healthy
    assert sorted(set(moved) - set(healthy)) == [71.5, 251.5]
    assert len(set(healthy) - set(moved)) == 2


def _edges(halls, duty=0.8, seconds=1.0):
    m = Motor(halls=halls)
    for _ in range(40):
        m.advance(1.0, 5000)
    out = []
    for _ in range(round(seconds / 0.005)):
        out += m.advance(duty, 5000)
    return out


def test_dead_sensor_sticks_and_shows_an_invalid_state():
    edges = _edges(HallSensors(dead_sensor=2, dead_level=1), seconds=0.2)
    states = {s for _, s in edges}
    assert all(s & 0b100 for s in states)
    assert 7 in states and 0 not in states
    healthy = _edges(HallSensors(), seconds=0.2)
    assert len(edges) == pytest.approx(len(healthy) * 4 / 6, abs=2)


def test_glitches_come_at_the_rate_and_width_asked():
    edges = _edges(HallSensors(glitch_hz=200.0, glitch_us=3.0, seed=1), duty=0.2, seconds=2.0)
    gaps = [b[0] - a[0] for a, b in zip(edges, edges[1:], strict=False)]
    n_glitch = sum(1 for g in gaps if g <= 4)
    assert 400 - 4 * 20 < n_glitch < 400 + 4 * 20  # Poisson: mean 400, sd 20
    assert all(g in (2, 3, 4) for g in gaps if g <= 4)


def test_jitter_delays_stamps_within_the_bound_and_keeps_order():
    clean = _edges(HallSensors(), seconds=0.5)
    late = _edges(HallSensors(jitter_us=20.0, seed=2), seconds=0.5)
    assert [s for _, s in late] == [s for _, s in clean]
    delays = [b[0] - a[0] for a, b in zip(clean, late, strict=True)]
    top = 20.0 * 12 ** 0.5  # jitter_us is the latency's std: uniform 0..sqrt(12) x 20 us
    assert min(delays) >= 0 and max(delays) <= top + 1 and max(delays) >= 0.9 * top


def test_jitter_us_is_the_std_of_a_stamp_the_tuner_means():
    # the tuner's --edge-jitter-us is a std per stamp (host.tuning.engine.hall_noise_rpm):
    # the emulator's jitter_us is the same figure, so the stamps' delays have that std
    clean = _edges(HallSensors(), seconds=2.0)
    late = _edges(HallSensors(jitter_us=20.0, seed=3), seconds=2.0)
    delays = np.array([b[0] - a[0] for a, b in zip(clean, late, strict=True)], float)
    assert delays.size > 500
    assert np.std(delays) == pytest.approx(20.0, rel=0.08), np.std(delays)
    assert [t for t, _ in late] == sorted(t for t, _ in late)


def test_firmware_estimator_reads_the_true_speed_forward():
    """One definition of the sequence: the firmware sees positive rpm within quantization."""
    m = Motor()
    hall = HallRpm(pole_pairs=m.pole_pairs)
    for _ in range(400):
        for t_us, state in m.advance(0.7, 5000):
            hall.edge(t_us, state)
        rpm = hall.update(m.t_us) / RPM_ONE
    assert rpm == pytest.approx(m.rpm, abs=0.5)
