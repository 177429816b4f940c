"""How the board runs its speed loop (`LoopConfig`: rate, filter, delay, duty limit and slew,
the firmware's defaults) and N gain sets as the firmware's per-step integers (`SwarmGains`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from firmware.config import Config as FirmwareConfig
from firmware.config import duty_limits_q27
from firmware.failsafe import Failsafe
from firmware.fixedpoint import DUTY_ONE, GAIN_Q, RPM_MAX_Q4
from firmware.pid import POLE_Q, Pid, period_us, step_coefficients
from host.tuning.discrete import ControllerTf


@dataclass(frozen=True)
class LoopConfig:
    """How the board runs the loop: rate, derivative filter, delay, duty limit and slew.

    The defaults are the firmware's (`firmware.config.Config`), in its units; ``delay_samples``
    is the loop's delay (see the module docstring); ``out_min_q27`` the Pid's lower output
    limit (0 on the board).
    """

    rate_hz: int = FirmwareConfig.rate_hz
    d_filter_hz: int = FirmwareConfig.d_filter_hz
    delay_samples: int = 1
    out_min_q27: int = 0
    duty_max_pct: int = FirmwareConfig.duty_max_pct
    duty_slew_pct_per_s: int = FirmwareConfig.duty_slew_pct_per_s
    slew_rpm_per_s: int = FirmwareConfig.slew_rpm_per_s

    @property
    def out_max_q27(self) -> int:
        """The duty limit (the Pid's upper output limit and the failsafe's) in duty_q27."""
        return self._duty_limits()[0]

    @property
    def duty_slew_q27(self) -> int:
        """The applied duty's largest change per control step, in duty_q27."""
        return self._duty_limits()[1]

    def _duty_limits(self) -> tuple[int, int]:
        return duty_limits_q27(self.duty_max_pct, self.duty_slew_pct_per_s, self.rate_hz)

    def firmware_pid(self) -> Pid:
        """A `firmware.pid.Pid` configured like this loop (validates the settings)."""
        if self.delay_samples < 0:
            raise ValueError("delay_samples must be >= 0")
        return Pid(rate_hz=self.rate_hz, d_filter_hz=self.d_filter_hz,
                   slew_rpm_per_s=self.slew_rpm_per_s, out_min_q27=self.out_min_q27,
                   out_max_q27=self.out_max_q27)

    def firmware_output(self) -> Failsafe:
        """A `firmware.failsafe.Failsafe` whose ``output(duty, 0)`` is this loop's output
        stage (validates the limit and slew; its checks are not used)."""
        return Failsafe(period_us(self.rate_hz), self.out_max_q27, self.duty_slew_q27,
                        RPM_MAX_Q4, RPM_MAX_Q4, DUTY_ONE, 1, 1)

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz


@dataclass(frozen=True)
class SwarmGains:
    """The firmware's per-step integers for N gain sets (int64 arrays of shape (N,))."""

    kp_q23: np.ndarray
    ki_q23: np.ndarray
    kd_q23: np.ndarray
    kp: np.ndarray
    ki_step: np.ndarray
    ki_shift: np.ndarray
    ki_round: np.ndarray
    pole_q14: int
    kd_step: np.ndarray
    e_lim_p: np.ndarray
    e_lim_i: np.ndarray
    dy_lim: np.ndarray

    @property
    def size(self) -> int:
        return self.kp.size

    def controller_tf(self) -> ControllerTf:
        """The same coefficients as floats in physical units, for linear analysis."""
        return ControllerTf(kp=self.kp / 2.0**GAIN_Q,
                            ki_dt=self.ki_step / 2.0 ** (GAIN_Q + self.ki_shift),
                            b=self.kd_step / 2.0**GAIN_Q, a=self.pole_q14 / 2.0**POLE_Q)

    def packed(self) -> np.ndarray:
        """The kernel's layout: ``kernels.COEFS`` int64 per candidate, candidate after candidate."""
        cols = (self.kp, self.ki_step, self.ki_shift, self.ki_round, self.kd_step,
                self.e_lim_p, self.e_lim_i, self.dy_lim)
        return np.ascontiguousarray(np.stack(cols, axis=1), dtype=np.int64).ravel()


def swarm_gains(kp_q23, ki_q23, kd_q23, config: LoopConfig) -> SwarmGains:
    """Per-step integers for each gain set, from `firmware.pid.step_coefficients`.

    Raises ValueError (from the firmware) for a gain set the board would refuse.
    """
    kp_q23, ki_q23, kd_q23 = (np.atleast_1d(np.asarray(g, dtype=np.int64)).tolist()
                              for g in (kp_q23, ki_q23, kd_q23))  # Python ints: faster here
    rate_hz, d_filter_hz = config.rate_hz, config.d_filter_hz
    rows = [step_coefficients(p, i, d, rate_hz, d_filter_hz)
            for p, i, d in zip(kp_q23, ki_q23, kd_q23, strict=True)]
    cols = np.array(rows, dtype=np.int64).reshape(len(rows), 12).T.copy()
    return SwarmGains(*cols[:7], pole_q14=int(cols[7][0]), kd_step=cols[8], e_lim_p=cols[9],
                      e_lim_i=cols[10], dy_lim=cols[11])


def from_gains(gains) -> LoopConfig:
    """The loop a gains file (`host.files.gainsfile.Gains`) was tuned for: its rate and filter,
    its duty limit and slew where it records them (else the firmware's defaults)."""
    extra = {k: v for k, v in (("duty_max_pct", gains.duty_max_pct),
                               ("duty_slew_pct_per_s", gains.duty_slew_pct_per_s)) if v}
    return LoopConfig(rate_hz=gains.rate_hz, d_filter_hz=gains.d_filter_hz, **extra)
