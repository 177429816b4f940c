"""`host survey PORT --speeds ...` on the emulated bench motor (the real firmware): one model
per speed, each the motor's true small-signal gain there, survey.json and its plot; bad speeds
and a speed the motor cannot hold are one `host:` line, the board left at rest."""

from __future__ import annotations

import json

import pytest
from hosttools import host, one_line_error, run, sim

from hil_sim.motor import RPM_PER_RAD_S, Motor

SPEED = 8  # the board's comm timeout is 2 s of wall time at any speed


@pytest.fixture(scope="module")
def port():
    with sim("--fresh", "--speed", str(SPEED), "--plant", "bench", "--seed", "2") as path:
        yield path


def test_one_model_per_speed_each_the_motors_gain(port, tmp_path):
    out = tmp_path / "survey"
    r = host("survey", port, "--speeds", "200,100", "--seconds", "30", "-o", str(out),
             "--json", timeout=400)
    assert r.returncode == 0, r.stderr
    doc = json.loads((out / "survey.json").read_text())
    assert json.loads(r.stdout) == doc and doc["format"] == "ebike-tune-survey"
    assert [e["setpoint_rpm"] for e in doc["speeds"]] == [100.0, 200.0]
    motor = Motor()
    for e in doc["speeds"]:
        true = motor.small_signal_gain_rpm_per_duty(e["operating_rpm"] / RPM_PER_RAD_S)
        assert e["dc_gain"] == pytest.approx(true, rel=0.02), e
        assert e["fit_validation_percent"] >= 95 and e["gate_passed"], e
        assert e["method"].startswith("closed-loop")
        model = json.loads((out / e["model"]).read_text())
        assert model["dc_gain"] == e["dc_gain"] and (out / e["run"]).exists()
    assert (out / "survey.png").stat().st_size > 10_000
    st = json.loads(host("status", port, "--json").stdout)
    assert st["mode_name"] == "idle"


def test_bad_speeds_are_one_line(port, tmp_path):
    for speeds, words in (("100,abc", "'abc' is not a speed"), ("100,-5", "above 0"),
                          ("100,100", "twice"), ("100,460", "above the board's limit")):
        one_line_error(run("survey", port, "--speeds", speeds, "-o", str(tmp_path / "s")),
                       *words.split("|"))
    assert not (tmp_path / "s").exists()


def test_a_speed_that_cannot_be_held_is_one_line_and_the_board_rests(port, tmp_path):
    # the lifted wheel reaches ~380 rpm at the 95 % duty limit: 430 rpm is never steady
    r = host("survey", port, "--speeds", "430", "--settle-timeout-s", "3", "-o",
             str(tmp_path / "s"), timeout=120)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 1 and lines[-1].startswith("host: survey at 430 rpm:"), r.stderr
    assert "did not settle" in lines[-1] and "Traceback" not in r.stderr
    st = json.loads(host("status", port, "--json").stdout)
    assert st["mode_name"] == "idle"
