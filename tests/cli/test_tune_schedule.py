"""`host tune --schedule survey.json` on surveys of made-up models: a plant whose gain falls
4x across the speeds needs the table (the one set that keeps Ms at the high-gain end is slow at
the low-gain end), the same plant at two nearby speeds does not; the gains file holds the
table only when it pays; bad surveys are one `host:` line."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hosttools import one_line_error, run

from firmware.fixedpoint_host import rpm_to_q4
from firmware.schedule import Schedule
from host.files import gainsfile, modelfile


def _survey(folder, speeds_gains, tau_s=0.5):
    """survey.json and one first-order-plus-lag model per (speed, DC gain), as `host survey`
    lays them out."""
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for rpm, k in speeds_gains:
        den = np.polymul([tau_s, 1.0], [0.02, 1.0])
        model = modelfile.Model(num=(k / den[0],), den=tuple(den / den[0]),
                                sample_rate_hz=200.0, operating_point_duty=rpm / k,
                                operating_point_rpm=rpm, fit_estimation_percent=99.0,
                                fit_validation_percent=99.0)
        name = f"model_{rpm:g}rpm.json"
        modelfile.write_model(folder / name, model)
        entries.append({"setpoint_rpm": rpm, "model": name, "dc_gain": k})
    path = folder / "survey.json"
    path.write_text(json.dumps({"format": "ebike-tune-survey", "version": 1,
                                "speeds": entries}))
    return path


@pytest.fixture(scope="module")
def falling(tmp_path_factory):
    folder = tmp_path_factory.mktemp("falling")
    survey = _survey(folder, [(100.0, 1600.0), (200.0, 800.0), (300.0, 400.0)])
    r = run("tune", "--schedule", str(survey), "-o", str(folder / "gains.json"))
    return r, folder


def test_a_plant_whose_gain_falls_4x_needs_the_table(falling):
    r, folder = falling
    assert r.returncode == 0, r.stderr
    assert "decision: the schedule pays" in r.stdout, r.stdout
    gains = gainsfile.read(folder / "gains.json")
    decision = gains.objective["schedule_decision"]
    assert decision["pays"] and gains.schedule["by"] == "setpoint"
    points = gains.schedule["points"]
    assert [p["rpm"] for p in points] == [100.0, 200.0, 300.0]
    assert [(p["kp_q23"], p["ki_q23"], p["kd_q23"]) for p in points] == [
        (p["kp_q23"], p["ki_q23"], p["kd_q23"]) for p in decision["points"]]
    # the board takes it: firmware.schedule builds its grid from the file's table
    table = gainsfile.table(gains)
    assert table[0][0] == rpm_to_q4(100.0)
    Schedule(table, gains.rate_hz, gains.d_filter_hz)
    # every speed and every midpoint compared; the single set is the file's set
    assert [row["rpm"] for row in decision["rows"]] == [100, 150, 200, 250, 300]
    assert [row["model"] for row in decision["rows"]][1] == "100|200"
    rows = decision["rows"]
    assert all(row["schedule"]["feasible"] and row["single"]["feasible"] for row in rows)
    # one set safe at 1600 rpm/duty is slow at 400: the table wins the fast end by far
    fast = rows[-1]
    assert fast["schedule"]["itae"] < 0.9 * fast["single"]["itae"], fast
    assert fast["schedule"]["hill_iae_rpm_s"] < 0.9 * fast["single"]["hill_iae_rpm_s"], fast
    assert gains.method == "single" and "single" in gains.methods
    assert {"firefly@100rpm", "firefly@200rpm", "firefly@300rpm"} & set(gains.methods)


def test_the_same_plant_at_two_nearby_speeds_needs_one_set(tmp_path):
    survey = _survey(tmp_path, [(200.0, 800.0), (210.0, 800.0)])
    r = run("tune", "--schedule", str(survey), "-o", str(tmp_path / "gains.json"), "--json")
    assert r.returncode == 0, r.stderr
    doc = json.loads(r.stdout)
    assert doc == json.loads((tmp_path / "gains.json").read_text())
    assert "schedule" not in doc and not doc["objective"]["schedule_decision"]["pays"]
    assert doc["objective"]["schedule_decision"]["reason"].startswith("one set is enough")


def test_bad_surveys_are_one_line(tmp_path):
    good = _survey(tmp_path / "good", [(100.0, 800.0), (200.0, 800.0)])
    one = _survey(tmp_path / "one", [(100.0, 800.0)])
    (tmp_path / "garbled.json").write_text('{"format": "ebike-tune-survey", "vers')
    (tmp_path / "other.json").write_text('{"format": "ebike-tune-model", "version": 1}')
    gone = _survey(tmp_path / "gone", [(100.0, 800.0), (200.0, 800.0)])
    (tmp_path / "gone" / "model_200rpm.json").unlink()
    twice = tmp_path / "twice.json"
    doc = json.loads(good.read_text())
    doc["speeds"][1]["setpoint_rpm"] = 100.0
    twice.write_text(json.dumps(doc))
    model = tmp_path / "good" / "model_100rpm.json"
    for args, words in (
            ([str(tmp_path / "missing.json")], "missing.json"),
            ([str(tmp_path / "garbled.json")], "not valid JSON"),
            ([str(tmp_path / "other.json")], "not an ebike-tune-survey file"),
            ([str(one)], "one speed only|100 rpm"),
            ([str(gone)], "model_200rpm.json"),
            ([str(twice)], "names a speed twice"),
            ([str(good), str(model)], "takes no MODEL.json"),
            ([str(good), "--setpoint", "120"], "--setpoint"),
            ([str(good), "--objective", "itae"], "--objective")):
        one_line_error(run("tune", "--schedule", *args), *words.split("|"))
    one_line_error(run("tune"), "give MODEL.json, or --schedule")
