"""Turn a stream of telemetry frames into rows: unwrap time stamps, count lost frames, see resets.

A frame carries an 8-bit sequence number and the low 16 bits of the board's µs clock.  Between
two frames that arrive, the number of frames sent is the sequence gap, taken modulo 256 and made
unambiguous by the host's arrival times; the time elapsed is that gap times the nominal frame
period plus the (small) deviation the 16-bit stamps show.  A deviation beyond the tolerance, or a
boot frame, is a discontinuity: the board reset or its clock jumped.
"""

from __future__ import annotations

from typing import NamedTuple

from firmware import protocol_host as protocol
from firmware.fixedpoint import RPM_ONE


class Row(NamedTuple):
    t_s: float
    seq: int
    setpoint_rpm: float
    rpm: float
    duty: float
    p_duty: float
    i_duty: float
    d_duty: float
    faults: int
    lost_before: int


class Discontinuity(Exception):
    """The stream cannot be continued: the board reset or its time stamps jumped."""


def decode(ftype: int, payload: bytes) -> tuple[int, float, float, float, int, tuple]:
    """A telemetry payload -> (t_us16, setpoint_rpm, rpm, duty, faults, (p, i, d) duty)."""
    fields = protocol.unpack(protocol.MESSAGE[ftype][0], payload)
    t16, sp_q4, rpm_q4, duty_faults = fields[:4]
    duty, faults = protocol.telemetry_duty(duty_faults)
    pid = (float("nan"),) * 3
    if ftype == protocol.T_TELEM_EXT:
        faults = fields[4]
        pid = tuple(v / 4096 for v in fields[5:8])
    return t16, sp_q4 / RPM_ONE, rpm_q4 / RPM_ONE, duty, faults, pid


class Tracker:
    """Sequence and time bookkeeping for one telemetry stream at a known nominal frame period."""

    def __init__(self, frame_period_us: float, tolerance_us: float | None = None):
        self.period_us = frame_period_us
        # half a period catches a skipped frame's worth of drift; never below 2 ms of jitter
        default = max(frame_period_us / 2, 2000.0)
        self.tolerance_us = min(tolerance_us or default, 30000.0)
        self.frames = 0
        self.lost = 0
        self._last: tuple[int, int, float] | None = None  # seq, t16, rx_s
        self._t_us = 0.0

    def update(self, seq: int, t16: int, rx_s: float) -> tuple[float, int]:
        """(t_s since the first frame, frames lost just before this one); Discontinuity if none."""
        if self._last is None:
            self._last = (seq, t16, rx_s)
            self.frames = 1
            return 0.0, 0
        last_seq, last_t16, last_rx = self._last
        gap, deviation_us = self._gap(seq - last_seq, t16 - last_t16, rx_s - last_rx)
        self._t_us += gap * self.period_us + deviation_us
        self._last = (seq, t16, rx_s)
        self.frames += 1
        self.lost += gap - 1
        return self._t_us / 1e6, gap - 1

    def _gap(self, seq_delta: int, t16_delta: int, rx_delta_s: float) -> tuple[int, float]:
        """(frames sent since the last one, µs deviation from the nominal period times that).

        The gap is seq_delta mod 256 plus whole wraps: each candidate wrap count must fit the
        16-bit stamps within the tolerance, and of those the one nearest the arrival times wins
        (arrival times alone would mistake a host stall for lost frames).
        """
        base = seq_delta % 256 or 256  # the same seq again: a whole wrap went missing
        wraps_rx = (rx_delta_s * 1e6 / self.period_us - base) / 256
        best: tuple[float, int, float] | None = None
        for wraps in range(max(0, round(wraps_rx)) + 2):
            gap = base + 256 * wraps
            expected_us = gap * self.period_us
            deviation_us = (t16_delta - expected_us + 32768) % 65536 - 32768
            if abs(deviation_us) > self.tolerance_us or expected_us + deviation_us <= 0:
                continue
            score = abs(wraps - wraps_rx)
            if best is None or score < best[0]:
                best = (score, gap, deviation_us)
        if best is None:
            raise Discontinuity(f"time stamps do not match the sequence numbers after frame "
                                f"{self.frames} (board reset or clock jump?)")
        return best[1], best[2]
