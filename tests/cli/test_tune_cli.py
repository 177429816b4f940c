"""host tune: the table, gains.json, and one-line errors for bad input."""

import json

import numpy as np
import pytest

from firmware.config import Config, duty_limits_q27
from firmware.fixedpoint import DUTY_ONE
from host.cli import main
from host.cli import tune as cmd_tune
from host.files import gainsfile
from host.tuning import plant

MOTOR = plant.Model(np.array([400.0]), np.polymul([0.5, 1.0], [0.05, 1.0]), "0" * 64)


@pytest.fixture
def motor_model(monkeypatch, tmp_path):
    # model.json parsing belongs to host.files.modelfile; the command is tested on its result
    monkeypatch.setattr(cmd_tune, "load_model", lambda path: MOTOR)
    return str(tmp_path / "model.json")


def test_tune_writes_valid_gains_and_prints_the_objective(motor_model, tmp_path, capsys):
    out = tmp_path / "gains.json"
    assert main(["tune", motor_model, "--objective", "itae", "--setpoint", "200", "--horizon",
                 "3", "-o", str(out), "--plot", str(tmp_path / "step.png")]) == 0
    text = capsys.readouterr().out
    assert "objective: itae" in text and "0..3 s" in text and "s^2" in text
    assert "Ku" in text and "infinite gain margin" in text
    g = gainsfile.read(out)
    assert set(g.methods) == {"zn", "zn-some-overshoot", "simc-pi", "simc-pid", "amigo-pi",
                              "amigo-pid", "firefly"}
    assert g.objective["horizon_s"] == 3.0 and g.objective["setpoint_rpm"] == 200.0
    assert g.kp == g.methods[g.method]["kp"]
    assert (g.duty_max_pct, g.duty_slew_pct_per_s) == (Config.duty_max_pct,
                                                        Config.duty_slew_pct_per_s)
    duty_max, slew = duty_limits_q27(Config.duty_max_pct, Config.duty_slew_pct_per_s, 200)
    assert f"duty 0..{duty_max / DUTY_ONE:.4g} slewed {slew / DUTY_ONE:.4g}/step" in text
    assert max(row["peak_duty"] for row in g.methods.values()) <= duty_max / DUTY_ONE
    assert (tmp_path / "step.png").stat().st_size > 1000


