"""host tune: the table, gains.json, and one-line errors for bad input."""

import json

import numpy as np
import pytest

from firmware.app import Config, duty_limits_q27
from firmware.fixedpoint import DUTY_ONE
from host import cmd_tune, gainsfile
from host.cli import main

MOTOR = cmd_tune.Model(np.array([400.0]), np.polymul([0.5, 1.0], [0.05, 1.0]), "0" * 64)


@pytest.fixture
def motor_model(monkeypatch, tmp_path):
    # model.json parsing belongs to host.modelfile; the command is tested on its result
    monkeypatch.setattr(cmd_tune, "load_model", lambda path: MOTOR)
    return str(tmp_path / "model.json")


def test_tune_writes_valid_gains_and_prints_the_objective(motor_model, tmp_path, capsys):
    out = tmp_path / "gains.json"
    assert main(["tune", motor_model, "--setpoint", "200", "--horizon", "3", "-o", str(out),
                 "--plot", str(tmp_path / "step.png")]) == 0
    text = capsys.readouterr().out
    assert "objective: itae" in text and "0..3 s" in text and "s^2" in text
    assert "Ku" in text and "infinite gain margin" in text
    g = gainsfile.read(out)
    assert set(g.methods) == {"zn", "zn-some-overshoot", "firefly"}
    assert g.objective["horizon_s"] == 3.0 and g.objective["setpoint_rpm"] == 200.0
    assert g.kp == g.methods[g.method]["kp"]
    assert (g.duty_max_pct, g.duty_slew_pct_per_s) == (Config.duty_max_pct,
                                                        Config.duty_slew_pct_per_s)
    duty_max, slew = duty_limits_q27(Config.duty_max_pct, Config.duty_slew_pct_per_s, 200)
    assert f"duty 0..{duty_max / DUTY_ONE:.4g} slewed {slew / DUTY_ONE:.4g}/step" in text
    assert max(row["peak_duty"] for row in g.methods.values()) <= duty_max / DUTY_ONE
    assert (tmp_path / "step.png").stat().st_size > 1000


