"""A survey through the emulator's pty feeds `host tune --schedule`: the real firmware holds
each speed in closed loop, `host survey` identifies it, and the schedule is tuned, compared at
and between the speeds and decided on those models.  The bench motor, whose survey takes
seconds (the road's takes minutes at its defaults: its numbers are in docs/tuning.md); the
decision itself is checked on made-up surveys in tests/cli/test_tune_schedule.py."""

from __future__ import annotations

import json

import pytest
from hosttools import host, sim

from firmware.schedule import Schedule
from host.files import gainsfile


@pytest.fixture(scope="module")
def bench_survey(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    with sim("--fresh", "--speed", "4", "--plant", "bench", "--seed", "2") as port:
        r = host("survey", port, "--speeds", "100,200", "--seconds", "8", "--settle-s", "1",
                 "-o", str(out / "survey"), timeout=300)
        assert r.returncode == 0, r.stderr
    return out


def test_a_survey_tunes_into_a_schedule_and_a_decision(bench_survey):
    survey = bench_survey / "survey" / "survey.json"
    speeds = json.loads(survey.read_text())["speeds"]
    assert [e["method"].startswith("closed-loop") for e in speeds] == [True, True]
    r = host("tune", "--schedule", str(survey), "-o", str(bench_survey / "gains.json"),
             timeout=300)
    assert r.returncode == 0, r.stderr
    gains = gainsfile.read(bench_survey / "gains.json")
    decision = gains.objective["schedule_decision"]
    assert [p["rpm"] for p in decision["points"]] == [100.0, 200.0]
    assert [row["model"] for row in decision["rows"]] == ["100", "100|200", "200"]
    assert f"decision: {decision['reason']}" in r.stdout
    assert (gains.schedule is not None) == decision["pays"]
    table = [(round(p["rpm"] * 16), p["kp_q23"], p["ki_q23"], p["kd_q23"])
             for p in decision["points"]]
    Schedule(table, gains.rate_hz, gains.d_filter_hz)  # the board would take the table
    assert gains.method == "single" and all(
        row["single"]["feasible"] or row["schedule"]["feasible"] for row in decision["rows"])
