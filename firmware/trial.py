"""The gain trial's supervisor: untried gains run on a window, and go unless the host keeps them.

The application stages the trial gains and keeps the running ones as the fallback (both as
`pid.step_coefficients` tuples, computed in the main loop, so a revert is one store in the
control step).  Every control step while a trial runs, `check` looks at the speed error and the
duty and returns a reason to revert, or 0:

    _R_TIMEOUT      the window ended without a KEEP from the host
    _R_OSCILLATION  a limit cycle: `_CROSSINGS` sign changes of the error, each half-cycle
                   beyond the noise band, within `osc_steps`
    _R_GROWING      a growing envelope: `_GROWTHS` half-cycle peaks in a row, each 1/8 above
                   the one before
    _R_CHATTER      the duty flipping between 0 and its limit `_FLIPS` times within `osc_steps`
    _R_EXCURSION    the error beyond the trial's limit
    _R_FAULT        any fault flag raised during the trial
    _R_SILENCE      the host went silent (its KEEP can never come)
    _R_STOPPED      the loop stopped (a stop, e-stop or test): the gains were not proven
    _R_HOST         the host reverted them (its step missed the prediction)

Integer-only and allocation-free (it runs in the control step); every value stays small.
The states and reasons are the status reply's `trial` and `trial_reason` bytes; the board keeps
them private (no name in its heap), firmware/protocol_host.py names them for the host.
"""

from array import array

from firmware.fixedpoint import const

# the states
_TRIAL_NONE = const(0)
_TRIAL_RUNNING = const(1)
_TRIAL_KEPT = const(2)
_TRIAL_REVERTED = const(3)

# the reasons (docstring)
_R_NONE = const(0)
_R_TIMEOUT = const(1)
_R_OSCILLATION = const(2)
_R_GROWING = const(3)
_R_CHATTER = const(4)
_R_EXCURSION = const(5)
_R_FAULT = const(6)
_R_SILENCE = const(7)
_R_STOPPED = const(8)
_R_HOST = const(9)
_MISBEHAVED = const(5)  # reasons _R_OSCILLATION .. _R_EXCURSION: the loop itself went wrong

_CROSSINGS = const(6)  # three periods of a limit cycle
_GROWTHS = const(3)
_FLIPS = const(4)

# The supervisor's private state: one int array (one name on the board instead of one per
# field), indexed by these.
_WINDOW = const(0)  # the trial's length in control steps
_BAND = const(1)  # the noise band of the error, rpm_q4
_LIMIT = const(2)  # the error limit, rpm_q4
_FAULTS = const(3)  # the fault flags raised before the trial
_SIDE = const(4)  # the sign of the error's present half-cycle (0: none yet)
_PEAK = const(5)  # |error| peak of the present half-cycle
_PREV_PEAK = const(6)  # ... and of the one before
_GROW = const(7)  # half-cycle peaks in a row, each 1/8 above the one before
_N_CROSS = const(8)  # sign changes counted
_SAT = const(9)  # the side the duty last saturated at: 1 limit, -1 zero, 0 none yet
_N_FLIPS = const(10)  # saturation flips counted
_CROSS = const(11)  # ring of the steps of the last _CROSSINGS sign changes
_FLIP = const(17)  # _CROSS + _CROSSINGS: ring of the steps of the last _FLIPS flips
_N_STATE = const(21)  # _FLIP + _FLIPS


