"""Wait for the motor to settle, and put it back to rest whatever happened.

`Steady` is a capture watch (`host.board.capture`): it ends the stream once the speed has stayed
inside a band for a window of board time, and keeps the mean speed and duty of that window --
the operating point an excitation, a step or a relay test starts from.

A band alone is not steady: a loop with a slow mode (the paper's plant: a pole at -0.10 s^-1
that a zero nearly cancels; a rider's 6 s time constant) creeps inside a 2 rpm band for tens of
seconds, and a step measured from there carries the creep in its figures
(docs/paper-reproduction.md shows how much).  So the window's mean can be held to a tolerance
of its own (``near_tol_rpm``, tighter than the band) and must not drift (``drift_rpm``: the
means of its two halves).
"""

from __future__ import annotations

import math
from collections import deque

from firmware import protocol_host as protocol
from firmware.fixedpoint_host import rpm_to_q4
from host.board import capture
from host.board import link as linkmod
from host.board.telemetry import Row
from host.errors import HostError

STEADY = "steady"
NOISE_SIGMAS = 3.0  # the tolerance is at least this many standard errors of the mean
NOISE_CORRELATION = 10  # rows: 50 ms at 200 Hz, the hall estimator's and loop's memory
# the band is at least this many times the speed's row-to-row noise: a window of a few hundred
# rows of white noise spans ~6 of its standard deviations (a 20 us edge jitter is 0.43 rpm at
# 200 rpm, 2.6 rpm of span: more than the 2 rpm band), while a ramp or a slow swing, whose
# successive rows differ little, is not widened
BAND_SIGMAS = 8.0


class Steady:
    """Watch: 'steady' once, over ``window_s`` of board time, max - min of rpm <= ``band_rpm``
    (widened to ``BAND_SIGMAS`` times the speed's row-to-row noise, `row_noise_rpm`).

    With ``near_rpm`` the window's mean must also be within ``near_tol_rpm`` of it (default
    ``band_rpm``; standstill: ``near_rpm=0``); with ``drift_rpm`` the means of the window's
    first and second halves must be within ``drift_rpm`` of each other.  Both tolerances are
    widened to the window's own noise, ``NOISE_SIGMAS`` standard errors of the mean (of the
    difference, for the drift; samples ``NOISE_CORRELATION`` rows apart taken as independent),
    so a noisy speed or a limit cycle settles at what its noise lets one tell.  Afterwards
    ``rpm`` and ``duty`` hold the window's means and ``duty_noise`` the duty's standard
    deviation about its straight-line fit over the window (the loop's own noise, the
    last of a slow creep left out: `duty_noise`); until then ``status`` says what the last
    full window missed.
    """

    def __init__(self, window_s: float, band_rpm: float, near_rpm: float | None = None,
                 near_tol_rpm: float | None = None, drift_rpm: float | None = None):
        self.window_s, self.band_rpm, self.near_rpm = window_s, band_rpm, near_rpm
        self.near_tol_rpm = band_rpm if near_tol_rpm is None else near_tol_rpm
        self.drift_rpm = drift_rpm
        self.rows: deque[tuple[float, float, float]] = deque()
        self.rpm = self.duty = self.duty_noise = float("nan")
        self.status = "no full window yet"

    def __call__(self, row: Row) -> str | None:
        self.rows.append((row.t_s, row.rpm, row.duty))
        while row.t_s - self.rows[0][0] > self.window_s:
            self.rows.popleft()
        if row.t_s - self.rows[0][0] < self.window_s * 0.999:
            return None
        rpms = [r[1] for r in self.rows]
        spread = max(rpms) - min(rpms)
        if spread > self.band_rpm:  # the noise's band only then: it costs a pass
            band = max(self.band_rpm, BAND_SIGMAS * row_noise_rpm(rpms))
            if spread > band:
                self.status = f"the speed spans {spread:.3g} rpm, band {band:.3g}"
                return None
        n = len(rpms)
        mean = sum(rpms) / n
        var = max(0.0, sum(r * r for r in rpms) / n - mean * mean)
        noise = NOISE_SIGMAS * math.sqrt(var * NOISE_CORRELATION / n)
        if self.near_rpm is not None:
            tol = max(self.near_tol_rpm, noise)
            if abs(mean - self.near_rpm) > tol:
                self.status = (f"mean {mean:.4f} rpm, {mean - self.near_rpm:+.4f} from "
                               f"{self.near_rpm:g}, tolerance {tol:.3g}")
                return None
        half = n // 2
        if self.drift_rpm is not None and half:
            tol = max(self.drift_rpm, 2 * noise)  # a difference of two half-window means
            drift = sum(rpms[half:]) / (n - half) - sum(rpms[:half]) / half
            if abs(drift) > tol:
                self.status = (f"the mean moves {drift:+.4f} rpm in {self.window_s / 2:g} s, "
                               f"tolerance {tol:.3g}")
                return None
        self.rpm = mean
        self.duty = sum(r[2] for r in self.rows) / n
        self.duty_noise = duty_noise([r[0] for r in self.rows], [r[2] for r in self.rows])
        return STEADY


