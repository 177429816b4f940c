"""The fixed-point scales as the host uses them: all of `firmware.fixedpoint`, and the float
conversions only the host (and the tests, under MicroPython too) runs.

The board never converts a float: `host flash` does not copy this file (host/board/flash.py
HOST_ONLY) and firmware/manifest.py does not freeze it (docs/firmware.md, "RAM"). Host code
imports this module in place of `firmware.fixedpoint`.
"""

from firmware.fixedpoint import *  # noqa: F403  (re-exported: one import for the host)
from firmware.fixedpoint import DUTY_ONE, GAIN_Q, RPM_ONE


def rpm_to_q4(rpm):
    """rpm (float) -> rpm_q4, rounded to nearest."""
    return int(round(rpm * RPM_ONE))


def q4_to_rpm(rpm_q4):
    return rpm_q4 / RPM_ONE


def gain_to_q23(gain):
    """A gain in physical units (firmware.fixedpoint's docstring) -> its q23 integer."""
    return int(round(gain * (1 << GAIN_Q)))


def q23_to_gain(gain_q23):
    return gain_q23 / (1 << GAIN_Q)


def duty_to_q27(duty):
    return int(round(duty * DUTY_ONE))


def q27_to_duty(duty_q27):
    return duty_q27 / DUTY_ONE
