"""The plant a tuning run is set on: the model as tuning sees it and the tuning problem built on
it (operating point, the ride's step, hill and noise), every input checked."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware.fixedpoint import DUTY_ONE
from host.errors import HostError
from host.tuning import discrete, engine, limits, operating

RIDE_STEP = 0.05  # the ride's small step: 5 % of the operating point's speed
EDGE_JITTER_US = 20.0  # a hall stamp's error (std, us) by default: host tune's --edge-jitter-us


@dataclass(frozen=True)
class Model:
    """What tuning needs from model.json: the continuous plant, its operating point's speed
    (rpm; 0 when not known), its dead time (s) and the file's hash."""

    num: np.ndarray
    den: np.ndarray
    sha256: str
    operating_point_rpm: float = 0.0
    dead_time_s: float = 0.0
    gate_refusal: str | None = None  #: why identify's fit gate failed (None: it passed)


def ride(model: Model, hill_duty, noise_rpm, pole_pairs, hall_avg, edge_jitter_us,
          from_rpm) -> engine.Ride:
    """The hill and the measurement's noise (the hall estimator's at the operating point)."""
    if not (math.isfinite(hill_duty) and -0.5 <= hill_duty <= 0.5 and hill_duty != 0):
        raise HostError(f"--hill {hill_duty:g}: want a duty step, -0.5..0.5 and not 0")
    return engine.Ride(hill_duty=hill_duty, noise_rpm=measurement_noise_rpm(
        model, noise_rpm, pole_pairs, hall_avg, edge_jitter_us, from_rpm))


def measurement_noise_rpm(model: Model, noise_rpm, pole_pairs, hall_avg, edge_jitter_us,
                          from_rpm) -> float:
    """The speed measurement's noise std (rpm): ``--noise-rpm`` if given, else the hall
    estimator's (`engine.hall_noise_rpm`) at ``from_rpm`` (None or 0: the model's operating
    point); HostError naming the option out of range."""
    if noise_rpm is not None:
        if not (math.isfinite(noise_rpm) and 0 <= noise_rpm <= 100):
            raise HostError(f"--noise-rpm {noise_rpm:g} must be 0..100 rpm")
        return noise_rpm
    rpm = operating_rpm(model) if from_rpm in (None, 0) else from_rpm
    if not (1 <= pole_pairs <= 100 and 1 <= hall_avg <= 48 and math.isfinite(edge_jitter_us)
            and 0 <= edge_jitter_us <= 10_000):
        raise HostError("--pole-pairs must be 1..100, --hall-avg 1..48, --edge-jitter-us "
                        "0..10000")
    return engine.hall_noise_rpm(max(rpm, 1.0), pole_pairs, hall_avg, edge_jitter_us)


def operating_rpm(model: Model) -> float:
    """The model's operating point, else half the speed at full duty."""
    if model.operating_point_rpm > 0:
        return model.operating_point_rpm
    return 0.5 * dc_rpm(model)


def dc_rpm(model: Model) -> float:
    return float(np.polyval(model.num, 0.0) / np.polyval(model.den, 0.0))


def problem(model: Model, objective, setpoint_rpm, horizon_s, config, max_overshoot,
             from_rpm=None, max_ms=limits.MAX_MS, ride: engine.Ride | None = None,
             plant_delay: int = 0) -> engine.Problem:
    """The tuning problem; the plant behind ``plant_delay`` periods of its own dead time."""
    if not (0 < config.duty_max_pct <= 100 and config.duty_slew_pct_per_s > 0):
        raise HostError("--duty-max-pct must be 1..100 and --duty-slew-pct-per-s > 0")
    try:
        config.firmware_pid()
        config.firmware_output()
        plant = discrete.with_input_delay(
            discrete.discretise(model.num, model.den, config.rate_hz), plant_delay)
    except ValueError as exc:
        raise HostError(f"cannot tune: {exc}") from exc
    if not (math.isfinite(horizon_s) and 0 < horizon_s <= 600):
        raise HostError("--horizon must be > 0 and at most 600 s")
    if not (math.isfinite(max_ms) and max_ms > 1):
        raise HostError(f"--max-ms {max_ms:g} must be > 1")
    if from_rpm is None:
        from_rpm = operating_rpm(model) if objective == "ride" else 0.0
    if setpoint_rpm is None:
        setpoint_rpm = (from_rpm * (1 + RIDE_STEP) if objective == "ride" and from_rpm > 0
                        else 0.5 * dc_rpm(model))
    if not (math.isfinite(setpoint_rpm) and 0 < setpoint_rpm < 2000):
        raise HostError(f"setpoint {setpoint_rpm:g} rpm is outside 0 < rpm < 2000 "
                        "(give --setpoint)")
    if not (math.isfinite(from_rpm) and 0 <= from_rpm < 2000 and from_rpm != setpoint_rpm):
        raise HostError(f"--from-rpm {from_rpm:g} must be 0 <= rpm < 2000 and differ from the "
                        f"setpoint {setpoint_rpm:g} rpm")
    problem = engine.Problem(plant, config, setpoint_rpm, horizon_s, objective,
                             engine.Constraints(max_overshoot_percent=max_overshoot), from_rpm,
                             engine.Limits(max_ms=max_ms), ride or engine.Ride())
    try:
        problem.start()
        if objective == "ride":
            hold = problem.from_rpm or problem.setpoint_rpm
            start = operating.operating_point(plant, config, hold)  # the hill's start
            need = start.duty_q27 / DUTY_ONE - problem.ride.hill_duty
            if not 0 <= need <= config.out_max_q27 / DUTY_ONE:
                raise ValueError(f"holding {hold:g} rpm on the hill needs duty {need:.3f}, "
                                 "outside the loop's limits")
    except ValueError as exc:
        raise HostError(f"--from-rpm {from_rpm:g}: {exc}") from exc
    return problem


