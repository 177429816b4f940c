"""gains.json's optional "schedule": written and read back whole, refused with one clear line."""

from __future__ import annotations

import dataclasses
import json

import pytest

from firmware.schedule import Schedule
from host.errors import HostError
from host.files import gainsfile
from tests.hosttools import gains

POINTS = [{"rpm": 100.0, "kp_q23": 16_000, "ki_q23": 80_000, "kd_q23": 0},
          {"rpm": 200.0, "kp_q23": 20_000, "ki_q23": 90_000, "kd_q23": 300},
          {"rpm": 300.0, "kp_q23": 30_000, "ki_q23": 60_000, "kd_q23": 300}]


def _with(schedule) -> gainsfile.Gains:
    return dataclasses.replace(gains(), schedule=schedule)


def test_a_schedule_round_trips_and_gives_the_boards_points(tmp_path):
    path = tmp_path / "gains.json"
    gainsfile.write(path, _with({"by": "setpoint", "points": POINTS}))
    back = gainsfile.read(path)
    assert back.schedule == {"by": "setpoint", "points": POINTS}
    table = gainsfile.table(back)
    assert table == ((1600, 16_000, 80_000, 0), (3200, 20_000, 90_000, 300),
                     (4800, 30_000, 60_000, 300))
    Schedule(table, back.rate_hz, back.d_filter_hz)  # the board takes it


def test_a_file_without_a_schedule_has_no_field_and_no_table(tmp_path):
    path = tmp_path / "gains.json"
    gainsfile.write(path, gains())
    assert "schedule" not in json.loads(path.read_text())
    assert gainsfile.table(gainsfile.read(path)) is None


def _pts(**change):
    """POINTS with point 1's fields changed."""
    return [POINTS[0], {**POINTS[1], **change}, POINTS[2]]


@pytest.mark.parametrize("schedule, words", [
    ({"by": "speed", "points": POINTS}, ['"by": "setpoint"']),
    ({"points": POINTS}, ['"by"']),
    ([1, 2], ["schedule must be an object"]),
    ({"by": "setpoint", "points": POINTS[:1]}, ["2 to 8 points"]),
    ({"by": "setpoint", "points": POINTS * 3}, ["2 to 8 points"]),
    ({"by": "setpoint", "points": [POINTS[0], {"rpm": 200.0}, POINTS[2]]},
     ["point 1 must hold", "kp_q23"]),
    ({"by": "setpoint", "points": _pts(rpm=100.0)}, ["point 1", "not above"]),
    ({"by": "setpoint", "points": _pts(rpm=100.01)}, ["point 1", "not above", "1/16"]),
    ({"by": "setpoint", "points": _pts(rpm=50.0)}, ["point 1", "not above"]),
    ({"by": "setpoint", "points": _pts(rpm=-5.0)}, ["point 1: rpm must be"]),
    ({"by": "setpoint", "points": _pts(rpm=True)}, ["point 1: rpm must be"]),
    ({"by": "setpoint", "points": _pts(kp_q23=1.5)}, ["point 1: kp_q23 must be an integer"]),
    ({"by": "setpoint", "points": _pts(ki_q23=32 << 23)}, ["point 1", "refuse ki_q23"]),
    ({"by": "setpoint", "points": _pts(kd_q23=-1)}, ["point 1", "refuse kd_q23"]),
])
def test_a_bad_schedule_is_one_line_naming_the_point(tmp_path, schedule, words):
    path = tmp_path / "gains.json"
    doc = gains().to_json()
    doc["schedule"] = schedule
    path.write_text(json.dumps(doc))
    with pytest.raises(HostError) as exc:
        gainsfile.read(path)
    msg = str(exc.value)
    assert "\n" not in msg and msg.startswith(f"gains file {path}: schedule")
    for word in words:
        assert word in msg, msg
