"""``host autotune`` against the fake board's relay on a first-order-plus-dead-time motor.

The limit cycle of a relay +-d with hysteresis h on K e^(-L s)/(tau s + 1) is exact: amplitude
a = K d (1 - e^(-L/tau)) + h e^(-L/tau), half period L + tau ln((K d + a)/(K d - h)).  At
1 kHz the peer's delay is its 20 dead steps plus the step it reads the speed in.
"""

from __future__ import annotations

import json
import math

import pytest

from firmware import protocol as p
from host import gainsfile
from tests.hosttools import host, one_line_error, run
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
        r = run("autotune", peer.path, "--csv", csv, "-o", out, "--json", *FAST)
        assert peer.tests == [(p.T_RELAY, (round(D * 2**15), round(H * 16)))]
        assert peer.mode == "closed" and peer.setpoint_q4 == 0 and peer.stream_mode == 0
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout)
    e = math.exp(-L / TAU)
    a = K * D * (1 - e) + H * e
    pu = 2 * (L + TAU * math.log((K * D + a) / (K * D - H)))
    assert res["amplitude_rpm"] == pytest.approx(a, rel=0.05)
    assert res["pu_s"] == pytest.approx(pu, rel=0.05)
    assert res["ku"] == pytest.approx(4 * D / (math.pi * res["amplitude_rpm"]), rel=1e-12)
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
    ({"stalled": True}, ("--timeout-s", "0.6"), ("no stationary oscillation within 0.6 s",)),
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
    # A band alone lets a slow mode creep under the relay (host.settle); both waits hold the
    # window's mean to the setpoint and its drift to a tenth of the band.
    from host.errors import HostError

    calls = []

    def record(lnk, info, what, window_s, band_rpm, timeout_s, **kw):
        calls.append((window_s, band_rpm, kw))
        raise HostError("recorded")

    monkeypatch.setattr("host.settle.wait_steady", record)
    with _peer() as peer:
        one_line_error(run("autotune", peer.path, "--setpoint-rpm", "250", *FAST), "recorded")
    assert calls == [(0.2, 2.0, {"near_rpm": 200.0, "drift_rpm": 0.2})]