class Trial:
    """See the module docstring.  ``osc_steps``: the span in control steps that the
    oscillation and chatter counts must fall in."""

    def __init__(self, osc_steps):
        if not 1 <= osc_steps <= 0x3FFFFFFF:
            raise ValueError("osc_steps")  # 1..2**30-1
        self.osc_steps = osc_steps
        self._s = array("i", [0] * _N_STATE)
        self.state = _TRIAL_NONE
        self.reason = _R_NONE
        self.fallback = None  # the running gains' coefficients, restored on a revert
        self.duty_q27 = 0  # the duty that held the speed when the trial began
        self.steps = 0  # control steps the last trial ran
        self.peak_q4 = 0  # the largest |error| seen during it

    # -- from the control step (the application's mailbox), allocation-free --

    def start(self, fallback, window_steps, band_q4, limit_q4, faults, duty_q27):
        """A trial begins: ``fallback`` is restored unless `keep` comes within the window.
        ``duty_q27`` held the speed before it: a misbehaving trial restarts from there."""
        self.fallback = fallback
        self.duty_q27 = duty_q27
        s = self._s
        for i in range(_N_STATE):
            s[i] = 0
        s[_WINDOW] = window_steps
        s[_BAND] = band_q4
        s[_LIMIT] = limit_q4
        s[_FAULTS] = faults
        self.steps = 0
        self.peak_q4 = 0
        self.reason = _R_NONE
        self.state = _TRIAL_RUNNING

    def running(self):
        """1 while a trial runs."""
        return 1 if self.state == _TRIAL_RUNNING else 0

    def keep(self, kept):
        """The host's verdict on the running trial: kept (1), or reverted now (0, R_HOST).
        -1 if no trial was running; else what `stop` returns (0 when kept)."""
        if self.state != _TRIAL_RUNNING:
            return -1
        if kept:
            self.state = _TRIAL_KEPT
            return 0
        return self.stop(_R_HOST)

    def stop(self, reason=_R_STOPPED):
        """End a running trial with ``reason`` (by default R_STOPPED: the loop stopped): 0 if
        none ran; else 1 to restore the fallback bumplessly, or 2 to restore it from the duty
        that held the speed before the trial (the loop misbehaved: its state is no place to
        continue from)."""
        if self.state != _TRIAL_RUNNING:
            return 0
        self.state = _TRIAL_REVERTED
        self.reason = reason
        return 2 if _R_OSCILLATION <= reason <= _MISBEHAVED else 1

    def check(self, e_q4, duty_q27, duty_max_q27, faults, comm_lost):
        """One step of a running trial: the reason to revert now, or _R_NONE."""
        if self.state != _TRIAL_RUNNING:
            return _R_NONE
        s = self._s
        n = self.steps + 1
        self.steps = n
        a = e_q4 if e_q4 >= 0 else -e_q4
        if a > self.peak_q4:
            self.peak_q4 = a
        if faults & ~s[_FAULTS]:
            return _R_FAULT
        if comm_lost:
            return _R_SILENCE
        if a > s[_LIMIT]:
            return _R_EXCURSION
        if a > s[_BAND]:
            side = 1 if e_q4 > 0 else -1
            if side != s[_SIDE]:
                if s[_SIDE]:  # a half-cycle ends: count the crossing, compare its peak
                    if _recent(s, _CROSS, _CROSSINGS, s[_N_CROSS], n, self.osc_steps):
                        return _R_OSCILLATION
                    s[_N_CROSS] += 1
                    peak = s[_PEAK]
                    if s[_PREV_PEAK] and peak * 8 > s[_PREV_PEAK] * 9:
                        s[_GROW] += 1
                        if s[_GROW] >= _GROWTHS:
                            return _R_GROWING
                    else:
                        s[_GROW] = 0
                    s[_PREV_PEAK] = peak
                s[_SIDE] = side
                s[_PEAK] = a
            elif a > s[_PEAK]:
                s[_PEAK] = a
        sat = 1 if duty_q27 >= duty_max_q27 else -1 if duty_q27 <= 0 else 0
        if sat and sat != s[_SAT]:
            if s[_SAT]:
                if _recent(s, _FLIP, _FLIPS, s[_N_FLIPS], n, self.osc_steps):
                    return _R_CHATTER
                s[_N_FLIPS] += 1
            s[_SAT] = sat
        if n >= s[_WINDOW]:
            return _R_TIMEOUT
        return _R_NONE


def _recent(s, at, size, count, n, span):
    """Store event ``count`` (at step ``n``) in the ring of ``size`` at ``s[at:]``; 1 if the
    ring now holds ``size`` events, the oldest within ``span`` steps of ``n``."""
    s[at + count % size] = n
    if count + 1 < size:
        return 0
    return 1 if n - s[at + (count + 1) % size] <= span else 0
