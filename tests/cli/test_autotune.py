"""``host autotune``: against the fake board's relay (the firmware's `Relay` class) on a
first-order-plus-dead-time motor, and against the real firmware on every emulator plant.

The limit cycle of a relay +-d with hysteresis h on K e^(-L s)/(tau s + 1) is exact: amplitude
a = K d (1 - e^(-L/tau)) + h e^(-L/tau), half period L + tau ln((K d + a)/(K d - h)).  At
1 kHz the peer's delay is its 20 dead steps plus the step it reads the speed in.
"""

from __future__ import annotations

import json
import math

import pytest

from firmware import protocol as p
from host.files import gainsfile
from tests.hosttools import host, one_line_error, run, sim
from tests.peer import Peer

RATE_HZ = 1000
K, TAU, D, H = 400.0, 0.1, 0.1, 2.0
L = 21 / RATE_HZ
FAST = ("--settle-s", "0.2", "--settle-timeout-s", "5", "--timeout-s", "3")


def _peer(**kw) -> Peer:
    return Peer(rate_hz=RATE_HZ, motor_gain_rpm=K, tau_s=TAU, dead_steps=20, **kw)


def test_relay_measures_the_exact_limit_cycle_and_writes_gains(tmp_path):
    out, csv = str(tmp_path / "gains.json"), str(tmp_path / "relay.csv")
    with _peer() as peer:
        r = run("autotune", peer.path, "--csv", csv, "-o", out, "--json", "--hysteresis-rpm",
                str(H), *FAST)
        assert peer.tests == [(p.T_RELAY, (round(D * 2**15), round(H * 16)))]
        assert peer.mode == "closed" and peer.setpoint_q4 == 0 and peer.stream_mode == 0
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    e = math.exp(-L / TAU)
    a = K * D * (1 - e) + H * e
    pu = 2 * (L + TAU * math.log((K * D + a) / (K * D - H)))
    assert res["amplitude_rpm"] == pytest.approx(a, rel=0.05)
    assert res["pu_s"] == pytest.approx(pu, rel=0.05)
    # the describing function with hysteresis, 4 d / (pi sqrt(a^2 - h^2)), not 4 d / (pi a)
    assert res["ku"] == pytest.approx(4 * D / (math.pi * math.sqrt(a * a - H * H)), rel=0.06)
    assert res["ku"] == pytest.approx(
        4 * D / (math.pi * math.sqrt(res["amplitude_rpm"] ** 2 - H * H)), rel=1e-12)
    # the board's own estimate, over the wire: its 10 cycles in whole control periods
    board = res["board"]
    assert board["state"] == 2 and board["cycles"] == 10
    assert board["ku"] == pytest.approx(res["ku"], rel=0.03)
    assert board["pu_s"] == pytest.approx(res["pu_s"], rel=0.02)
    assert res["warnings"] == [] and r.stderr.count("warning") == 0
    assert res["hysteresis_phase_deg"] == pytest.approx(math.degrees(math.asin(H / a)), rel=0.06)
    pid = next(row for row in res["table"] if row["rule"] == "pid")
    assert pid["kp"] == pytest.approx(0.6 * res["ku"])
    g = gainsfile.read(out)
    assert g.method == "relay-zn" and g.rate_hz == RATE_HZ
    assert g.kp == pytest.approx(pid["kp"], abs=1e-6) and g.ki == pytest.approx(pid["ki"], rel=1e-4)
    # ZN's classic PID is aggressive: a small gain margin, which host push then refuses
    assert 0 < g.methods["relay-zn"]["gain_margin_db"] < 6


@pytest.mark.parametrize("peer_kw, args, words", [
    ({}, ("--max-amplitude-rpm", "3"), ("left the setpoint by",)),
    ({}, ("--max-rpm", "204"), ("over-speed",)),
    ({"stalled": True}, ("--timeout-s", "0.6"), ("the relay did not end within 0.6 s",)),
])
def test_abort_rules_stop_the_relay_and_write_nothing(tmp_path, peer_kw, args, words):
    out = tmp_path / "gains.json"
    out.write_text("old gains\n")
    with _peer(**peer_kw) as peer:
        r = run("autotune", peer.path, "--csv", str(tmp_path / "relay.csv"), "-o", str(out),
                *FAST, *args)
        assert p.T_STOP in peer.commands and peer.mode == "closed" and peer.setpoint_q4 == 0
    one_line_error(r, "relay test", *words)
    assert out.read_text() == "old gains\n"


def test_relay_that_would_clip_is_refused(tmp_path):
    with _peer() as peer:
        r = run("autotune", peer.path, "--amplitude", "0.5", "--csv", str(tmp_path / "r.csv"),
                *FAST)
        assert peer.tests == [] and peer.setpoint_q4 == 0
    one_line_error(r, "would leave 0..0.95")


