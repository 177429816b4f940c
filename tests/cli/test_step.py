"""``host step`` against the fake board: its closed loop is a 20-step first-order lag.

The step response of y[k+1] = y[k] + (r - y[k]) / 20 is known exactly: y[k] = r (1 - 0.95**k),
so rise time (10-90 %) is ln 9 / -ln 0.95 = 42.8 steps and the 2 % settling time
ln 50 / -ln 0.95 = 76.3 steps.  The peer's integer arithmetic stops 19/16 rpm short of r.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from firmware import protocol as p
from host.files.runlog import read_run
from tests.hosttools import host, one_line_error, run
from tests.peer import Peer

RATE_HZ = 200
STEP = 1 / RATE_HZ


def test_step_measures_the_known_response(tmp_path):
    out, png = str(tmp_path / "step.csv"), str(tmp_path / "step.png")
    with Peer(rate_hz=RATE_HZ) as peer:  # starts at 100 rpm: the command stops it first
        r = run("step", peer.path, "--rpm", "250", "--seconds", "1", "--settle-s", "0.1",
                "-o", out, "--plot", png, "--json")
        assert peer.setpoint_q4 == 0  # back to rest at the end
        assert peer.stream_mode == 0
    assert r.returncode == 0, r.stderr
    f = json.loads(r.stdout)
    rise = math.log(9) / -math.log(0.95) * STEP
    settle = math.log(50) / -math.log(0.95) * STEP
    assert abs(f["rise_time_s"] - rise) <= 1.5 * STEP
    # step_metrics counts the settling time to the end of the last sample outside the band
    assert abs(f["settling_time_s"] - settle) <= 2.5 * STEP
    assert f["overshoot_percent"] == 0 and 0 <= f["steady_state_error_rpm"] <= 19 / 16 + 1e-9
    # the peer moves within the control step that takes the setpoint: 1/20 of the way
    assert abs(f["horizon_s"] - 1.0) <= 2 * STEP and 0 <= f["start_rpm"] <= 250 / 20
    # ITAE of the exact response, e/r = 0.95**k, as a rectangle sum over the horizon
    n = round(f["horizon_s"] * RATE_HZ) + 1
    itae = sum(k * STEP * 0.95**k for k in range(n)) * STEP
    assert abs(f["itae"] - itae) < 0.05 * itae + 0.002
    log = read_run(out)
    assert log.meta["test"] == "step" and log.meta["stop_reason"] == "completed"
    assert log.setpoint_rpm[0] == 0 and log.setpoint_rpm[-1] == 250
    assert open(png, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_step_table_through_the_real_cli(tmp_path):
    with Peer(rate_hz=RATE_HZ) as peer:
        peer.setpoint_q4 = 0
        r = host("step", peer.path, "--rpm", "120", "--seconds", "0.5", "--settle-s", "0.1",
                 "-o", str(tmp_path / "s.csv"))
    assert r.returncode == 0, r.stderr
    assert "rise time" in r.stdout and "ITAE" in r.stdout and "s^2" in r.stdout


def test_no_standstill_is_an_error_and_rests_the_motor(tmp_path, monkeypatch):
    monkeypatch.setattr("host.board.experiments.STANDSTILL_TIMEOUT_S", 0.5)
    out = tmp_path / "step.csv"
    out.write_text("precious\n")
    with Peer(rate_hz=RATE_HZ, coast=True) as peer:  # downhill: the wheel never stops
        peer.rpm_q4 = 50 * 16
        r = run("step", peer.path, "--rpm", "100", "-o", str(out))
        assert peer.stream_mode == 0
    one_line_error(r, "did not come to a standstill")
    assert out.read_text() == "precious\n"


def test_bad_ports_and_silent_board(tmp_path):
    out = tmp_path / "s.csv"
    one_line_error(run("step", "/dev/does-not-exist-42", "--rpm", "100", "-o", str(out)),
                   "does not exist")
    with Peer(mute=True) as peer:
        one_line_error(run("step", peer.path, "--rpm", "100", "-o", str(out)),
                       "does not answer ping")
    assert not out.exists()


def test_board_vanishing_mid_step_keeps_the_rows(tmp_path):
    out = str(tmp_path / "s.csv")
    with Peer(rate_hz=RATE_HZ, vanish_after=150) as peer:
        peer.setpoint_q4 = 0
        r = run("step", peer.path, "--rpm", "100", "--seconds", "3", "--settle-s", "0.1",
                "-o", out)
    one_line_error(r, "vanished")
    assert len(read_run(out)) > 10


def test_step_from_an_operating_point_measures_the_change(tmp_path):
    out = str(tmp_path / "step.csv")
    r0, r1 = 100.0, 200.0  # 2 % of the step (2 rpm) holds the peer's shortfall
    with Peer(rate_hz=RATE_HZ) as peer:
        peer.setpoint_q4 = 0  # from rest: the command brings it to R0 and waits there
        # the peer has no integral action: it holds R0 19/16 rpm short, so the mean's
        # tolerance (default 1/32 rpm) is widened to let it start
        r = run("step", peer.path, "--from-rpm", str(r0), "--rpm", str(r1), "--seconds", "1",
                "--settle-s", "0.2", "--steady-rpm", "1.25", "-o", out, "--json")
        assert peer.setpoint_q4 == 0 and peer.stream_mode == 0
    assert r.returncode == 0, r.stderr
    f = json.loads(r.stdout)
    assert f["from_rpm"] == r0 and f["setpoint_rpm"] == r1
    # the same lag from R0 (less the peer's 19/16 rpm shortfall): figures of the change
    assert abs(f["rise_time_s"] - math.log(9) / -math.log(0.95) * STEP) <= 2.5 * STEP
    short, band = 19 / 16, 0.02 * (r1 - r0)  # the 2 % band less the peer's shortfall, at most
    latest = math.log((r1 - r0 + short) / (band - short)) / -math.log(0.95) * STEP
    assert math.log(50) / -math.log(0.95) * STEP - 2.5 * STEP <= f["settling_time_s"]
    assert f["settling_time_s"] <= latest + 3.5 * STEP
    assert f["overshoot_percent"] == 0 and 0 <= f["steady_state_error_rpm"] <= short + 1e-9
    assert abs(f["start_rpm"] - r0) <= 19 / 16 + (r1 - r0 + 2) / 20
    n = round(f["horizon_s"] * RATE_HZ) + 1
    itae = sum(k * STEP * 0.95**k for k in range(n)) * STEP
    shortfall = 0.5 * f["horizon_s"] ** 2 * (19 / 16) / (r1 - r0)  # at most, both ends
    assert abs(f["itae"] - itae) < 0.05 * itae + 2 * shortfall
    log = read_run(out)
    assert float(log.meta["step_from_rpm"]) == r0 and log.meta["stop_reason"] == "completed"
    assert log.setpoint_rpm[0] == r0 and log.setpoint_rpm[-1] == r1
    assert abs(log.rpm[0] - r0) <= 2.0  # the recording starts steady at R0


def test_no_steady_speed_at_the_start_is_an_error(tmp_path, monkeypatch):
    monkeypatch.setattr("host.board.experiments.STEADY_TIMEOUT_S", 0.5)
    with Peer(rate_hz=RATE_HZ, coast=True) as peer:  # the wheel stays where it is: at rest
        r = run("step", peer.path, "--from-rpm", "100", "--rpm", "120", "-o",
                str(tmp_path / "s.csv"))
        assert peer.setpoint_q4 == 0 and peer.stream_mode == 0
    one_line_error(r, "did not settle at 100 rpm")
    one_line_error(run("step", "/dev/null", "--from-rpm", "100", "--rpm", "100", "-o",
                       str(tmp_path / "s.csv")), "no step")


def test_from_rpm_waits_for_the_mean_at_r0_and_says_why_it_gave_up(tmp_path, monkeypatch):
    # The peer holds R0 19/16 rpm short: inside the band, but not steady at R0 to the default
    # 0.1 % of the step (0.1 rpm of 100): the wait ends in one line naming what it missed.
    monkeypatch.setattr("host.board.experiments.STEADY_TIMEOUT_S", 1.0)
    out = tmp_path / "step.csv"
    out.write_text("precious\n")
    with Peer(rate_hz=RATE_HZ) as peer:
        r = run("step", peer.path, "--from-rpm", "100", "--rpm", "200", "--settle-s", "0.2",
                "-o", str(out))
        assert peer.setpoint_q4 == 0 and peer.stream_mode == 0
    one_line_error(r, "did not settle at 100 rpm", "-1.1875 from 100", "tolerance 0.1")
    assert out.read_text() == "precious\n"


def test_the_wait_at_r0_is_as_long_as_the_step_and_its_tolerance_a_fraction_of_it(monkeypatch):
    from host.errors import HostError

    calls = []

    def record(lnk, info, what, window_s, band_rpm, timeout_s, **kw):
        calls.append((window_s, band_rpm, timeout_s, kw))
        raise HostError("recorded")

    monkeypatch.setattr("host.board.settle.wait_steady", record)
    with Peer(rate_hz=RATE_HZ) as peer:
        for seconds in ("2", "8", "0.5"):
            run("step", peer.path, "--from-rpm", "200", "--rpm", "210", "--seconds", seconds)
        run("step", peer.path, "--from-rpm", "200", "--rpm", "240", "--settle-s", "3",
            "--settle-timeout-s", "9")
        run("step", peer.path, "--from-rpm", "200", "--rpm", "240", "--steady-rpm", "0.5")
        run("step", peer.path, "--rpm", "240")
    tight = {"near_rpm": 200.0, "near_tol_rpm": 0.01, "drift_rpm": 0.01}
    assert [c[0] for c in calls[:3]] == [2.0, 5.0, 1.0]  # --seconds, within 1..5 s
    assert calls[0][1:] == (2.0, 60.0, tight)
    assert calls[3][:3] == (3.0, 2.0, 9.0) and calls[3][3]["near_tol_rpm"] == 0.04
    assert calls[4][3]["near_tol_rpm"] == calls[4][3]["drift_rpm"] == 0.5
    assert calls[5][0] == 1.0 and calls[5][3] == {"near_rpm": 0}  # standstill: as before


def test_bad_steady_options_are_one_line_and_touch_nothing(tmp_path):
    out = tmp_path / "step.csv"
    out.write_text("precious\n")
    with Peer(rate_hz=RATE_HZ) as peer:
        for option, value in (("--steady-rpm", "0"), ("--steady-rpm", "nan"),
                              ("--settle-timeout-s", "0"), ("--settle-timeout-s", "inf")):
            r = run("step", peer.path, "--from-rpm", "100", "--rpm", "120", option, value,
                    "-o", str(out))
            one_line_error(r, option)
        assert set(peer.commands) <= {p.T_PING}  # refused before anything reached the board
    assert out.read_text() == "precious\n"


class _RestIgnored(Peer):
    """A wheel that never stops (downhill), on a board that stops answering set_setpoint after
    the first: the step fails, and so does putting the motor back to rest."""

    def _answer(self, ftype, seq, payload):
        if ftype == p.T_SET_SETPOINT and p.T_SET_SETPOINT in self.commands:
            self.deaf_to = (p.T_SET_SETPOINT,)
        return super()._answer(ftype, seq, payload)


def test_a_failed_step_that_cannot_rest_the_motor_reports_both(tmp_path, monkeypatch):
    monkeypatch.setattr("host.board.experiments.STANDSTILL_TIMEOUT_S", 0.5)
    with _RestIgnored(rate_hz=RATE_HZ, coast=True) as peer:
        peer.rpm_q4 = 50 * 16
        r = run("step", peer.path, "--rpm", "100", "-o", str(tmp_path / "s.csv"))
    one_line_error(r, "did not come to a standstill", "and then could not put the motor back to "
                   "rest (set_setpoint:", "does not answer set_setpoint", "cut the power")


def _first_order_model(path) -> str:
    """The peer's closed-loop plant as host tune would see a motor: 400 rpm/duty, tau 0.2 s."""
    from host.files import modelfile

    modelfile.write_model(path, modelfile.Model(
        num=(2000.0,), den=(1.0, 5.0), sample_rate_hz=200.0, operating_point_duty=0.25,
        operating_point_rpm=100.0, fit_estimation_percent=100.0, fit_validation_percent=100.0))
    return str(path)


