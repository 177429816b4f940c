"""Time and heap cost of one control step, run inside MicroPython by bench_control.

Prints one line ``@@bench <name> <us_per_step> <bytes_per_step>`` per case.
"""

import gc
import time

from firmware.fixedpoint_host import gain_to_q23, rpm_to_q4
from firmware.hall import FORWARD_SEQUENCE, HallRpm
from firmware.pid import Pid
from float_pid import FloatPid

_STEPS = 20000  # timed, with the collector running as it would on the board
_ALLOC_STEPS = 1000  # counted, with the collector off so no byte goes unseen


def _measure(name, step):
    gc.collect()
    gc.disable()
    a0 = gc.mem_alloc()
    for k in range(_ALLOC_STEPS):
        step(k)
    a1 = gc.mem_alloc()
    gc.enable()
    gc.collect()
    t0 = time.ticks_us()
    for k in range(_STEPS):
        step(k)
    t1 = time.ticks_us()
    print("@@bench", name, time.ticks_diff(t1, t0) / _STEPS, (a1 - a0) / _ALLOC_STEPS)


def main():
    pid = Pid(rate_hz=200, d_filter_hz=20)
    pid.set_gains(gain_to_q23(0.004), gain_to_q23(0.02), gain_to_q23(0.0002))
    sp = rpm_to_q4(250)
    ys = [rpm_to_q4(200 + (k % 97)) for k in range(256)]

    def fixed(k):
        pid.step(sp, ys[k & 255])

    dt_s, tf_s = 1 / 200, 0.008  # the fixed-point PID's rate and its 20 Hz filter
    fpid = FloatPid(0.004, 0.02 * dt_s, tf_s / (tf_s + dt_s), 0.0002 / (tf_s + dt_s))
    yf = [200.0 + (k % 97) for k in range(256)]

    def floating(k):
        fpid.step(250.0, yf[k & 255])

    hall = HallRpm()

    def hall_step(k):  # one edge and one update: 200 edges/s per 200 Hz step is ~87 rpm
        t = k * 5000 & 0x3FFFFFFF
        hall.edge(t, FORWARD_SEQUENCE[k % 6])
        hall.update(t + 2500 & 0x3FFFFFFF)

    _measure("pid_fixed", fixed)
    _measure("pid_float", floating)
    _measure("hall_edge_and_update", hall_step)


main()