def test_bad_port_and_silent_board(tmp_path):
    one_line_error(host("autotune", "/dev/does-not-exist-42", "--csv", str(tmp_path / "r.csv")),
                   "does not exist")
    with Peer(mute=True) as peer:
        one_line_error(run("autotune", peer.path, "--csv", str(tmp_path / "r.csv")),
                       "does not answer ping")
    assert list(tmp_path.iterdir()) == []


def test_the_relay_starts_from_a_speed_that_has_stopped_creeping(monkeypatch):
    # A band alone lets a slow mode creep under the relay (host.board.settle); both waits hold the
    # window's mean to the setpoint and its drift to a tenth of the band.
    from host.errors import HostError

    calls = []

    def record(lnk, info, what, window_s, band_rpm, timeout_s, **kw):
        calls.append((window_s, band_rpm, kw))
        raise HostError("recorded")

    monkeypatch.setattr("host.board.settle.wait_steady", record)
    with _peer() as peer:
        one_line_error(run("autotune", peer.path, "--setpoint-rpm", "250", *FAST), "recorded")
        one_line_error(run("autotune", peer.path, "--setpoint-rpm", "250", "-o", "g.json",
                           *FAST), "recorded")
    # without -o no steady state below the setpoint is needed (it only models the gains file)
    assert calls == [(0.2, 2.5, {"near_rpm": 250.0, "drift_rpm": 0.25}),
                     (0.2, 2.0, {"near_rpm": 200.0, "drift_rpm": 0.2})]


def test_default_hysteresis_is_above_the_noise_and_a_small_oscillation_is_warned(tmp_path):
    csv = str(tmp_path / "relay.csv")
    with _peer() as peer:  # a noiseless speed: near the floor, 4 steps of 1/16 rpm
        r = run("autotune", peer.path, "--csv", csv, "--json", *FAST)
    assert r.returncode == 0, r.stderr
    eps = json.loads(r.stdout)["hysteresis_rpm"]
    assert 0.25 <= eps <= 0.5 and peer.tests == [(p.T_RELAY, (round(D * 2**15), eps * 16))]
    with _peer() as peer:  # h = 8 rpm: a = 7.6 + 0.81 h, within 2 h
        r = run("autotune", peer.path, "--csv", csv, "--hysteresis-rpm", "8", *FAST)
    assert r.returncode == 0, r.stderr
    warned = [line for line in r.stderr.splitlines() if line.startswith("host: warning: ")]
    assert len(warned) == 1 and "within twice the hysteresis (8 rpm)" in warned[0], r.stderr
    assert "Ku = 4 d / (pi sqrt(a^2 - eps^2))" in r.stdout and "board: a = " in r.stdout
    assert "hysteresis 8 rpm: the loop's point at -1" in r.stdout  # -180 + asin(8 / 14)



# Simulated seconds per wall second: the host's heartbeat (every 0.25 s of wall time) reaches
# the board well inside its 2 s comm timeout (board time).
SIL_SPEED = 4


@pytest.mark.parametrize("plant, seed", [("bench", 1), ("road", 2), ("paper", 3)])
def test_defaults_work_against_the_real_firmware_on_every_plant(tmp_path, plant, seed):
    # `host sim` and `host autotune PORT` as a user types them, with every default
    with sim("--fresh", "--speed", str(SIL_SPEED), "--plant", plant, "--seed", str(seed)) as port:
        r = host("autotune", port, "--json", "--csv", str(tmp_path / "relay.csv"), timeout=240)
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    board = res["board"]
    assert board["state"] == 2 and board["cycles"] == 10, board
    # the board (whole control periods, sampled peaks) and the host (interpolated) agree
    assert board["pu_s"] == pytest.approx(res["pu_s"], rel=0.05)
    assert board["ku"] == pytest.approx(res["ku"], rel=0.05)
    assert res["amplitude_rpm"] > res["hysteresis_rpm"] > 0
    if plant == "road":  # a heavy load: a small oscillation, and the host says so
        assert any("hysteresis" in w for w in res["warnings"]), res
    else:
        assert res["warnings"] == [], res


def test_a_slewed_relay_switch_is_not_taken_for_the_relay_s_end():
    # at 1 kHz the firmware slews the duty 1 % a step: a switch of +-0.1 spends 10 rows within
    # d/2 of the bias, which is not the end of the relay; 3 rows beyond that are
    from types import SimpleNamespace

    from host.cli.autotune import RelayWatch, end_rows

    n = end_rows(0.1, 1000)
    assert 13 <= n <= 14  # 3 + 10 rows of the ramp (rounding of the slew)
    watch = RelayWatch(0.5, 0.1, 200.0, 70.0, 450.0, 50.0, n)
    duty = [0.6] * 20 + [0.6 - 0.01 * k for k in range(1, 21)] + [0.4] * 20
    duty += [0.4 + 0.01 * k for k in range(1, 21)] + [0.6] * 20 + [0.5] * n
    said = [watch(SimpleNamespace(t_s=k / 1000, rpm=200.0, duty=x, faults=0))
            for k, x in enumerate(duty)]
    assert said[:-1] == [None] * (len(duty) - 1) and watch.switches == 2
    assert said[-1] == "completed" and watch.ended
