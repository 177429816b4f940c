"""The fixed-point scales shared by the firmware, the wire format and the host.

One definition of each scale (the float conversions, host-only, are in
firmware/fixedpoint_host.py).  Every quantity the control core handles is an integer ``x_qN``
meaning ``x / 2**N`` in the unit its name carries:

    rpm_q4      rpm                  1/16 rpm resolution, |rpm| < 2048
    duty_q27    duty fraction (0..1) 2**27 is full duty
    kp_q23      duty per rpm
    ki_q23      duty per (rpm * s)
    kd_q23      duty * s per rpm

The products that combine them (gain * rpm error) land directly in duty_q27:
q23 + q4 = q27.  docs/firmware.md derives why every intermediate stays inside
the +-2**30 small-int range of 32-bit MicroPython.
"""

try:
    from micropython import const
except ImportError:  # CPython: const is the identity

    def const(x):
        return x


_RPM_Q = const(4)  # rpm_q4
_DUTY_Q = const(27)  # duty_q27
GAIN_Q = const(23)

RPM_ONE = const(16)  # 1 rpm in rpm_q4
DUTY_ONE = const(134217728)  # 1 << _DUTY_Q: full duty in duty_q27
RPM_MAX_Q4 = const(32767)  # |rpm| < 2048 rpm: fits an int16 on the wire
DUTY_AMP_SHIFT = const(12)  # an excitation's amplitude, duty x 2**15 -> duty_q27
MS_US = const(1000)  # 1 ms in us

# Documented gain ranges (physical units); the PID refuses gains outside them.
KP_MAX = const(64)  # duty / rpm
KI_MAX = const(32)  # duty / (rpm s)
KD_MAX = const(1)  # duty s / rpm

# Control rate: the period must be a whole number of microseconds.
RATE_MIN_HZ = const(50)
RATE_MAX_HZ = const(1000)


def q27_to_u16(duty_q27):
    """duty_q27 -> PWM duty_u16 (0..65535), clamped: 1.0 maps to 65535."""
    d = (duty_q27 + 1024) >> 11
    if d < 0:
        return 0
    if d > 65535:
        return 65535
    return d