def test_the_boards_duty_limit_and_slew_are_tuned_for_and_recorded(motor_model, capsys):
    assert main(["tune", motor_model, "--method", "rules", "--objective", "itae", "--setpoint",
                 "200", "--json",
                 "--duty-max-pct", "60", "--duty-slew-pct-per-s", "200"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert (doc["duty_max_pct"], doc["duty_slew_pct_per_s"]) == (60, 200)
    assert max(row["peak_duty"] for row in doc["methods"].values()) <= 0.6


def test_a_step_from_an_operating_point_is_tuned_and_recorded(motor_model, capsys):
    assert main(["tune", motor_model, "--objective", "itae", "--setpoint", "220", "--from-rpm",
                 "200", "--horizon", "2"]) == 0
    text = capsys.readouterr().out
    assert "step 200 -> 220 rpm from steady state (duty 0.500)" in text and "r = 20 rpm" in text
    assert main(["tune", motor_model, "--method", "rules", "--setpoint", "220", "--from-rpm",
                 "200", "--horizon", "2", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["objective"]["from_rpm"] == 200.0
    rest = doc["methods"]["amigo-pi"]
    # a 20 rpm step from 200 rpm starts at duty 0.5 and asks for little more: no saturation,
    # and its figures are of the change (settled: inside 2 % of 20 rpm)
    assert 0.5 < rest["peak_duty"] < 0.95 and rest["settling_time_s"] < 2.0
    assert abs(rest["steady_state_error"]) < 0.02


def test_the_power_stages_current_limit_is_tuned_for_and_recorded(motor_model, capsys):
    # 50 rpm/s on a 0.5 s lag of gain 400: the input at most rpm/400 + 0.0625; a 20 rpm step
    # then takes 0.4 s at the limit, far longer than any rule set's unlimited rise
    common = ["tune", motor_model, "--method", "rules", "--setpoint", "220", "--from-rpm",
              "200", "--horizon", "2", "--json"]
    assert main(common) == 0
    free = json.loads(capsys.readouterr().out)
    assert main([*common, "--accel-limit-rpm-per-s", "50"]) == 0
    limited = json.loads(capsys.readouterr().out)
    assert limited["objective"]["accel_limit_rpm_per_s"] == 50.0
    assert "accel_limit_rpm_per_s" not in free["objective"]
    for name, row in limited["methods"].items():
        assert row["rise_time_s"] >= 0.8 * 20 / 50 > free["methods"][name]["rise_time_s"], name


def test_json_output_is_the_gains_document(motor_model, capsys):
    assert main(["tune", motor_model, "--method", "rules", "--setpoint", "100", "--json",
                 "--objective", "iae"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["format"] == "ebike-tune-gains" and doc["objective"]["name"] == "iae"
    assert doc["method"] in ("simc-pi", "simc-pid", "amigo-pi", "amigo-pid")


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
    (["--accel-limit-rpm-per-s", "0"], "--accel-limit-rpm-per-s 0"),
    (["--max-duty-noise", "0"], "--max-duty-noise 0 must be finite and > 0"),
    (["--max-duty-noise", "-0.1"], "--max-duty-noise -0.1 must be"),
    (["--max-duty-noise", "nan"], "--max-duty-noise nan must be"),
    (["--max-duty-noise", "inf"], "--max-duty-noise inf must be"),
])
def test_bad_options_are_one_line_errors(motor_model, capsys, args, message):
    assert main(["tune", motor_model, "--method", "rules", *args]) == 1
    err = capsys.readouterr().err
    assert err.startswith("host: ") and message in err and err.count("\n") == 1


def test_missing_model_file(tmp_path, capsys):
    assert main(["tune", str(tmp_path / "nope.json")]) == 1
    assert capsys.readouterr().err.startswith("host: cannot read model file")


def test_improper_model_is_refused(monkeypatch, capsys):
    monkeypatch.setattr(cmd_tune, "load_model",
                        lambda p: plant.Model(np.array([1.0, 2.0]), np.array([1.0, 3.0]), "x"))
    assert main(["tune", "m.json", "--setpoint", "1"]) == 1
    assert "strictly proper" in capsys.readouterr().err


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(version=2), "version"),
    (lambda d: d.update(format="x"), "not an"),
    (lambda d: d.update(kp_q23=64 << 23, kp=64.0), "refuse"),
    (lambda d: d.update(kp=0.5), "kp must equal"),
    (lambda d: d["methods"]["amigo-pi"].update(itae="a"), "itae"),
    (lambda d: d.pop("objective"), "objective"),
    (lambda d: d["objective"].update(max_duty_noise=0), "objective max_duty_noise"),
    (lambda d: d["objective"].update(max_ms="1.7"), "objective max_ms"),
    (lambda d: d.pop("duty_slew_pct_per_s"), "must both be integers"),
    (lambda d: d.update(duty_max_pct=0), "duty limit or slew"),
    (lambda d: d["methods"]["amigo-pi"].update(gain_margin_db="big"), '"inf" or "-inf"'),
    (lambda d: d["methods"]["amigo-pi"].update(phase_margin_deg=[1]), "phase_margin_deg"),
])
def test_gains_file_is_validated_on_read(motor_model, tmp_path, capsys, edit, message):
    path = tmp_path / "g.json"
    assert main(["tune", motor_model, "--method", "rules", "--setpoint", "100", "-o",
                 str(path)]) == 0
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))
    with pytest.raises(gainsfile.HostError, match=message):
        gainsfile.read(path)


def test_a_file_from_before_the_duty_limit_was_recorded_still_reads(motor_model, tmp_path):
    path = tmp_path / "g.json"
    assert main(["tune", motor_model, "--method", "rules", "--setpoint", "100", "-o",
                 str(path)]) == 0
    doc = json.loads(path.read_text())
    del doc["duty_max_pct"], doc["duty_slew_pct_per_s"]
    path.write_text(json.dumps(doc))
    g = gainsfile.read(path)
    assert g.duty_max_pct is None and g.duty_slew_pct_per_s is None
    gainsfile.write(path, g)  # and writes back as it was
    assert json.loads(path.read_text()) == doc


