"""The board-independent firmware application: the control step, and the service it owns.

    app = App(board, config=None)
    app.hall_edge(t_us, state)    # edge IRQ: allocation-free
    app.control_step(now_us)      # every app.period_us, may be a hard IRQ: allocation-free
    app.service(now_us)           # main loop: commands, replies, telemetry, gain saves
    app.liveness                  # +1 per control step (mod 2**30): the board feeds the WDT on it

The control step runs, in this order: rpm update, the command the main loop
handed over (if any), failsafes, the mode's duty, duty limits, the PWM, a
telemetry frame into a preallocated ring, liveness.  The main loop never
changes the control state itself: it checks a command whole, prepares it, and
hands it to the next control step through a one-slot mailbox (a single store);
that step applies it whole or refuses it, and the main loop then sends the ACK
or NAK.  While the mailbox is full, no further frames are decoded.

This file is the control side: the state, the mailbox's taking side, the ring's
writing side.  The main loop's side (`app.service`: the link, command checks,
replies, the gain store) is `firmware/service.py`, a `Service` that App owns and
that works on App's fields.  docs/firmware.md ("The application") describes the
modes and failsafes.
"""

import gc

from firmware import protocol as p
from firmware.excite import RELAY_RUNNING, Chirp, Prbs, Relay, Step
from firmware.failsafe import BLOCKING, Failsafe
from firmware.fixedpoint import DUTY_ONE, RPM_ONE, const, q27_to_u16
from firmware.hall import HallRpm
from firmware.pid import Pid, period_us
from firmware.protocol import FAULT_COMM_TIMEOUT, FAULT_ESTOP
from firmware.trial import R_HOST, R_STOPPED, TRIAL_RUNNING, Trial

# Modes (the `mode` byte of status)
MODE_IDLE = const(0)  # duty 0, waiting for a setpoint or a test
MODE_SPEED = const(1)  # closed-loop speed control at the setpoint
MODE_EXCITE = const(2)  # a step, PRBS or chirp (open loop on duty, or closed loop on setpoint)
MODE_RELAY = const(3)  # the relay test around the setpoint
MODE_ESTOP = const(4)  # emergency stop latched: duty 0 until clear_faults

_SP_SHIFT = const(8)  # the comm-timeout ramp runs in rpm_q12
DUTY_AMP_SHIFT = const(12)  # excitation amplitude duty x 2**15 -> duty_q27 (service.py too)
_SLOT = const(22)  # bytes of a telemetry slot: the extended frame on the wire
_MS_US = const(1000)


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


def _boot_conn_id():
    """A connection id for this boot: random where the port has os.urandom (rp2, esp32,
    unix), so a frame from before a reset is stale too (1 in 65 536 is not)."""
    try:
        import os

        b = os.urandom(2)
        return b[0] << 8 | b[1]
    except (ImportError, AttributeError, OSError):
        return 1


def stale_field(ftype, values, conn_id):
    """The index of the connection id if this command could start the motor and carries
    another id than `conn_id` (a setpoint 0 is a stop, always allowed), else -1."""
    if ftype not in p.CONN_COMMANDS:
        return -1
    last = len(values) - 1
    if values[last] == conn_id or (ftype == p.T_SET_SETPOINT and values[0] <= 0):
        return -1
    return last