def row_noise_rpm(rpms: list[float]) -> float:
    """The noise's std from successive rows, ``rms(diff) / sqrt(2)``: white noise's own std,
    and next to nothing for a ramp or a slow swing."""
    if len(rpms) < 2:
        return 0.0
    total = sum((b - a) ** 2 for a, b in zip(rpms, rpms[1:], strict=False))
    return math.sqrt(total / (2 * (len(rpms) - 1)))


def duty_noise(t_s: list[float], duty: list[float]) -> float:
    """The duty's standard deviation about its least-squares straight line in time (what the
    tuner's duty noise predicts: the loop's response to the speed measurement's noise)."""
    n = len(t_s)
    if n < 3:
        return float("nan")
    t_mean, d_mean = sum(t_s) / n, sum(duty) / n
    stt = sum((t - t_mean) ** 2 for t in t_s)
    slope = sum((t - t_mean) * (d - d_mean) for t, d in zip(t_s, duty, strict=True)) / stt
    rss = sum((d - d_mean - slope * (t - t_mean)) ** 2 for t, d in zip(t_s, duty, strict=True))
    return math.sqrt(rss / (n - 2))


def wait_steady(lnk: linkmod.Link, info: linkmod.BoardInfo, what: str, window_s: float,
                band_rpm: float, timeout_s: float, near_rpm: float | None = None,
                near_tol_rpm: float | None = None, drift_rpm: float | None = None) -> Steady:
    """Stream until `Steady` says so; HostError naming ``what`` (and what the last window
    missed) after ``timeout_s``."""
    steady = Steady(window_s, band_rpm, near_rpm, near_tol_rpm, drift_rpm)
    goal = ("a standstill" if near_rpm == 0 else
            f"a steady {near_rpm:g} rpm" if near_rpm is not None else "a steady speed")
    try:
        capture.follow(lnk, info, steady, timeout_s, what, goal, lambda: steady.status)
    except HostError as exc:
        raise HostError(f"{exc} (last {window_s:g} s: {steady.status}; --settle-timeout-s "
                        "waits longer)") from None
    return steady


def set_setpoint(lnk: linkmod.Link, rpm: float) -> None:
    lnk.request(protocol.T_SET_SETPOINT, (rpm_to_q4(rpm),))


def to_rest(lnk: linkmod.Link, stop_test: bool) -> list[str]:
    """Stop any test, setpoint 0, stream off: every step tried; the failures, [] if none."""
    steps = [(protocol.T_STOP, ())] if stop_test else []
    steps += [(protocol.T_SET_SETPOINT, (0,)), (protocol.T_STREAM, (protocol.STREAM_OFF, 1))]
    failures = []
    for ftype, values in steps:
        try:
            lnk.request(ftype, values)
        except HostError as exc:
            failures.append(f"{protocol.TYPE_NAMES[ftype]}: {exc}")
            if lnk.gone:
                break  # nothing more will get through
    return failures


def finish(lnk: linkmod.Link, stop_test: bool, failed: bool) -> None:
    """`to_rest`; if it failed and nothing else did, that is the error to report."""
    failures = to_rest(lnk, stop_test)
    if failures and not failed:
        raise HostError("could not put the motor back to rest (" + "; ".join(failures)
                        + "): set the setpoint to 0 by hand or cut the power")
