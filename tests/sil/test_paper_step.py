"""The small step on the emulator's paper plant, measured with `host step` as the demo does and
predicted by the tuner's loop on the paper's true G(s) (scaled as hil_sim.plants does).

The paper plant's loop has a slow mode (its -0.10 s^-1 pole, nearly cancelled by a zero): a step
started after a 1 s settle inside a band carries the creep of that mode in its figures (the 9x
ITAE miss of docs/paper-reproduction.md); `host step --from-rpm` now waits until the mean holds
R0 to 0.1 % of the step without drifting, and the prediction holds.  ~25 s.

Within what the board can read: settled, the loop's speed reading dithers between two 1/16 rpm
quanta of the hall estimate, and which one it sits on for most of the horizon depends on where
the true speed lies between them (the integral's slow creep: the run's start), while the model's
reading, the rounded true speed, settles on the setpoint.  One quantum held over the horizon
costs (1/16)/r T^2/2 = 0.0125 s^2 of ITAE here, a third of a good step's: runs that start a
quantum high (start_rpm 200.0625) measured 0.039-0.045 against 0.031 predicted, every extra
0.008 of them from the rows a quantum off after settling.  So the ITAE is compared to within
25 % plus that quantum (`QUANTUM_ITAE`).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hosttools import gains, host, sim

from hil_sim import plants
from host.files import gainsfile
from host.tuning import discrete, engine, loopconfig

SPEED = 4  # simulated seconds per wall second (the host's heartbeat allows ~6)
# firefly gains tuned by `make demo PLANT=paper` for its 200 -> 210 rpm step (q23)
KP_Q23, KI_Q23, KD_Q23 = 244409, 114790, 41133
R0, R1, SECONDS = 200.0, 210.0, 2.0
QUANTUM_ITAE = (1 / 16) / (R1 - R0) * SECONDS**2 / 2  # one rpm_q4 quantum off, whole horizon


def _predicted() -> dict:
    scale = plants.PAPER_U_FS * plants.PAPER_Y_FS_RPM
    plant = discrete.discretise(np.array(plants.PAPER_NUM) * scale, plants.PAPER_DEN, 200)
    problem = engine.Problem(plant, loopconfig.LoopConfig(), R1, SECONDS, from_rpm=R0)
    q = np.array([[KP_Q23, KI_Q23, KD_Q23]]) / 2**23
    return engine.evaluate(problem, q).metrics.row(0)


@pytest.fixture(scope="module")
def measured(tmp_path_factory):
    out = tmp_path_factory.mktemp("paper")
    path = str(out / "gains.json")
    gainsfile.write(path, gains(KP_Q23, KI_Q23, KD_Q23, gm_db=17.7, pm_deg=50.4))
    steps = {}
    with sim("--plant", "paper", "--fresh", "--speed", str(SPEED)) as port:
        pushed = host("push", port, path)
        assert pushed.returncode == 0, pushed.stderr
        step = ("step", port, "--from-rpm", str(R0), "--rpm", str(R1), "--seconds",
                str(SECONDS), "--json")
        # the old wait: 1 s inside a 2 rpm band, the mean anywhere in it
        for name, extra in (("band only", ("--settle-s", "1", "--steady-rpm", "2")),
                            ("default", ()), ("default again", ())):
            r = host(*step, *extra, "-o", str(out / f"{len(steps)}.csv"), timeout=120)
            assert r.returncode == 0, r.stderr
            steps[name] = json.loads(r.stdout)
    return steps


def test_from_steady_state_the_measured_step_is_the_predicted_one(measured):
    predicted = _predicted()  # 4.4 % overshoot, ITAE 0.031 when written
    for name in ("default", "default again"):
        got = measured[name]
        assert abs(got["start_rpm"] - R0) <= 1 / 16, name
        assert got["overshoot_percent"] == pytest.approx(predicted["overshoot_percent"],
                                                         abs=1.5), name
        assert abs(got["itae"] - predicted["itae"]) <= 0.25 * predicted["itae"] + QUANTUM_ITAE, (
            name, got["itae"], predicted["itae"])
        assert got["rise_time_s"] == pytest.approx(predicted["rise_time_s"], abs=0.03), name


def test_a_band_alone_starts_the_step_in_the_creep(measured):
    predicted, got = _predicted(), measured["band only"]
    assert got["itae"] > 1.3 * predicted["itae"]