def predict_step(model: Model, config: dict, q23: tuple[int, int, int], from_rpm: float,
                 horizon_s: float, rpm: float | None = None, hill_duty: float | None = None,
                 accel_limit: float | None = None,
                 noise_rpm: float | None = None) -> tuple[dict, float]:
    """(figures, the model's DC gain) the tuner predicts for a board's gains ``q23`` on its
    loop (``config``: the board's `host.board.motion.board_config`) and ``model``, the dead
    time included: the setpoint step ``from_rpm`` -> ``rpm``, or the hill ``hill_duty`` at
    ``from_rpm``, over ``horizon_s``; with the power stage's current limit ``accel_limit``
    (rpm/s, `host.tuning.closedloop.current_headroom_duty`) when given; with the speed
    measurement's noise ``noise_rpm`` (std, rpm) also ``duty_noise``, the duty's std it
    causes (the tuner's figure, `host.tuning.discrete.duty_noise_gain`).  ValueError if the
    loop cannot be simulated there."""
    from host.tuning import loopconfig

    rate = config["rate_hz"]
    loop = loopconfig.LoopConfig(rate_hz=rate, d_filter_hz=config["d_filter_hz"],
                                 duty_max_pct=config["duty_max_pct"],
                                 duty_slew_pct_per_s=config["duty_slew_pct_per_s"],
                                 slew_rpm_per_s=config["slew_rpm_per_s"])
    gains = np.array([q23], float) / (1 << 23)
    plant = discrete.with_input_delay(discrete.discretise(model.num, model.den, rate),
                                      int(round(model.dead_time_s * rate)))
    k = operating.dc_gain(plant)
    noise = {} if noise_rpm is None else {"duty_noise": _duty_noise(plant, loop, gains,
                                                                      noise_rpm)}
    if hill_duty is None:
        step = engine.Problem(plant, loop, rpm, horizon_s, from_rpm=from_rpm,
                              accel_limit_rpm_per_s=accel_limit)
        row = engine.evaluate(step, gains).metrics.row(0)
        row["steady_state_error_rpm"] = row["steady_state_error"] * (rpm - from_rpm)
        return {**row, **noise}, k
    hill = engine.Problem(plant, loop, from_rpm, horizon_s, from_rpm=from_rpm,
                          ride=engine.Ride(hill_duty=hill_duty),
                          accel_limit_rpm_per_s=accel_limit)
    m, _ = engine.hill(hill, gains)
    return ({"hill_iae_rpm_s": float(m.iae_rpm_s[0]), "hill_max_dev_rpm": float(m.max_dev_rpm[0]),
             "hill_recovery_s": float(m.recovery_s[0]), **noise}, k)


def _duty_noise(plant: discrete.DiscretePlant, loop, gains: np.ndarray,
                noise_rpm: float) -> float:
    """The duty's std from white measurement noise of ``noise_rpm`` on the board's loop, as
    `engine.evaluate` scores it (inf: the loop is unstable)."""
    from host.tuning import loopconfig

    q = engine.quantise(gains)
    sg = loopconfig.swarm_gains(q[:, 0], q[:, 1], q[:, 2], loop)
    gain = float(discrete.duty_noise_gain(plant, sg.controller_tf(), loop.delay_samples)[0])
    return noise_rpm * gain if math.isfinite(gain) else math.inf
