"""`host tune` on the emulated road's own model, and `host tune --schedule` on its survey as
`host survey` identified it on the emulator, keep the duty quiet: the duty noise limit.

The road (`hil_sim.motor.Motor.small_signal_tf`: DC gain ~330 rpm/duty, a ~6 s mechanical pole)
is where every SIMC and AMIGO set chatters (duty noise std 0.19-0.34 at 150 rpm from the hall
estimator's 0.25 rpm): before the limit they qualified on Ms alone, the ride's reference was
theirs, and matching their hill dragged the chosen set to a duty noise of 0.057 at 150 rpm and
0.32 at 250 (docs/tuning.md, "The duty's noise: a hard limit").  The duty noise is checked on
tests/evaluator.py (python-control), not the tuner's code.
"""

from __future__ import annotations

import json

import pytest
from hosttools import run

from hil_sim.motor import RPM_PER_RAD_S, Motor, MotorParams, RoadLoad
from host.cli import main
from host.files import gainsfile, modelfile
from host.tuning import limits
from tests.evaluator import evaluate

LIMIT = limits.MAX_DUTY_NOISE
RULES = ("simc-pi", "simc-pid", "amigo-pi", "amigo-pid")


def _road_model(path, rpm: float):
    """The road motor linearised at ``rpm`` as model.json (exact: what is left is the loop);
    (num, den)."""
    num, den = Motor(MotorParams(), RoadLoad()).small_signal_tf(rpm / RPM_PER_RAD_S)
    k = num[0] / den[-1]
    modelfile.write_model(path, modelfile.Model(
        num=num, den=den, sample_rate_hz=200.0, operating_point_duty=rpm / k,
        operating_point_rpm=rpm, fit_estimation_percent=100.0, fit_validation_percent=100.0))
    return num, den


def _noise(num, den, row, noise_rpm, rpm):
    return evaluate(num, den, kp=row["kp"], ki=row["ki"], kd=row["kd"], noise_rpm=noise_rpm,
                    op_rpm=rpm, horizon_s=0.05)["duty_noise_std"]


def test_the_roads_ride_set_keeps_the_duty_under_the_limit(tmp_path, capsys):
    num, den = _road_model(tmp_path / "model.json", 150.0)
    assert main(["tune", str(tmp_path / "model.json"), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    obj, chosen = doc["objective"], doc["methods"][doc["method"]]
    assert obj["max_duty_noise"] == LIMIT
    noise = _noise(num, den, chosen, obj["noise_rpm"], 150.0)
    assert chosen["duty_noise"] == pytest.approx(noise, rel=0.01)
    assert noise <= LIMIT * 1.002 and chosen["ms"] <= 1.7, chosen
    # every rule set misses the noise limit (AMIGO's with Ms <= 1.7 too): none is chosen,
    # none is the reference, and so none is what the chosen set is compared with
    for rule in RULES:
        assert _noise(num, den, doc["methods"][rule], obj["noise_rpm"], 150.0) > 2 * LIMIT
    assert min(doc["methods"][r]["ms"] for r in RULES) <= 1.7
    assert "reference_itae" not in obj and doc["method"] not in RULES


# The road as `host survey` identified it on the emulator (`host sim --plant road --fresh --seed
# 1 --speed 2`; `host survey PORT --speeds 100,175,250 --bit-ms 500 --seconds 64 --poles 2
# --zeros 1`): (operating rpm, surveyed rpm, duty, num, den, dead time s) per speed.
IDENTIFIED = (
    (101.07684399282806, 100.0, 0.334757, (10.638902379786078, 7385.126567075472),
     (1.0, 134.5915903525194, 20.890280645175615), 0.01),
    (175.41615415690364, 175.0, 0.557776, (-21.184159004309524, 15977.651061529179),
     (1.0, 291.0631867629901, 49.95018851348329), 0.005),
    (248.13475789925891, 250.0, 0.794298, (-35.88369724124203, 32376.7615580705),
     (1.0, 588.8884895102796, 112.08862025800406), 0.005),
)


def test_the_roads_schedule_keeps_the_duty_under_the_limit_at_every_speed(tmp_path):
    """The emulated road's survey: the table's points and the single set (what a board without
    scheduling runs) meet the limit at every speed and between.  The hall noise grows as rpm^2,
    so the single set is one that 250 rpm allows, slow at 100 rpm, and the table pays.  (Before
    the limit the single set's duty noise reached 0.26 at 250 rpm; with a flat 1000 per missed
    speed in the single search, 0.10: a slow set's reference penalty at 100 rpm cost more.)"""
    entries = []
    for op_rpm, rpm, duty, num, den, dead in IDENTIFIED:
        name = f"model_{rpm:g}rpm.json"
        doc = modelfile.to_dict(modelfile.Model(num, den, 200.0, duty, op_rpm, 99.0, 99.0))
        doc["dead_time_s"] = dead
        (tmp_path / name).write_text(json.dumps(doc))
        entries.append({"setpoint_rpm": rpm, "model": name, "dc_gain": num[-1] / den[-1]})
    (tmp_path / "survey.json").write_text(json.dumps({"format": "ebike-tune-survey",
                                                      "version": 1, "speeds": entries}))
    r = run("tune", "--schedule", str(tmp_path / "survey.json"), "-o",
            str(tmp_path / "gains.json"))
    assert r.returncode == 0, r.stderr
    gains = gainsfile.read(tmp_path / "gains.json")
    decision = gains.objective["schedule_decision"]
    assert gains.objective["max_duty_noise"] == LIMIT
    for row in decision["rows"]:
        for which in ("single", "schedule"):
            assert row[which]["duty_noise"] <= LIMIT and row[which]["feasible"], row
    for name, row in gains.methods.items():
        assert row["duty_noise"] <= LIMIT, (name, row)  # each speed's own set at its speed
    assert decision["pays"], decision["reason"]
