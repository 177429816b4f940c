"""host tune's ride objective, judged by an evaluator that is not the tuner's code.

Four held-out plants (issue 16: duty -> rpm, DC gain 400, operating point 200 rpm at duty
0.5): a first order with 20 ms dead time, a third order (2, 0.15, 0.05 s), a non-minimum-phase
second order, a lightly damped pair.  None was used to choose the ride's weights.  The
evaluator runs `firmware.pid.Pid` and `firmware.failsafe.Failsafe` in a plain loop on a
plant that scipy discretises, with the measurement quantised to rpm_q4 and one sample
old, and takes Ms from python-control's frequency response of the discrete loop, and the duty
noise from tests/evaluator.py (python-control's H2 norm of C/(1+L), shared with neither).

A rule set is compared when it meets the hard limits on the evaluator: Ms and the duty noise
(a set above the noise limit buys its hill with a chattering duty; the tuner neither chooses
it nor takes it as its reference).  On these four plants no SIMC/AMIGO set with Ms at or
below the limit is above the noise limit; on the road's model every one is
(tests/cli/test_tune_road.py).
"""

import json
import math

import control
import numpy as np
import pytest
from scipy import signal

from firmware.config import Config, duty_limits_q27
from firmware.failsafe import Failsafe
from firmware.fixedpoint import DUTY_ONE, GAIN_Q, RPM_MAX_Q4
from firmware.pid import Pid, coefficients, period_us
from host.cli import main
from host.files import modelfile
from host.tuning import limits

RATE_HZ = 200
DT = 1.0 / RATE_HZ
R0, R1, HILL = 200.0, 210.0, -0.05
HORIZON_S = 10.0
MAX_MS = 1.7
MAX_DUTY_NOISE = limits.MAX_DUTY_NOISE
BASELINES = ("simc-pi", "simc-pid", "amigo-pi", "amigo-pid")


def _poly(*factors):
    out = np.array([1.0])
    for f in factors:
        out = np.polymul(out, f)
    return out


def _dc400(num, den):
    num = np.asarray(num, float)
    return num * 400.0 / (num[-1] / den[-1]), np.asarray(den, float)


W0, ZETA = 15.0, 0.15
PLANTS = {  # name: (num, den, dead time s)
    "first-order-dead-time": (*_dc400([1.0], [0.5, 1.0]), 0.02),
    "third-order": (*_dc400([1.0], _poly([2, 1], [0.15, 1], [0.05, 1])), 0.0),
    "non-minimum-phase": (*_dc400([-0.08, 1.0], _poly([0.4, 1], [0.1, 1])), 0.0),
    "lightly-damped": (*_dc400([W0 * W0], [1.0, 2 * ZETA * W0, W0 * W0]), 0.0),
}


def _write_model(path, num, den, dead_time_s):
    num, den = np.asarray(num) / den[0], np.asarray(den) / den[0]
    m = modelfile.Model(tuple(float(v) for v in num), tuple(float(v) for v in den),
                        float(RATE_HZ), 0.5, R0, 99.0, 99.0)
    doc = modelfile.to_dict(m)
    doc["dead_time_s"] = dead_time_s
    path.write_text(json.dumps(doc))