def _per_step(per_s, unit, period):
    """A rate per second in `unit`s -> per control step, rounded, at least 1."""
    return max(1, (per_s * unit * period + 500_000) // 1_000_000)


def duty_limits_q27(duty_max_pct, duty_slew_pct_per_s, rate_hz):
    """(duty_max_q27, duty_slew_q27 per step): the output limit of the Pid and the failsafe,
    and the failsafe's duty slew, as `App` runs them; the host's tuner simulates these."""
    return (DUTY_ONE * duty_max_pct // 100,
            _per_step(duty_slew_pct_per_s, DUTY_ONE // 100, period_us(rate_hz)))


class App:
    def __init__(self, board, config=None):
        cfg = config if config is not None else Config()
        self.board = board
        self.config = cfg
        self.period_us = period_us(cfg.rate_hz)
        per = self.period_us
        if cfg.telemetry_slots & (cfg.telemetry_slots - 1):
            raise ValueError("telemetry_slots must be a power of two")
        if not 0 < cfg.setpoint_max_rpm < cfg.overspeed_rpm:
            raise ValueError("need 0 < setpoint_max_rpm < overspeed_rpm")
        if not 0 < cfg.test_max_s * cfg.rate_hz < 0x20000000:
            raise ValueError("test_max_s must be > 0 and < 2**29 control steps")
        self.hall = HallRpm(cfg.pole_pairs, cfg.hall_n_avg, cfg.hall_timeout_us,
                            cfg.hall_min_edge_us)
        duty_max, duty_slew = duty_limits_q27(cfg.duty_max_pct, cfg.duty_slew_pct_per_s,
                                              cfg.rate_hz)
        self.pid = Pid(cfg.rate_hz, cfg.d_filter_hz, cfg.slew_rpm_per_s, 0, duty_max)
        self.fs = Failsafe(per, duty_max, duty_slew,
                           cfg.overspeed_rpm * RPM_ONE, cfg.overspeed_release_rpm * RPM_ONE,
                           DUTY_ONE * cfg.stall_duty_pct // 100, cfg.stall_ms * _MS_US // per,
                           cfg.comm_timeout_ms * _MS_US // per)
        self._setpoint_max_q4 = cfg.setpoint_max_rpm * RPM_ONE
        self._ramp_q12 = _per_step(cfg.comm_ramp_rpm_per_s, RPM_ONE << _SP_SHIFT, per)
        self._step = Step()
        self._prbs = Prbs()
        self._chirp = Chirp()
        self._relay = Relay()
        self.trial = Trial(cfg.trial_osc_ms * _MS_US // per)
        self._gen = self._step  # type: Step | Prbs | Chirp
        self._gen_duty = 1  # the running generator drives duty (1) or the setpoint (0)
        self._init_state()
        self._init_ring(cfg.telemetry_slots)
        gc.collect()  # the imports' garbage goes before service.py's code loads: a lower peak
        from firmware.service import Service  # here: service.py imports this module's modes

        self._svc = Service(self)  # loads the gains
        self.decoder = self._svc.decoder

    def _init_state(self):
        self.mode = MODE_IDLE
        self.liveness = 0
        self.rpm_q4 = 0
        self.duty_q27 = 0
        self.setpoint_q4 = 0  # the setpoint the loop runs at (telemetry)
        self.target_q4 = 0  # the host's setpoint
        self._holding = 0  # the host holds a nonzero setpoint: its silence is a fault
        self._ramp_sp_q12 = -1  # >= 0 while the comm-timeout ramp runs
        self._center = 0  # the operating point an excitation started from
        self._return_mode = MODE_IDLE
        # the mailbox: written by the main loop (params first, _req last), cleared by the step
        self._req = 0
        self._req_vals = ()  # type: tuple
        self._req_result = 0
        self._req_field = p.NO_FIELD
        self._req_out = 0
        self._svc_faults = 0  # faults the main loop owns (store, watchdog), or'ed into faults()
        self.quit = 0  # set after T_REPL's ACK: the board's run loop returns
        self.conn_id = _boot_conn_id()  # ping reports it; changed whenever the motor rests

    def _init_ring(self, slots):
        """The telemetry ring: the control step fills slot _tw, the main loop sends from _tr."""
        self._slots = [bytearray(_SLOT) for _ in range(slots)]
        self._slot_len = bytearray(slots)
        self._slot_mask = slots - 1
        self._tw = 0  # next slot the control step fills
        self._tr = 0  # next slot the main loop sends
        self._stream = p.STREAM_OFF
        self._decim = 1
        self._decim_n = 0
        self._tx_seq = 0
        self.tx_dropped = 0

    def faults(self):
        return self.fs.faults | self._svc_faults

    # ---- IRQ side: allocation-free ----------------------------------------------------

    def hall_edge(self, t_us, state):
        self.hall.edge(t_us, state)

    def control_step(self, now_us):
        rpm = self.hall.update(now_us)
        self.rpm_q4 = rpm
        if self._req:
            self._req_result = self._take(self._req, rpm)
            self._req = 0
        fs = self.fs
        cut = fs.check(now_us, rpm, self.board.brake_pressed(), self.hall.fault)
        if cut:
            self._on_cut(fs.faults)
        duty = self._mode_duty(rpm, cut)
        duty = fs.output(duty, cut)
        self.duty_q27 = duty
        self.board.set_duty_u16(q27_to_u16(duty))
        if self._stream:
            self._telemetry(now_us, rpm, duty)
        self.liveness = (self.liveness + 1) & 0x3FFFFFFF

    def _on_cut(self, faults):
        mode = self.mode
        if faults & FAULT_ESTOP:
            if mode != MODE_ESTOP:
                self._end_test()
                self._idle()
                self.mode = MODE_ESTOP
        elif faults & BLOCKING:
            if mode != MODE_IDLE:
                self._end_test()
                self._idle()
        elif mode == MODE_EXCITE or mode == MODE_RELAY:
            self._end_test()  # brake or over-speed: the test is void, back where it came from

    def _mode_duty(self, rpm, cut):
        mode = self.mode
        if mode == MODE_SPEED:
            return self._speed(rpm, cut)
        if (mode == MODE_EXCITE or mode == MODE_RELAY) and self.fs.comm_lost():
            self._comm_timeout()  # the host went silent during a test: idle, duty 0
            return 0
        if mode == MODE_EXCITE:
            off = self._gen.step()
            if self._gen.done:
                self._end_test()
                return self._mode_duty(rpm, cut)
            if self._gen_duty:
                self.pid.reset(rpm, self.duty_q27)  # tracks, for a bumpless return
                return self._center + (off << DUTY_AMP_SHIFT)
            sp = self._center + off
            self.setpoint_q4 = sp
            if cut:
                self.pid.reset(rpm, 0)
                return 0
            a = self._gen.amp
            a = a + a if a > 0 else -a - a
            d = rpm - self._center
            if d > a or d < -a:
                # the speed left the test's envelope (2 x amplitude around where it started):
                # the loop is not the one to identify on; back to holding that speed
                self._end_test()
                return self._mode_duty(rpm, cut)
            return self.pid.step(sp, rpm)
        if mode == MODE_RELAY:
            r = self._relay
            duty = r.step(rpm)
            if r.state != RELAY_RUNNING:
                self._end_test()
                self.pid.reset(rpm, r.bias_q27)  # from the operating point, not a relay edge
                return self._mode_duty(rpm, cut)
            self.pid.reset(rpm, self.duty_q27)
            return duty
        return 0

    def _speed(self, rpm, cut):
        trial = self.trial
        if trial.state == TRIAL_RUNNING:
            why = trial.check(self.target_q4 - rpm, self.duty_q27, self.fs.duty_max_q27,
                              self.faults(), self.fs.comm_lost())
            if why:
                self._revert(why)
        if self._holding and self.fs.comm_lost():
            self._comm_timeout()
        if self._ramp_sp_q12 >= 0:
            s = self._ramp_sp_q12 - self._ramp_q12
            if s < 0:
                s = 0
            self._ramp_sp_q12 = s
            self.target_q4 = s >> _SP_SHIFT
        self.setpoint_q4 = self.target_q4
        if cut:
            self.pid.reset(rpm, 0)
            return 0
        if self.target_q4 == 0:
            # a stop (the host's, or the end of the comm-timeout ramp): the drive cannot push
            # backwards, so there is nothing to regulate: duty 0 and the wheel coasts, as when
            # a rider lets go of the throttle (else the integral holds a duty for seconds).
            self._idle()
            return 0
        return self.pid.step(self.target_q4, rpm)

    def _comm_timeout(self):
        """The host went silent: a held setpoint ramps to 0, a test ends in idle at once."""
        self.fs.faults |= FAULT_COMM_TIMEOUT
        self._new_conn()
        if self.mode == MODE_SPEED:
            self._holding = 0  # ramp the host's setpoint down to 0
            self._ramp_sp_q12 = self.target_q4 << _SP_SHIFT
        elif self.mode == MODE_EXCITE or self.mode == MODE_RELAY:
            self._idle()

    def _new_conn(self):
        """The motor comes to rest: commands made before now are stale (protocol.E_STALE)."""
        self.conn_id = (self.conn_id + 1) & 0xFFFF

    def _revert(self, why):
        """End a running trial: the gains that ran before it come back, bumplessly; after a
        limit cycle or an excursion, from the duty that held the speed before the trial."""
        how = self.trial.stop(why)
        if how == 2:
            self.pid.reset(self.rpm_q4, self.trial.duty_q27)
        if how:
            self.pid.stage(self.trial.fallback)

    def _idle(self):
        self._revert(R_STOPPED)  # untried gains never outlive the run they were tried in
        self._new_conn()
        self.mode = MODE_IDLE
        self.target_q4 = 0
        self.setpoint_q4 = 0
        self._holding = 0
        self._ramp_sp_q12 = -1

    def _end_test(self):
        mode = self.mode
        if mode != MODE_EXCITE and mode != MODE_RELAY:
            return
        self._new_conn()
        if self._return_mode == MODE_SPEED:
            self.mode = MODE_SPEED
            self.setpoint_q4 = self.target_q4
            self.pid.reset(self.rpm_q4, self.duty_q27)  # the host's silence counts on
        else:
            self._idle()

    def _telemetry(self, now_us, rpm, duty):
        self._decim_n += 1
        if self._decim_n < self._decim:
            return
        self._decim_n = 0
        seq = (self._tx_seq + 1) & 0xFF
        self._tx_seq = seq  # a dropped frame still takes its seq: the host sees the gap
        w = self._tw
        nxt = (w + 1) & self._slot_mask
        if nxt == self._tr:
            self.tx_dropped += 1
            return
        buf = self._slots[w]
        faults = self.fs.faults | self._svc_faults
        if self._stream == p.STREAM_EXT:
            pid = self.pid
            closed = self.mode == MODE_SPEED or (self.mode == MODE_EXCITE and not self._gen_duty)
            n = p.encode_telemetry_ext_into(buf, seq, now_us, self.setpoint_q4, rpm, duty, faults,
                                            pid.p_q27 if closed else 0,
                                            pid.i_q27 if closed else 0,
                                            pid.d_q27 if closed else 0)
        else:
            n = p.encode_telemetry_into(buf, seq, now_us, self.setpoint_q4, rpm, duty, faults)
        self._slot_len[w] = n
        self._tw = nxt

    def _take(self, ftype, rpm):
        """Apply the mailbox command whole, or refuse it: 0 or an error code."""
        v = self._req_vals
        mode = self.mode
        if ftype == p.T_ESTOP:
            self.fs.faults |= FAULT_ESTOP
            self._new_conn()
            return 0
        if ftype == p.T_CLEAR_FAULTS:
            self.hall.clear_fault()
            self._req_out = self.fs.clear(self.board.brake_pressed())
            if mode == MODE_ESTOP:
                self._idle()
            return 0
        if ftype == p.T_STOP:
            self._end_test()
            self._new_conn()
            return 0
        # setpoint 0 is a stop, never refused (a fault or a test running): it ends any test;
        # before T_REPL too the motor stops (the main loop leaves after the ACK)
        if ftype == p.T_REPL or (ftype == p.T_SET_SETPOINT and v[0] == 0):
            self._end_test()
            if mode != MODE_ESTOP:
                self._idle()
            return 0
        if self.fs.faults & BLOCKING:
            return p.E_FAULT_ACTIVE
        if mode == MODE_EXCITE or mode == MODE_RELAY:
            return p.E_BUSY
        if stale_field(ftype, v, self.conn_id) >= 0:
            self._req_field = len(v) - 1
            return p.E_STALE  # the motor rested since the main loop checked it
        if ftype == p.T_SET_SETPOINT:
            self._set_setpoint(v[0], rpm)
            return 0
        if ftype == p.T_KEEP:
            if self.trial.state != TRIAL_RUNNING:
                return p.E_NO_TRIAL
            if v[0]:
                self.trial.keep()
            else:
                self._revert(R_HOST)
            return 0
        if self.trial.state == TRIAL_RUNNING:
            return p.E_BUSY  # one thing at a time: the trial's verdict first
        if ftype == p.T_TRIAL:
            if mode != MODE_SPEED or self.target_q4 <= 0:
                return p.E_OUT_OF_RANGE  # no speed held to try the gains at
            self.pid.stage(v[0])
            self.trial.start(v[1], v[2], v[3], v[4], self.faults(), self.duty_q27)
            return 0
        self._return_mode = mode
        if ftype == p.T_RELAY:
            if mode != MODE_SPEED:
                return p.E_OUT_OF_RANGE  # no operating point
            self._relay.start(self.target_q4, rpm, self.duty_q27)
            self.mode = MODE_RELAY
            return 0
        # step, prbs, chirp: the generator was configured by the main loop
        self._gen_duty = 1 if v[0] == p.TARGET_DUTY else 0
        if self._gen_duty:
            self._center = self.duty_q27
        else:
            self._center = self.target_q4
            if mode == MODE_IDLE:
                self.pid.reset(rpm, 0)
        self._gen.start()
        self.mode = MODE_EXCITE
        return 0

    def _set_setpoint(self, sp_q4, rpm):
        if self.mode == MODE_IDLE:
            if sp_q4 == 0:
                return
            self.pid.reset(rpm, 0)
            self.mode = MODE_SPEED
        self.target_q4 = sp_q4
        self._ramp_sp_q12 = -1
        self._holding = 1 if sp_q4 else 0
        self.fs.heard()

    # ---- main loop: firmware/service.py ------------------------------------------------

    def service(self, now_us):
        """One pass of the main loop: replies, commands, telemetry, gain saves (may allocate)."""
        self._svc.poll(now_us)

    def relay_result(self):
        """(Ku duty/rpm, Pu s) of the last relay test, or None."""
        return self._relay.ultimate(self.period_us)
