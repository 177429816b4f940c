"""``host excite`` against the fake board: operating point, excitation, capture, identify."""

from __future__ import annotations

import json

import numpy as np
import pytest

from firmware import protocol as p
from host.files.runlog import read_run
from tests.hosttools import host, one_line_error, run
from tests.peer import Peer

RATE_HZ = 200
FAST = ("--settle-s", "0.2", "--settle-timeout-s", "5")


def test_prbs_around_40_percent_is_identifiable(tmp_path):
    out, model = str(tmp_path / "run.csv"), str(tmp_path / "model.json")
    with Peer(rate_hz=RATE_HZ) as peer:  # duty = rpm / 400 in closed loop: 160 rpm is 40 %
        r = run("excite", peer.path, "--seconds", "3", "--bit-ms", "20", "-o", out, "--json",
                *FAST)
        ftype, values = peer.tests[0]
        assert peer.setpoint_q4 == 0 and peer.mode == "closed" and peer.stream_mode == 0
    assert r.returncode == 0, r.stderr
    # 20 ms at 200 Hz is 4 steps a bit; the longest full period within 3 s: order 7, 2.54 s
    assert ftype == p.T_PRBS and values == (p.TARGET_DUTY, round(0.15 * 2**15), 7, 1, 4)
    log = read_run(out)
    m = log.meta
    assert (m["excitation"], m["prbs_order"], m["prbs_bit_steps"]) == ("prbs", "7", "4")
    assert abs(float(m["offset_duty"]) - 0.40) <= 0.02 and m["amplitude_duty"] == "0.15"
    assert float(m["duration_s"]) == pytest.approx(127 * 0.02)
    assert abs(log.t_s[-1] - 127 * 0.02) < 0.03 and m["stop_reason"] == "completed"
    # rows taken before the board starts the PRBS, or after it ends and before the capture
    # sees the end, hold the operating point's duty (how many depends on the machine's load)
    on = np.nonzero(np.abs(log.duty - 0.40) > 0.1)[0]
    assert on.size and on[0] + (len(log.duty) - 1 - on[-1]) < 0.3 * RATE_HZ
    levels = np.unique(np.round(log.duty[on[0]:on[-1] + 1], 2))
    assert set(levels) <= {0.25, 0.26, 0.54, 0.55} and len(levels) >= 2  # 0.40 +- 0.15
    ident = run("identify", out, "-o", model, "--json")  # the default 3 poles, 1 zero
    assert ident.returncode == 0, ident.stderr
    doc = json.loads(open(model).read())
    # the peer's motor: 400 rpm per unit duty, tau 0.1 s, 20 ms dead time (which the fast
    # poles stand in for)
    assert doc["dc_gain"] == pytest.approx(400, rel=0.03)
    assert max(pole[0] for pole in doc["poles"]) == pytest.approx(-10, rel=0.1)
    assert doc["fit_percent"]["validation"] > 90


def test_step_and_chirp_at_a_given_setpoint(tmp_path):
    with Peer(rate_hz=RATE_HZ) as peer:
        s = run("excite", peer.path, "--step", "--amplitude", "0.1", "--setpoint-rpm", "120",
                "--seconds", "0.5", "-o", str(tmp_path / "s.csv"), *FAST)
        c = run("excite", peer.path, "--chirp", "--f0", "0.5", "--f1", "10", "--seconds", "1",
                "-o", str(tmp_path / "c.csv"), *FAST)
        tests = list(peer.tests)
    assert s.returncode == 0 and c.returncode == 0, s.stderr + c.stderr
    assert tests[0] == (p.T_STEP, (p.TARGET_DUTY, round(0.1 * 2**15), 500))
    assert tests[1] == (p.T_CHIRP, (p.TARGET_DUTY, round(0.15 * 2**15), 500, 10000, 1000))
    step = read_run(str(tmp_path / "s.csv"))
    assert abs(float(step.meta["operating_rpm"]) - 120) < 2
    assert step.duty.max() == pytest.approx(float(step.meta["offset_duty"]) + 0.1, abs=0.001)
    chirp = read_run(str(tmp_path / "c.csv"))
    assert chirp.meta["chirp_f1_hz"] == "10.0" and chirp.duty.min() < 0.27


