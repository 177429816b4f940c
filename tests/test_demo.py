"""host/demo.py's flow when a method cannot run: a row of the table, never the end of the demo."""

from __future__ import annotations

import argparse
import json

import pytest

from host import demo

ROW = {"kp": 0.01, "ki": 0.01, "kd": 0.0, "rise_time_s": 0.2, "settling_time_s": 0.5,
       "overshoot_percent": 1.0, "itae": 0.05, "peak_duty": 0.5, "gain_margin_db": 12.0,
       "phase_margin_deg": 50.0, "ms": 1.4, "hill_iae_rpm_s": 3.0, "duty_noise": 0.01}
GAINS = {"method": "firefly",
         "objective": {"name": "ride", "units": "s^2", "setpoint_rpm": 210.0, "from_rpm": 200.0,
                       "horizon_s": 2.0, "hill_duty": -0.05},
         "methods": {"firefly": ROW, "zn": dict(ROW, gain_margin_db=3.0),
                     "simc-pi": dict(ROW, gain_margin_db="-inf", phase_margin_deg="-inf"),
                     "amigo-pid": ROW}}
MEASURED = {"itae": 0.06, "rise_time_s": 0.2, "settling_time_s": 0.6, "overshoot_percent": 1.0,
            "peak_duty": 0.5, "steady_state_error": 0.0}


@pytest.fixture
def fake_host(monkeypatch, tmp_path):
    """`demo.host` as a board where zn's margins and simc-pi's instability are refused by push,
    and amigo-pid's step does not settle."""
    calls = []

    def host(*args, json_out=False):
        calls.append(args)
        pushed = [c for c in calls if c[0] == "push"]
        method = pushed[-1][pushed[-1].index("--method") + 1] if pushed else None
        if args[0] == "push" and method in ("zn", "simc-pi") and "--force" not in args:
            raise demo.DemoError("`host push` failed (exit 1)")
        if args[0] == "step" and "--hill" not in args and method == "amigo-pid":
            raise demo.DemoError("`host step` failed (exit 1)")
        if args[0] == "tune":
            (tmp_path / "gains_small.json").write_text(json.dumps(GAINS))
        return dict(MEASURED) if json_out else None

    monkeypatch.setattr(demo, "host", host)
    return calls


def test_a_method_unstable_on_the_model_is_not_forced_and_a_failed_step_is_stopped(
        fake_host, tmp_path):
    small = argparse.Namespace(from_rpm=200.0, rpm=210.0, seconds=2.0)
    result = demo.small_signal("/dev/fake", tmp_path, small, wanted=None)
    measured = result["measured"]
    assert measured["simc-pi"] == {"skipped": "unstable on the model"}
    assert not any(c[0] == "push" and "simc-pi" in c and "--force" in c for c in fake_host)
    assert measured["zn"]["forced"] is True and "hill" in measured["zn"]
    assert "failed" in measured["amigo-pid"] and "hill" not in measured["amigo-pid"]
    after_fail = fake_host[[i for i, c in enumerate(fake_host)
                            if c[0] == "step" and "--hill" not in c][-1] + 1]
    assert after_fail == ("stop", "/dev/fake")  # the motor stopped before the demo goes on
    assert demo.ran(measured) == ["firefly", "zn"]
    text = demo.table(result["gains"], measured)
    assert "(not run: unstable on the model)" in text and "(its step failed)" in text
    assert "lowest measured ITAE: firefly" in text


@pytest.mark.parametrize("pays", [False, True])
def test_the_road_never_jumps_the_duty_and_says_whether_a_schedule_pays(monkeypatch, tmp_path,
                                                                       pays):
    calls = []
    row = {"itae": 0.01, "hill_iae_rpm_s": 0.04, "duty_noise": 0.03, "ms": 1.5,
           "feasible": True}
    decision = {"pays": pays, "reason": "the schedule pays: ..." if pays else "one set is enough",
                "rows": [{"rpm": 100.0, "model": "100", "single": row, "schedule": row},
                         {"rpm": 137.5, "model": "100|175", "single": row, "schedule": row}]}

    def host(*args, json_out=False):
        calls.append(args)
        if args[0] == "tune" and "--schedule" in args:
            return {"objective": {"schedule_decision": decision}}
        if args[0] == "tune":
            (tmp_path / ("gains_small.json" if "--from-rpm" in args else "gains.json")
             ).write_text(json.dumps(GAINS))
        return dict(MEASURED) if json_out else None

    monkeypatch.setattr(demo, "host", host)
    monkeypatch.setattr(demo, "start_sim", lambda plant, speed: (None, "/dev/fake"))
    monkeypatch.setattr(demo, "stop_sim", lambda proc: None)
    small = argparse.Namespace(from_rpm=200.0, rpm=210.0, seconds=2.0)
    result = demo.run_chain("road", tmp_path, 2.0, 250.0, small, wanted=("firefly",))
    excites = [c for c in calls if c[0] == "excite"]
    assert len(excites) == 1 and "--closed-loop" in excites[0]
    survey = [i for i, c in enumerate(calls) if c[0] == "survey"]
    first_push = min(i for i, c in enumerate(calls) if c[0] == "push")
    assert len(survey) == 1 and survey[0] < first_push  # on the board's untuned loop
    pushed_table = [c for c in calls if c[0] == "push" and "gains_schedule.json" in c[2]]
    assert bool(pushed_table) == pays and (not pays or calls.index(pushed_table[0]) == len(
        calls) - 1)  # the table last, so no later push replaces it
    text = demo.schedule_table(result["schedule"])
    assert "100|175" in text and text.endswith(f"decision: {decision['reason']}")
