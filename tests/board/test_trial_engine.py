"""host.board.trial as a library (the CLI and the dashboard both drive it): no cli module under
it, and its verdict against the prediction (the trial itself runs in tests/cli/test_trial.py)."""

import math
import subprocess
import sys

from host.board import trial
from tests.hosttools import ROOT

STEP = {"settling_time_s": 1.2, "itae": 0.010, "overshoot_percent": 4.0}


def test_the_trial_engine_imports_no_command_module():
    probe = ("import sys, host.board.trial\n"
             "print(sorted(m for m in sys.modules if m.startswith('host.cli')))")
    out = subprocess.run([sys.executable, "-c", probe], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    assert out.strip() == "[]"


def test_a_step_like_its_prediction_is_kept_and_one_past_the_tolerance_is_not():
    assert trial.verdict(STEP, STEP) is None
    limit = trial.TOLERANCE["itae_ratio"] * STEP["itae"] + trial.TOLERANCE["itae_floor_s2"]
    slow = {**STEP, "itae": limit * 1.01}
    assert "measured ITAE" in trial.verdict(slow, STEP)
    over = {**STEP, "overshoot_percent": STEP["overshoot_percent"]
            + trial.TOLERANCE["overshoot_points"] + 0.1}
    assert "measured overshoot" in trial.verdict(over, STEP)
    assert "did not settle" in trial.verdict({**STEP, "settling_time_s": math.inf}, STEP)


def test_the_prediction_is_of_the_model_behind_its_dead_time():
    """push --model, trial --model and the dashboard score the gains on the plant the tuner
    scored: the model's dead time included (its margins and its step)."""
    import dataclasses

    from host.tuning import plant
    from tests.hosttools import gains, paper_model

    paper = paper_model()
    model = plant.Model(paper.num, paper.den, "0" * 64, operating_point_rpm=200.0)
    late = dataclasses.replace(model, dead_time_s=0.04)
    g = gains(244409, 114790, 41133)
    q23 = (g.kp_q23, g.ki_q23, g.kd_q23)
    m0, s0 = trial.predict(model, g, q23, 200.0, 210.0, 3.0)
    m1, s1 = trial.predict(late, g, q23, 200.0, 210.0, 3.0)
    assert m1["phase_margin_deg"] < m0["phase_margin_deg"] - 5
    assert s1["overshoot_percent"] > s0["overshoot_percent"] + 2  # less damped behind it


def test_the_verdict_is_for_its_own_trial_and_a_refused_one_is_one_line():
    """keep carries the connection id the trial's ACK gave, not a fresh one from a ping (the
    fake board's ping says 1), and the board's `stale` NAK (it rested, or another trial
    began, since) is one HostError naming the trial and the verdict."""
    from firmware import protocol_host as p
    from host.board.link import Link
    from host.errors import HostError
    from tests.fakeport import FakePort, board

    def answer(ftype, seq, values):
        if ftype == p.T_KEEP and values[1] != 0x1234:  # the trial running is 0x1234's
            return [(0.0, p.pack_nak(ftype, seq, p.E_STALE, 1))]
        return board(ftype, seq, values)

    port = FakePort(answer)
    with Link("fake", ser=port, timeout_s=0.1, retries=2, heartbeat_s=None) as lnk:
        trial.verdict_of(lnk, 0x1234, True)
        assert port.written == [(p.T_KEEP, port.written[0][1], (1, 0x1234))]
        try:
            trial.verdict_of(lnk, 0x1233, False)
        except HostError as exc:
            msg = str(exc)
        else:
            raise AssertionError("a stale revert was not reported")
    assert "\n" not in msg and msg.startswith("board on fake refused the revert of the trial "
                                              "it started under connection id 4659"), msg