def test_excitation_that_would_clip_is_refused_before_it_starts(tmp_path):
    out = tmp_path / "run.csv"
    with Peer(rate_hz=RATE_HZ) as peer:
        r = run("excite", peer.path, "--amplitude", "0.3", "--duty", "0.2", "-o", str(out),
                *FAST)
        assert peer.tests == [] and peer.setpoint_q4 == 0
    one_line_error(r, "would leave 0..0.95")
    assert not out.exists()


def test_board_refusal_stops_and_rests(tmp_path):
    with Peer(rate_hz=RATE_HZ) as peer:
        peer._excite = {"base": 0, "amp": 0, "hyst": 0, "high": True}
        peer.mode = "relay"  # a test already runs: the board answers busy
        r = run("excite", peer.path, "-o", str(tmp_path / "run.csv"), *FAST)
        assert peer.mode == "closed" and peer.setpoint_q4 == 0  # STOP, then setpoint 0
    one_line_error(r, "refused set_setpoint", "busy")


def test_bad_options_ports_and_silent_board(tmp_path):
    out = tmp_path / "run.csv"
    with Peer(rate_hz=RATE_HZ) as peer:
        one_line_error(run("excite", peer.path, "--bit-ms", "0.1", "-o", str(out)), "--bit-ms")
        one_line_error(run("excite", peer.path, "--seconds", "0.1", "-o", str(out)),
                       "shorter than the shortest PRBS")
        one_line_error(run("excite", peer.path, "--chirp", "--f1", "150", "-o", str(out)),
                       "--f1 150 Hz")
        assert set(peer.commands) == {p.T_PING}  # refused before anything reached the board
    one_line_error(host("excite", "/dev/does-not-exist-42", "-o", str(out)), "does not exist")
    with Peer(mute=True) as peer:
        one_line_error(run("excite", peer.path, "-o", str(out)), "does not answer ping")
    assert not out.exists()


def test_the_excitation_starts_only_once_the_operating_point_is_steady(tmp_path, monkeypatch):
    # The search holds each trial point for its band only; the point found is then held for
    # the whole --settle-s, its mean near the setpoint and drifting less than 0.1 % of the
    # swing the PRBS will cause (0.15 duty x the point's rpm/duty, the peer's 400).
    from host.board import settle

    calls = []
    real = settle.wait_steady

    def record(lnk, info, what, window_s, band_rpm, timeout_s, **kw):
        calls.append((window_s, band_rpm, timeout_s, kw))
        return real(lnk, info, what, window_s, band_rpm, timeout_s, **kw)

    monkeypatch.setattr("host.board.settle.wait_steady", record)
    with Peer(rate_hz=RATE_HZ) as peer:
        r = run("excite", peer.path, "--seconds", "1", "--bit-ms", "20", "--settle-s", "0.3",
                "--settle-timeout-s", "5", "-o", str(tmp_path / "run.csv"))
    assert r.returncode == 0, r.stderr
    *search, final = calls
    assert search and all(c[0] == 0.3 and c[3] == {} for c in search)
    window, band, timeout, kw = final
    sp = kw["near_rpm"]
    assert (window, timeout, band) == (0.3, 5, max(1.0, 0.01 * sp))
    assert kw["near_tol_rpm"] == max(2.0, 0.01 * sp)
    assert kw["drift_rpm"] == pytest.approx(1e-3 * 0.15 * 400, rel=0.05)
    log = read_run(str(tmp_path / "run.csv"))
    assert float(log.meta["operating_setpoint_rpm"]) == sp


def test_an_operating_point_that_never_holds_still_is_one_line(tmp_path):
    out = tmp_path / "run.csv"
    # the wheel rolls on at 110 rpm whatever the setpoint: still, but not at the operating point
    with Peer(rate_hz=RATE_HZ, coast=True) as peer:
        peer.rpm_q4 = 110 * 16
        r = run("excite", peer.path, "--setpoint-rpm", "120", "-o", str(out), "--settle-s",
                "0.2", "--settle-timeout-s", "1")
        assert peer.tests == [] and peer.setpoint_q4 == 0
    one_line_error(r, "did not settle at 120.0 rpm", "-10.0000 from 120")
    assert not out.exists()
