"""A relay test's model: the first order plus dead time through the relay's Nyquist point and
the board's static gain, and the Ziegler–Nichols gains scored on it in the board's loop."""

from __future__ import annotations

import math

import numpy as np

from host.errors import HostError
from host.tuning import discrete, engine, loopconfig, zn

PREDICTION_HORIZON_S = 10.0


def fopdt(static_gain: float, ult: zn.Ultimate) -> tuple[float, float]:
    """(tau_s, dead_time_s) of K e^(-L s) / (tau s + 1) through the relay's Nyquist point."""
    w = ult.w180_rad_s
    kk = static_gain * ult.ku
    if not kk > 1:
        raise HostError(f"static gain {static_gain:.4g} rpm/duty times Ku {ult.ku:.4g} is not "
                        "above 1: the relay point and the steady states disagree")
    tau_s = math.sqrt(kk * kk - 1) / w
    return tau_s, (math.pi - math.atan(w * tau_s)) / w


def predict(static_gain: float, ult: zn.Ultimate, row: zn.ZnGains, rate_hz: int,
            setpoint_rpm: float) -> dict:
    """gains.json's method row: the ZN gains scored on the FOPDT model in the firmware's loop."""
    tau_s, dead_s = fopdt(static_gain, ult)
    dt_s = 1.0 / rate_hz
    # the loop itself has one sample of delay and the hold's half sample
    extra = max(0, round((dead_s - 1.5 * dt_s) / dt_s))
    # the firmware's D filter and duty limits (LoopConfig's defaults are firmware.app.Config's)
    config = loopconfig.LoopConfig(rate_hz=rate_hz, delay_samples=1 + extra)
    problem = engine.Problem(discrete.discretise([static_gain], [tau_s, 1.0], rate_hz), config,
                             setpoint_rpm, PREDICTION_HORIZON_S)
    ev = engine.evaluate(problem, np.array([[row.kp, row.ki, row.kd]]))
    m, mg = ev.metrics.row(0), ev.margins
    if not mg.stable[0]:  # gains.json has no way to say so (-inf would be written as null)
        raise HostError(f"the {row.rule} gains are unstable on the model fitted to the test "
                        f"(tau {tau_s:.3g} s, dead time {dead_s:.3g} s): no gains file written")
    kp, ki, kd = (float(g) for g in ev.gains[0])
    return {"kp": kp, "ki": ki, "kd": kd,
            **{k: m[k] for k in ("rise_time_s", "settling_time_s", "overshoot_percent",
                                 "steady_state_error", "itae", "iae", "peak_duty")},
            "gain_margin_db": float(mg.gain_margin_db[0]),
            "phase_margin_deg": float(mg.phase_margin_deg[0]),
            "model": {"tau_s": tau_s, "dead_time_s": dead_s, "static_gain": static_gain}}