def test_from_rpm_measures_the_duty_noise_held_there_beside_the_tuners(tmp_path):
    # The peer holds R0 at a constant duty: its duty noise is 0, measured over the steady
    # window (--settle-s).  With --model the tuner's figure for the board's gains stands beside
    # it: the hall estimator's noise at R0 from the board's pole pairs and edges averaged and
    # host tune's 20 us edge jitter (or --noise-rpm), through the loop's H2 gain.
    from firmware.config import Config
    from firmware.protocol_host import CONFIG_FIELDS
    from host.tuning import engine, plant

    model = _first_order_model(tmp_path / "model.json")
    common = ("--from-rpm", "100", "--rpm", "110", "--seconds", "0.5", "--settle-s", "0.5",
              "--steady-rpm", "1.25", "-o", str(tmp_path / "s.csv"))
    with Peer(rate_hz=RATE_HZ) as peer:
        peer.setpoint_q4 = 0
        peer.gains = q23 = (16777, 83886, 0)  # kp 0.002, ki 0.01: stable on the model
        bare = run("step", peer.path, *common, "--json")
        modelled = run("step", peer.path, *common, "--model", model, "--json")
        given = run("step", peer.path, *common, "--model", model, "--noise-rpm", "0.5",
                    "--json")
        jitter = run("step", peer.path, *common, "--model", model, "--edge-jitter-us", "40",
                     "--json")
        table = run("step", peer.path, *common, "--model", model)
    for r in (bare, modelled, given, jitter, table):
        assert r.returncode == 0, r.stderr
    f = json.loads(bare.stdout)
    # the peer's duty follows its speed's last 12-bit steps into R0: no noise to speak of
    assert 0 <= f["duty_noise"] < 1e-3 and f["duty_noise_window_s"] == 0.5
    assert "predicted" not in f and "rise_time_s" in f  # the step's figures as before
    pred = json.loads(modelled.stdout)["predicted"]
    sigma = engine.hall_noise_rpm(100.0, Config.pole_pairs, Config.hall_n_avg, 20.0)
    assert pred["noise_rpm"] == pytest.approx(sigma)
    m = plant.Model(np.array([2000.0]), np.array([1.0, 5.0]), "0" * 64, 100.0)
    board = {name: getattr(Config, name, None) for name in CONFIG_FIELDS}  # T_CONFIG's
    want, _ = plant.predict_step(m, board, q23, 100.0, 0.5, 110.0, noise_rpm=0.5)
    assert json.loads(given.stdout)["predicted"]["noise_rpm"] == 0.5
    assert json.loads(given.stdout)["predicted"]["duty_noise"] == pytest.approx(
        want["duty_noise"], rel=1e-9)
    assert pred["duty_noise"] == pytest.approx(want["duty_noise"] * sigma / 0.5, rel=1e-9)
    assert json.loads(jitter.stdout)["predicted"]["noise_rpm"] == pytest.approx(
        engine.hall_noise_rpm(100.0, Config.pole_pairs, Config.hall_n_avg, 40.0))
    row = [line for line in table.stdout.splitlines() if "duty noise" in line]
    assert len(row) == 1 and "over 0.5 s" in row[0], table.stdout
    assert row[0].split()[-1:] == ["1"] and f"{pred['duty_noise']:.4g}" in row[0], row[0]


def test_the_duty_noises_options_need_a_model_and_one_source(tmp_path):
    model = _first_order_model(tmp_path / "model.json")
    with Peer(rate_hz=RATE_HZ) as peer:
        for extra, words in ((("--pole-pairs", "20"), "--pole-pairs set the duty noise"),
                             (("--noise-rpm", "0.3", "--edge-jitter-us", "5"), "give --model"),
                             (("--model", model, "--noise-rpm", "0.3", "--hall-avg", "3"),
                              "--noise-rpm gives the noise: it takes no --hall-avg"),
                             (("--model", model, "--noise-rpm", "-1"), "--noise-rpm -1"),
                             (("--model", model, "--edge-jitter-us", "nan"),
                              "--edge-jitter-us"),
                             (("--model", model, "--from-rpm", "0", "--pole-pairs", "20"),
                              "measured at a held speed: give --from-rpm")):
            r = run("step", peer.path, "--from-rpm", "100", "--rpm", "110", *extra, "-o",
                    str(tmp_path / "s.csv"))
            one_line_error(r, words)
        assert p.T_SET_SETPOINT not in peer.commands  # refused before the wheel moved
