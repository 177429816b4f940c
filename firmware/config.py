"""The firmware's settings and the output limits they set: what the host imports of the board.

`Config` holds every setting `App` runs with; the host's tuner simulates the loop with the same
values and the same integer limits (`duty_limits_q27`).  Plain Python, no hardware.
"""

from firmware.fixedpoint import DUTY_ONE, MS_US
from firmware.pid import period_us


class Config:
    """Application settings; `Config(rate_hz=500, ...)` overrides the defaults below."""

    rate_hz = 200
    d_filter_hz = 20
    slew_rpm_per_s = 0  # Pid setpoint slew (0: none, as the tuner's step tests assume)
    pole_pairs = 23
    hall_n_avg = 6
    hall_timeout_us = 250_000
    hall_min_edge_us = 100
    duty_max_pct = 95  # output limit of the Pid and of every mode
    duty_slew_pct_per_s = 1000  # 0 -> full duty in 100 ms at most; 0 itself is always at once
    setpoint_max_rpm = 450  # setpoints (with excitation) above this are refused
    overspeed_rpm = 500  # duty cut above this ...
    overspeed_release_rpm = 450  # ... until the speed is back below this
    stall_duty_pct = 20  # stall: rpm 0 for stall_ms while the duty is at least this
    stall_ms = 1000
    comm_timeout_ms = 2000  # host silence: a held setpoint ramps to 0, a test ends at once
    comm_ramp_rpm_per_s = 100
    trial_osc_ms = 3000  # a gain trial reverts on a limit cycle of 3 periods within this
    relay_cycles = 10  # after the start transient: Pu to a tenth of a control period
    relay_timeout_ms = 60_000  # the transient's 4 cycles and relay_cycles, at Pu up to ~4 s
    relay_limit_rpm = 150  # relay aborted when |setpoint - rpm| exceeds this
    test_max_s = 300  # a step, PRBS or chirp longer than this is refused (docs/safety.md)
    telemetry_slots = 16  # power of two
    # kp 0.002 duty/rpm, ki 0.0015 duty/(rpm s), kd 0: slow but stable on every plant here (gain
    # margin >= 20 dB on the bench motor and on the paper's G(s), whose lightly damped poles
    # made ki 0.004 oscillate); they hold a speed for `host excite`. Tuned gains replace them.
    default_gains_q23 = (16777, 12583, 0)

    def __init__(self, **overrides):
        for name in overrides:
            if not hasattr(Config, name):
                raise ValueError("unknown config " + name)
            setattr(self, name, overrides[name])


def per_step(per_s, unit, period):
    """A rate per second in `unit`s -> per control step of `period` us, rounded, at least 1."""
    return max(1, (per_s * unit * period + 500_000) // 1_000_000)


def ms_steps(ms, period):
    """A time in ms -> whole control steps of `period` us (rounded down)."""
    return ms * MS_US // period


def duty_limits_q27(duty_max_pct, duty_slew_pct_per_s, rate_hz):
    """(duty_max_q27, duty_slew_q27 per step): the output limit of the Pid and the failsafe,
    and the failsafe's duty slew, as `App` runs them; the host's tuner simulates these."""
    return (DUTY_ONE * duty_max_pct // 100,
            per_step(duty_slew_pct_per_s, DUTY_ONE // 100, period_us(rate_hz)))