def test_several_firefly_runs_keep_the_lowest_cost_and_record_its_seed(motor_model, capsys):
    from host.tuning import engine, firefly, loopconfig

    assert main(["tune", motor_model, "--method", "firefly", "--objective", "itae", "--setpoint",
                 "200", "--horizon", "3", "--seed", "4", "--runs", "3", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    # host tune's problem: the hall estimator's noise at the model's operating point, for the
    # duty noise limit (a hard limit on every objective)
    ride = plant.ride(MOTOR, -0.05, None, Config.pole_pairs, Config.hall_n_avg, 20.0, None)
    problem = plant.problem(MOTOR, "itae", 200.0, 3.0, loopconfig.LoopConfig(), 10.0,
                            ride=ride)
    costs = {s: engine.tune_firefly(problem, None, firefly.Settings(), s).cost
             for s in (4, 5, 6)}
    kept = min(costs, key=costs.get)
    assert doc["objective"]["firefly_seed"] == kept and doc["objective"]["firefly_runs"] == 3
    assert doc["methods"]["firefly"]["itae"] == pytest.approx(costs[kept], rel=1e-12)
    assert main(["tune", motor_model, "--method", "rules", "--json"]) == 0
    assert "firefly_seed" not in json.loads(capsys.readouterr().out)["objective"]
    assert main(["tune", motor_model, "--runs", "0"]) != 0


def test_the_ride_is_the_default_with_every_methods_ride_figures(motor_model, capsys):
    assert main(["tune", motor_model, "--horizon", "3"]) == 0
    text = capsys.readouterr().out
    assert "objective: ride" in text and "step 200 -> 210 rpm from steady state" in text
    assert "hill: duty -0.05 at the plant input" in text and "Ms <= 1.7" in text
    for name in ("zn", "simc-pi", "simc-pid", "amigo-pi", "amigo-pid", "firefly"):
        assert f"\n{name:>17}" in text
    assert "hill IAE" in text and "duty noise" in text and "* chosen:" in text
    assert main(["tune", motor_model, "--horizon", "3", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    for row in doc["methods"].values():
        assert set(gainsfile.RIDE_FIELDS) <= set(row)
    chosen = doc["methods"][doc["method"]]
    assert chosen["ms"] <= 1.7 and chosen["settling_time_s"] is not None
    # the hall estimator's noise at 200 rpm, 23 pole pairs, 6 edges, 20 us: ~0.43 rpm
    assert doc["objective"]["noise_rpm"] == pytest.approx(0.434, abs=0.01)


def test_a_set_that_misses_a_hard_limit_is_never_chosen(motor_model, capsys):
    # Ziegler–Nichols sets have Ms ~ 3-4: with nothing else to choose, tune says so and fails
    assert main(["tune", motor_model, "--method", "zn", "--horizon", "3", "-o", "x.json"]) == 1
    out, err = capsys.readouterr()
    assert err.startswith("host: no gain set meets the hard limits (Ms <= 1.7")
    assert err.count("\n") == 1 and "* chosen" not in out and " Ms" in out
    assert main(["tune", motor_model, "--method", "rules", "--max-ms", "1.05",
                 "--horizon", "3"]) == 1
    assert "Ms <= 1.05" in capsys.readouterr().err


def test_a_relay_result_adds_its_ziegler_nichols_set(motor_model, tmp_path, capsys):
    assert main(["tune", motor_model, "--method", "rules", "--relay", "0.05,0.2", "--json",
                 "--horizon", "3"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["methods"]["relay-zn"]["kp"] == pytest.approx(0.6 * 0.05, rel=1e-5)
    relay = tmp_path / "relay.json"
    relay.write_text(json.dumps({"ku": 0.05, "pu_s": 0.2}))
    assert main(["tune", motor_model, "--method", "rules", "--relay", str(relay), "--json",
                 "--horizon", "3"]) == 0
    assert "relay-zn" in json.loads(capsys.readouterr().out)["methods"]
    assert main(["tune", motor_model, "--relay", "0.05"]) == 1
    assert capsys.readouterr().err.startswith("host: --relay '0.05': want KU,PU")


def test_the_models_dead_time_delays_the_plant_and_is_recorded(tmp_path, capsys):
    from host.files import modelfile

    m = modelfile.Model((800.0,), (1.0, 2.0), 200.0, 0.5, 200.0, 99.0, 99.0)
    doc = modelfile.to_dict(m)
    path = tmp_path / "model.json"
    path.write_text(json.dumps(doc))  # no dead_time_s: 0
    assert cmd_tune.load_model(str(path)).dead_time_s == 0.0
    doc["dead_time_s"] = 0.02
    path.write_text(json.dumps(doc))
    assert cmd_tune.load_model(str(path)).dead_time_s == 0.02
    assert main(["tune", str(path), "--method", "rules", "--horizon", "3"]) == 0
    text = capsys.readouterr().out
    assert "1 sample delay, the plant's dead time 4 samples (0.02 s)" in text
    assert main(["tune", str(path), "--method", "rules", "--horizon", "3", "--json"]) == 0
    got = json.loads(capsys.readouterr().out)["objective"]
    assert (got["plant_delay_samples"], got["loop_delay_samples"]) == (4, 1)
    doc["dead_time_s"] = -1
    path.write_text(json.dumps(doc))
    assert main(["tune", str(path)]) == 1
    assert "dead_time_s -1 s is outside" in capsys.readouterr().err


def test_an_optimum_on_a_bound_widens_it_and_searches_again(monkeypatch):
    from host.tuning import engine, firefly, loopconfig

    problem = plant.problem(MOTOR, "ride", None, 3.0, loopconfig.LoopConfig(), 10.0)
    narrow = firefly.Bounds.from_ranges([1e-4, 1e-4, 1e-7], [2e-3, 2e-3, 1e-6])
    monkeypatch.setattr(engine, "default_bounds", lambda p: narrow)
    found = engine.search(problem, settings=firefly.Settings(n_fireflies=20, generations=20))
    assert "kp upper" in found.widened and "ki upper" in found.widened
    assert np.all(found.bounds.upper[:2] > narrow.upper[:2])
    assert found.result.gains[0] > narrow.upper[0]  # the answer is outside the first bounds


def test_the_hall_noise_figure_is_the_firmware_estimators():
    # the firmware's HallRpm on edges at 200 rpm (23 pole pairs, 6 edges averaged) whose time
    # stamps jitter by 20 us: the std of what the control step reads is the tuner's figure
    from firmware.config import Config as Cfg
    from firmware.hall import FORWARD_SEQUENCE, HallRpm
    from host.tuning import engine

    rng = np.random.default_rng(5)
    hall = HallRpm(Cfg.pole_pairs, Cfg.hall_n_avg)
    edge_us = 60e6 / (200.0 * 6 * Cfg.pole_pairs)
    t_edges = 1000.0 + np.arange(6000) * edge_us
    stamps = np.rint(t_edges + rng.normal(0.0, 20.0, t_edges.size)).astype(int)
    speeds, k = [], 0
    for now in range(5000, int(t_edges[-1]), 5000):
        while k < stamps.size and t_edges[k] <= now:
            hall.edge(int(stamps[k]), FORWARD_SEQUENCE[k % 6])
            k += 1
        speeds.append(hall.update(now) / 16)
    speeds = np.array(speeds[50:])
    assert np.mean(speeds) == pytest.approx(200.0, abs=0.1)
    want = engine.hall_noise_rpm(200.0, Cfg.pole_pairs, Cfg.hall_n_avg, 20.0)
    assert np.std(speeds) == pytest.approx(want, rel=0.1), np.std(speeds)  # 0.437 vs 0.434


def test_the_ride_never_chooses_a_set_that_a_qualifying_rule_beats_on_both():
    from host.tuning import choice

    class Ev:
        def __init__(self, itae, hill, cost, feasible=True):
            self.metrics = type("M", (), {"itae": np.array([itae])})
            self.hill = type("H", (), {"iae_rpm_s": np.array([hill])})
            self.cost, self.feasible = np.array([cost]), np.array([feasible])

    problem = type("P", (), {"objective": "ride"})
    results = {"amigo-pi": Ev(0.02, 1.0, 5.0), "simc-pi": Ev(0.01, 2.0, 4.0),
               "firefly": Ev(0.03, 1.5, 1.0), "zn": Ev(0.001, 0.1, 0.5, feasible=False)}
    # firefly is cheapest but amigo-pi is better on both: never chosen; zn misses a limit
    assert choice.choose(problem, results) == "simc-pi"
    assert choice.dominated_by(problem, results, "firefly") == ["amigo-pi"]
    assert choice.beats_rules(results, "simc-pi") == ["amigo-pi"]
    results["firefly"] = Ev(0.01, 0.9, 1.0)
    assert choice.choose(problem, results) == "firefly"
    assert not choice.beats_rules(results, "firefly")


def test_a_set_above_the_duty_noise_limit_is_never_chosen(motor_model, capsys):
    """The duty noise is a hard limit like Ms: marked `noise` in the table's limits column,
    never chosen, and with no set under it `host tune` says so and fails; gains.json records
    the limit.  On MOTOR at 0.43 rpm of hall noise AMIGO's PID (duty noise ~0.015) is chosen
    under the default and AMIGO's PI (~0.003) under 0.01."""
    common = ["tune", motor_model, "--method", "rules", "--horizon", "3"]
    assert main([*common, "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["objective"]["max_duty_noise"] == 0.05  # the default: host.tuning.limits
    noise = {k: row["duty_noise"] for k, row in doc["methods"].items()}
    assert doc["method"] == "amigo-pid" and 0.01 < noise["amigo-pid"] < 0.05, noise
    assert noise["amigo-pi"] < 0.01, noise
    assert main([*common, "--max-duty-noise", "0.01", "--json"]) == 0
    quiet = json.loads(capsys.readouterr().out)
    assert quiet["method"] == "amigo-pi" and quiet["objective"]["max_duty_noise"] == 0.01
    assert main([*common, "--max-duty-noise", "0.01"]) == 0
    out = capsys.readouterr().out
    row = next(line for line in out.splitlines() if line.strip().startswith("amigo-pid"))
    assert row.split()[-1] == "noise" and "duty noise <= 0.01 std" in out
    assert main([*common, "--max-duty-noise", "0.001", "-o", "x.json"]) == 1
    out, err = capsys.readouterr()
    assert err.startswith("host: no gain set meets the hard limits (") and err.count("\n") == 1
    assert "duty noise <= 0.001 std" in err and "* chosen" not in out