def test_the_boards_duty_limit_and_slew_are_tuned_for_and_recorded(motor_model, capsys):
    assert main(["tune", motor_model, "--method", "zn", "--setpoint", "300", "--json",
                 "--duty-max-pct", "60", "--duty-slew-pct-per-s", "200"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert (doc["duty_max_pct"], doc["duty_slew_pct_per_s"]) == (60, 200)
    assert max(row["peak_duty"] for row in doc["methods"].values()) <= 0.6


def test_a_step_from_an_operating_point_is_tuned_and_recorded(motor_model, capsys):
    assert main(["tune", motor_model, "--setpoint", "220", "--from-rpm", "200", "--horizon",
                 "2"]) == 0
    text = capsys.readouterr().out
    assert "step 200 -> 220 rpm from steady state (duty 0.500)" in text and "r = 20 rpm" in text
    assert main(["tune", motor_model, "--method", "zn", "--setpoint", "220", "--from-rpm",
                 "200", "--horizon", "2", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["objective"]["from_rpm"] == 200.0
    rest = doc["methods"]["zn-some-overshoot"]
    # a 20 rpm step from 200 rpm starts at duty 0.5 and asks for little more: no saturation,
    # and its figures are of the change (settled: inside 2 % of 20 rpm)
    assert 0.5 < rest["peak_duty"] < 0.95 and rest["settling_time_s"] < 2.0
    assert abs(rest["steady_state_error"]) < 0.02


def test_json_output_is_the_gains_document(motor_model, capsys):
    assert main(["tune", motor_model, "--method", "zn", "--setpoint", "100", "--json",
                 "--objective", "iae"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["format"] == "ebike-tune-gains" and doc["objective"]["name"] == "iae"
    assert doc["method"].startswith("zn")


@pytest.mark.parametrize("args, message", [
    (["--setpoint", "-5"], "setpoint"),
    (["--setpoint", "5000"], "setpoint"),
    (["--rate-hz", "333"], "rate_hz"),
    (["--horizon", "0"], "--horizon"),
    (["--bounds", "1:2,3"], "--bounds"),
    (["--bounds", "2:1,1:2,1:2"], "--bounds"),
    (["--delay", "-1"], "delay"),
    (["--duty-max-pct", "0"], "--duty-max-pct must be"),
    (["--duty-slew-pct-per-s", "0"], "--duty-slew-pct-per-s > 0"),
    (["--duty-slew-pct-per-s", "30000"], "duty_slew"),
    (["--from-rpm", "390", "--setpoint", "395"], "needs duty 0.975"),  # DC gain 400, limit 95 %
    (["--from-rpm", "200", "--setpoint", "200"], "differ from the setpoint"),
    (["--from-rpm", "-1", "--setpoint", "200"], "--from-rpm -1"),
])
def test_bad_options_are_one_line_errors(motor_model, capsys, args, message):
    assert main(["tune", motor_model, "--method", "zn", *args]) == 1
    err = capsys.readouterr().err
    assert err.startswith("host: ") and message in err and err.count("\n") == 1


def test_missing_model_file(tmp_path, capsys):
    assert main(["tune", str(tmp_path / "nope.json")]) == 1
    assert capsys.readouterr().err.startswith("host: cannot read model file")


def test_improper_model_is_refused(monkeypatch, capsys):
    monkeypatch.setattr(cmd_tune, "load_model",
                        lambda p: cmd_tune.Model(np.array([1.0, 2.0]), np.array([1.0, 3.0]), "x"))
    assert main(["tune", "m.json", "--setpoint", "1"]) == 1
    assert "strictly proper" in capsys.readouterr().err


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(version=2), "version"),
    (lambda d: d.update(format="x"), "not an"),
    (lambda d: d.update(kp_q23=64 << 23, kp=64.0), "refuse"),
    (lambda d: d.update(kp=0.5), "kp must equal"),
    (lambda d: d["methods"]["zn"].update(itae="a"), "itae"),
    (lambda d: d.pop("objective"), "objective"),
    (lambda d: d.pop("duty_slew_pct_per_s"), "must both be integers"),
    (lambda d: d.update(duty_max_pct=0), "duty limit or slew"),
    (lambda d: d["methods"]["zn"].update(gain_margin_db="big"), '"inf" or "-inf"'),
    (lambda d: d["methods"]["zn"].update(phase_margin_deg=[1]), "phase_margin_deg"),
])
def test_gains_file_is_validated_on_read(motor_model, tmp_path, capsys, edit, message):
    path = tmp_path / "g.json"
    assert main(["tune", motor_model, "--method", "zn", "--setpoint", "100", "-o",
                 str(path)]) == 0
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(gainsfile.HostError, match=message):
        gainsfile.read(path)


def test_a_file_from_before_the_duty_limit_was_recorded_still_reads(motor_model, tmp_path):
    path = tmp_path / "g.json"
    assert main(["tune", motor_model, "--method", "zn", "--setpoint", "100", "-o",
                 str(path)]) == 0
    doc = json.loads(path.read_text())
    del doc["duty_max_pct"], doc["duty_slew_pct_per_s"]
    path.write_text(json.dumps(doc))
    g = gainsfile.read(path)
    assert g.duty_max_pct is None and g.duty_slew_pct_per_s is None
    gainsfile.write(path, g)  # and writes back as it was
    assert json.loads(path.read_text()) == doc


def test_several_firefly_runs_keep_the_lowest_cost_and_record_its_seed(motor_model, capsys):
    from host import closedloop, firefly, tuning
    from host.cmd_tune import _problem

    assert main(["tune", motor_model, "--method", "firefly", "--setpoint", "200", "--horizon",
                 "3", "--seed", "4", "--runs", "3", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    problem = _problem(MOTOR, "itae", 200.0, 3.0, closedloop.LoopConfig(), 10.0)
    costs = {s: tuning.tune_firefly(problem, None, firefly.Settings(), s).cost
             for s in (4, 5, 6)}
    kept = min(costs, key=costs.get)
    assert doc["objective"]["firefly_seed"] == kept and doc["objective"]["firefly_runs"] == 3
    assert doc["methods"]["firefly"]["itae"] == pytest.approx(costs[kept], rel=1e-12)
    assert main(["tune", motor_model, "--method", "zn", "--json"]) == 0
    assert "firefly_seed" not in json.loads(capsys.readouterr().out)["objective"]
    assert main(["tune", motor_model, "--runs", "0"]) != 0
