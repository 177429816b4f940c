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


def _fake_sims(monkeypatch) -> list[tuple]:
    """`demo.start_sim` as emulators on /dev/fake0, /dev/fake1, ...: the extra `host sim`
    arguments of each, in order."""
    sims: list[tuple] = []

    def start_sim(plant, speed, *extra):
        sims.append(extra)
        return None, f"/dev/fake{len(sims) - 1}"

    monkeypatch.setattr(demo, "start_sim", start_sim)
    monkeypatch.setattr(demo, "stop_sim", lambda proc: None)
    return sims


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
    _fake_sims(monkeypatch)
    small = argparse.Namespace(from_rpm=200.0, rpm=210.0, seconds=2.0)
    result = demo.run_chain("road", tmp_path, 2.0, 250.0, small, wanted=("firefly",))
    calls = [c for c in calls if "/dev/fake1" not in c]  # the noise run's board is another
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


def test_the_duty_noise_is_measured_where_the_halls_jitter_as_the_ride_was_tuned_for(
        fake_host, monkeypatch, tmp_path):
    # the steps and hills on the first emulator (no jitter: their predictions are of the loop
    # without noise); each ride method that ran pushed onto a second one whose hall stamps
    # jitter by the figure the ride was tuned for, its duty noise at R0 beside the prediction
    sims = _fake_sims(monkeypatch)
    inner = demo.host

    def host(*args, json_out=False):
        got = inner(*args, json_out=json_out)
        if args[0] == "step" and "--model" in args:
            got.update(duty_noise=0.0123, duty_noise_window_s=1.0,
                       predicted={"duty_noise": 0.0101})
        return got

    monkeypatch.setattr(demo, "host", host)
    small = argparse.Namespace(from_rpm=200.0, rpm=210.0, seconds=2.0)
    result = demo.small_signal("/dev/ride", tmp_path, small, wanted=None)
    demo.noise_section("bench", tmp_path, 4.0, small, result["measured"])
    jitter = f"{demo.HALL_JITTER_US:g}"
    assert sims == [("--set", f"jitter_us={jitter}")]
    tune = [c for c in fake_host if c[0] == "tune"]
    assert tune[0][tune[0].index("--edge-jitter-us") + 1] == jitter  # the same figure
    on_noisy = [c for c in fake_host if "/dev/fake0" in c]
    pushes = [c for c in on_noisy if c[0] == "push"]
    assert [c[c.index("--method") + 1] for c in pushes] == ["firefly", "zn"]  # what ran
    assert "--force" in pushes[1] and "--force" not in pushes[0]  # forced as on the first
    steps = [c for c in on_noisy if c[0] == "step"]
    assert all("--from-rpm" in c and "--model" in c and "--hill" not in c for c in steps)
    assert all(c[c.index("--settle-s") + 1] == f"{demo.NOISE_SETTLE_S:g}" for c in steps)
    measured = result["measured"]
    assert measured["firefly"]["noise"] == {"duty_noise": 0.0123, "duty_noise_window_s": 1.0,
                                            "predicted": 0.0101}
    assert "noise" not in measured["simc-pi"] and "noise" not in measured["amigo-pid"]
    rows = {line.split()[0]: line for line in demo.table(result["gains"], measured).splitlines()}
    assert "0.0123 / 0.01" in rows["firefly"] and "0.0123 / 0.01" in rows["zn"]
    assert "/ 0.01" not in rows["amigo-pid"]  # its step failed: the noise predicted alone
