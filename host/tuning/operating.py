"""The loop in steady state at an operating point: what the board has after holding a speed for
long (the plant at the equilibrium of its duty, every measurement at that speed)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from firmware.fixedpoint import DUTY_ONE, RPM_ONE
from firmware.fixedpoint_host import duty_to_q27
from host import jit
from host.tuning import kernels
from host.tuning.discrete import DiscretePlant
from host.tuning.loopconfig import LoopConfig

_DUTY_LSB = 1.0 / DUTY_ONE


@dataclass(frozen=True)
class OperatingPoint:
    """The loop in steady state at ``rpm``: what the board has after holding it for long.

    ``x`` is the plant's state (the equilibrium of ``duty_q27``), ``rpm_q4`` the measurement
    (every pending one), ``duty_q27`` the applied duty and the Pid's integral.
    """

    rpm: float
    x: np.ndarray
    rpm_q4: int
    duty_q27: int


def operating_point(plant: DiscretePlant, config: LoopConfig, rpm: float) -> OperatingPoint:
    """The steady state at ``rpm`` (0: at rest): duty u0 = rpm / DC gain, the plant at its
    equilibrium.  ValueError if the model has no positive DC gain or u0 is outside the duty
    limits (the loop could not hold ``rpm``)."""
    if rpm == 0:
        return OperatingPoint(0.0, np.zeros(plant.order), 0, 0)
    x_per_duty = _equilibrium_per_duty(plant)
    dc_rpm_per_duty = float(plant.c[0] @ x_per_duty)
    if not (math.isfinite(dc_rpm_per_duty) and dc_rpm_per_duty > 0):
        raise ValueError(f"the model's DC gain is {dc_rpm_per_duty:.4g} rpm/duty: "
                         f"no steady state at {rpm:g} rpm")
    duty_q27 = duty_to_q27(rpm / dc_rpm_per_duty)
    lo, hi = config.out_min_q27, config.out_max_q27
    if not lo <= duty_q27 <= hi:
        raise ValueError(f"holding {rpm:g} rpm needs duty {duty_q27 / DUTY_ONE:.3f} "
                         f"(DC gain {dc_rpm_per_duty:.4g} rpm/duty), outside the loop's "
                         f"{lo / DUTY_ONE:.3g}..{hi / DUTY_ONE:.3g}")
    x = x_per_duty * (duty_q27 * _DUTY_LSB)
    rpm_q4 = int(jit.plain(kernels.quantise_q4)(float(plant.c[0] @ x) * RPM_ONE))
    return OperatingPoint(float(rpm), x, rpm_q4, duty_q27)


def dc_gain(plant: DiscretePlant) -> float:
    """The plant's steady-state rpm per unit duty (inf or nan for a pole at z = 1)."""
    return float(plant.c[0] @ _equilibrium_per_duty(plant))


def _equilibrium_per_duty(plant: DiscretePlant) -> np.ndarray:
    """x = (I - A)^-1 B: the steady state per unit duty (inf where A has a pole at 1)."""
    try:
        return np.linalg.solve(np.eye(plant.order) - plant.a, plant.b[:, 0])
    except np.linalg.LinAlgError:
        return np.full(plant.order, math.inf)