class Board:
    """The board's speed loop written plainly, independent of host.tuning.closedloop/discrete."""

    def __init__(self, num, den, dead_time_s, gains_q23, loop_delay=1):
        a, b, c, _ = signal.tf2ss(num, den)
        self.a, self.b, self.c, *_ = signal.cont2discrete((a, b, c, 0), DT, method="zoh")
        self.dead = int(round(dead_time_s * RATE_HZ))
        self.loop_delay = loop_delay
        self.gains = gains_q23
        self.k = float(np.polyval(num, 0) / np.polyval(den, 0))
        cfg = Config()
        self.duty_max, self.slew = duty_limits_q27(cfg.duty_max_pct, cfg.duty_slew_pct_per_s,
                                                   RATE_HZ)

    def run(self, setpoint_rpm, load_duty, seconds=HORIZON_S):
        """Measured speeds (rpm, as rpm_q4 / 16) from steady R0 at its duty."""
        u0 = R0 / self.k
        duty0 = int(round(u0 * DUTY_ONE))
        pid = Pid(rate_hz=RATE_HZ, d_filter_hz=Config.d_filter_hz, out_max_q27=self.duty_max)
        pid.set_gains(*self.gains)
        x = np.linalg.solve(np.eye(len(self.a)) - self.a, self.b[:, 0]) * (duty0 / DUTY_ONE)
        y0 = int(np.rint(16 * float(self.c[0] @ x)))
        pid.reset(y0, duty0)
        fs = Failsafe(period_us(RATE_HZ), self.duty_max, self.slew, RPM_MAX_Q4, RPM_MAX_Q4,
                      DUTY_ONE, 1, 1)
        fs.duty_q27 = duty0
        meas = [y0] * self.loop_delay
        at_plant = [duty0 / DUTY_ONE] * self.dead
        out, sp = [], int(round(setpoint_rpm * 16))
        for _ in range(int(seconds * RATE_HZ)):
            y = int(np.rint(16 * float(self.c[0] @ x)))
            out.append(y / 16)
            meas.append(y)
            duty = fs.output(pid.step(sp, meas.pop(0)), 0) / DUTY_ONE + load_duty
            at_plant.append(duty)
            x = self.a @ x + self.b[:, 0] * at_plant.pop(0)
        return np.array(out)

    def step(self):
        """ITAE of e/r (s^2), settled (inside +-2 % from some time on, to the end)."""
        y = self.run(R1, 0.0)
        e = (R1 - y) / (R1 - R0)
        t = np.arange(len(y)) * DT
        outside = np.nonzero(np.abs(e) > 0.02)[0]
        settled = outside.size == 0 or outside[-1] < len(y) - 1
        return float(np.sum(t * np.abs(e)) * DT), settled and abs(e[-1]) <= 0.02

    def hill_iae(self):
        y = self.run(R0, HILL)
        return float(np.sum(np.abs(y - y[0])) * DT)

    def ms(self):
        kp, ki_step, ki_shift, pole, kd_step = coefficients(*self.gains, RATE_HZ,
                                                            Config.d_filter_hz)
        kp, ki = kp / 2**GAIN_Q, ki_step / 2 ** (GAIN_Q + ki_shift)
        b, a = kd_step / 2**GAIN_Q, pole / 2**14
        ctl = (control.tf([kp], [1], DT) + control.tf([ki], [1, -1], DT)
               + control.tf([b, -b], [1, -a], DT))
        g = control.c2d(control.tf(self.num_den[0], self.num_den[1]), DT, "zoh")
        delay = control.tf([1], [1] + [0] * (self.loop_delay + self.dead), DT)
        w = np.linspace(1e-3, math.pi / DT * 0.9999, 30000)
        loop = (ctl * g * delay)(np.exp(1j * w * DT))
        return float(np.max(1 / np.abs(1 + loop)))


def _board(num, den, dead, row):
    b = Board(num, den, dead, (row["kp_q23"], row["ki_q23"], row["kd_q23"]))
    b.num_den = (num, den)
    return b


def _duty_noise(num, den, dead, q23, noise_rpm):
    """The evaluator's duty noise std of the q23 gains ``q23`` (kp, ki, kd order)."""
    from tests.evaluator import evaluate

    kp, ki, kd = (q / 2**GAIN_Q for q in q23)
    return evaluate(num, den, dead_time_s=dead, kp=kp, ki=ki, kd=kd, noise_rpm=noise_rpm,
                    horizon_s=0.05)["duty_noise_std"]


def _q23(row):
    return {f"{k}_q23": int(round(row[k] * 2**GAIN_Q)) for k in ("kp", "ki", "kd")}


@pytest.mark.parametrize("name", list(PLANTS))
def test_ride_gains_beat_every_qualifying_textbook_set_on_the_step_and_the_hill(
        name, tmp_path, capsys):
    num, den, dead = PLANTS[name]
    path = tmp_path / "model.json"
    _write_model(path, num, den, dead)
    assert main(["tune", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["objective"]["name"] == "ride" and doc["objective"]["plant_delay_samples"] == (
        round(dead * RATE_HZ))
    chosen = _board(num, den, dead, doc)
    itae, settled = chosen.step()
    hill = chosen.hill_iae()
    ms = chosen.ms()
    noise_rpm = doc["objective"]["noise_rpm"]
    noise = _duty_noise(num, den, dead, chosen.gains, noise_rpm)
    assert settled, name
    assert ms <= MAX_MS * 1.002, (name, ms)
    assert noise <= MAX_DUTY_NOISE * 1.002, (name, noise)
    row = doc["methods"][doc["method"]]  # the tuner's predictions are the evaluator's figures
    assert row["itae"] == pytest.approx(itae, rel=0.01) and row["ms"] == pytest.approx(
        ms, rel=0.005)
    assert row["hill_iae_rpm_s"] == pytest.approx(hill, rel=0.01)
    assert row["duty_noise"] == pytest.approx(noise, rel=0.01)
    beaten, noisy = 0, []
    for rule in BASELINES:
        base = _board(num, den, dead, _q23(doc["methods"][rule]))
        if base.ms() > MAX_MS:
            continue
        if _duty_noise(num, den, dead, base.gains, noise_rpm) > MAX_DUTY_NOISE:
            noisy.append(rule)  # misses a hard limit: not a set the ride must beat
            continue
        b_itae, _ = base.step()
        b_hill = base.hill_iae()
        assert itae <= b_itae * 1.001, (name, rule, itae, b_itae)
        assert hill <= b_hill * 1.001, (name, rule, hill, b_hill)
        beaten += 1
    # a comparison, not a vacuous pass: the rules' FOPDT/SOPDT reductions miss the lightly
    # damped pair's resonance and their sets do not qualify there (unstable, Ms inf)
    assert beaten >= (0 if name == "lightly-damped" else 1), name
    assert not noisy, (name, noisy)  # here every set with Ms at or below the limit is compared
