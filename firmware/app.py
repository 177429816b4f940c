"""The board-independent firmware application: the control step, and the main loop it owns.

    app = App(board, config=None)
    app.hall_edge(t_us, state)    # edge IRQ: allocation-free
    app.control_step(now_us)      # every app.period_us, may be a hard IRQ: allocation-free
    app.service(now_us)           # main loop: commands, replies, telemetry, gain saves
    app.liveness                  # +1 per control step (mod 2**30): the board feeds the WDT on it

The control step runs, in this order: rpm update, the command the main loop handed over (if
any), failsafes, the mode's duty, duty limits, the PWM, a telemetry frame into a preallocated
ring, liveness.  The main loop never changes the control state itself: it checks a command
whole, prepares it, and hands it to the next control step through a one-slot mailbox (a single
store); that step applies it whole or refuses it, and the main loop then sends the ACK or NAK.

This file is the control side.  The main loop is `firmware/service.py`'s `Service`, which App
builds and which has its own state (the link, the pending reply, the gain store); it reaches
the control side only through this interface:

    post(ftype, values)     the mailbox: `req` is the type until the step has taken it, then
                            0, with `req_err` (0 or an error code), `req_field`, `req_out`
    generator(ftype)        the Step, Prbs or Chirp a test command runs, to configure first
    relay                   the Relay, to configure first, and its result
    testing(), speed_held() whether a test runs; whether a nonzero speed is held
    stream(mode, n)         the telemetry stream's settings (a frame every n steps)
    send_telemetry(write)   the ring's reading side: write() each queued frame
    svc_faults              the faults the main loop owns (store, watchdog), or'ed into faults()
    quit                    set after T_REPL's ACK: the board's run loop returns

and reads the control state (mode, rpm_q4, duty_q27, target_q4, conn_id, pid, fs, hall, trial,
config, period_us, setpoint_max_q4, tx_dropped, faults()).  docs/firmware.md ("The application")
describes the modes and failsafes.
"""

import gc

from firmware import protocol as p
from firmware.config import Config, duty_limits_q27, ms_steps, per_step
from firmware.excite import Chirp, Prbs, Relay, Step
from firmware.failsafe import BLOCKING, Failsafe
from firmware.fixedpoint import DUTY_AMP_SHIFT, DUTY_ONE, RPM_ONE, const, q27_to_u16
from firmware.hall import HallRpm
from firmware.pid import SP_SHIFT, Pid, period_us
from firmware.protocol import FAULT_COMM_TIMEOUT, FAULT_ESTOP, stale_field
from firmware.trial import Trial

# Modes: the `mode` byte of status (named in firmware/protocol_host.py)
_MODE_IDLE = const(0)  # duty 0, waiting for a setpoint or a test
_MODE_SPEED = const(1)  # closed-loop speed control at the setpoint
_MODE_EXCITE = const(2)  # a step, PRBS or chirp (open loop on duty, or closed loop on setpoint)
_MODE_RELAY = const(3)  # the relay test around the setpoint
_MODE_ESTOP = const(4)  # emergency stop latched: duty 0 until clear_faults


def _boot_conn_id():
    """A connection id for this boot: random where the port has os.urandom (rp2, esp32,
    unix), so a frame from before a reset is stale too (1 in 65 536 is not)."""
    try:
        import os

        b = os.urandom(2)
        return b[0] << 8 | b[1]
    except (ImportError, AttributeError, OSError):
        return 1


class App:
    def __init__(self, board, config=None):
        cfg = config if config is not None else Config()
        self.board = board
        self.config = cfg
        self.period_us = per = period_us(cfg.rate_hz)
        if cfg.telemetry_slots & (cfg.telemetry_slots - 1):
            raise ValueError("telemetry_slots")  # a power of two
        if not 0 < cfg.setpoint_max_rpm < cfg.overspeed_rpm:
            raise ValueError("setpoint_max_rpm")  # 0 < setpoint_max_rpm < overspeed_rpm
        if not 0 < cfg.test_max_s * cfg.rate_hz < 0x20000000:
            raise ValueError("test_max_s")  # > 0 and < 2**29 control steps
        self.hall = HallRpm(cfg.pole_pairs, cfg.hall_n_avg, cfg.hall_timeout_us,
                            cfg.hall_min_edge_us)
        duty_max, duty_slew = duty_limits_q27(cfg.duty_max_pct, cfg.duty_slew_pct_per_s,
                                              cfg.rate_hz)
        self.pid = Pid(cfg.rate_hz, cfg.d_filter_hz, cfg.slew_rpm_per_s, 0, duty_max)
        self.fs = Failsafe(per, duty_max, duty_slew,
                           cfg.overspeed_rpm * RPM_ONE, cfg.overspeed_release_rpm * RPM_ONE,
                           DUTY_ONE * cfg.stall_duty_pct // 100, ms_steps(cfg.stall_ms, per),
                           ms_steps(cfg.comm_timeout_ms, per))
        self.setpoint_max_q4 = cfg.setpoint_max_rpm * RPM_ONE
        self._ramp_q12 = per_step(cfg.comm_ramp_rpm_per_s, RPM_ONE << SP_SHIFT, per)
        self._step = Step()
        self._prbs = Prbs()
        self._chirp = Chirp()
        self.relay = Relay()
        self.trial = Trial(ms_steps(cfg.trial_osc_ms, per))
        self._gen = self._step  # type: Step | Prbs | Chirp
        self._gen_target = p.TARGET_DUTY  # what the running generator drives (protocol)
        self.mode = _MODE_IDLE
        self.liveness = 0
        self.rpm_q4 = 0
        self.duty_q27 = 0
        self.setpoint_q4 = 0  # the setpoint the loop runs at (telemetry)
        self.target_q4 = 0  # the host's setpoint
        self._holding = 0  # the host holds a nonzero setpoint: its silence is a fault
        self._ramp_sp_q12 = -1  # >= 0 while the comm-timeout ramp runs
        self._center = 0  # the operating point an excitation started from
        self._env_q4 = 0  # a setpoint test's envelope: the largest |speed - setpoint| it allows
        self._return_mode = _MODE_IDLE
        # the mailbox: `post` writes it (values first, req last), the control step empties it
        self.req = 0
        self._req_vals = ()  # type: tuple
        self.req_err = 0
        self.req_field = p.NO_FIELD
        self.req_out = 0
        self.svc_faults = 0  # faults the main loop owns (store, watchdog), or'ed into faults()
        self.quit = 0  # set after T_REPL's ACK: the board's run loop returns
        self.conn_id = _boot_conn_id()  # ping reports it; changed at rest, trial start
        # the telemetry ring: the control step fills slot _tw, the main loop sends from _tr
        n = cfg.telemetry_slots
        self._slots = []  # type: list
        for _ in range(n):
            self._slots.append(bytearray(p.TELEM_EXT_WIRE))
        self._slot_len = bytearray(n)
        self._slot_mask = n - 1
        self._tw = 0  # next slot the control step fills
        self._tr = 0  # next slot the main loop sends
        self._stream = p.STREAM_OFF
        self._decim = 1
        self._decim_n = 0
        self._tx_seq = 0
        self.tx_dropped = 0
        gc.collect()  # the imports' garbage goes before service.py's code loads: a lower peak
        from firmware.service import Service

        self._svc = Service(self)  # loads the gains
        self.decoder = self._svc.decoder

    def faults(self):
        return self.fs.faults | self.svc_faults

    # ---- main loop side: what Service calls ------------------------------------------

    def service(self, now_us):
        """One pass of the main loop: replies, commands, telemetry, gain saves (may allocate)."""
        self._svc.poll(now_us)

    def post(self, ftype, values):
        """Hand a checked, prepared command to the next control step (one store, last)."""
        self._req_vals = values
        self.req_field = p.NO_FIELD
        self.req = ftype

    def generator(self, ftype):
        """The generator a step, PRBS or chirp command runs: the main loop configures it."""
        return self._step if ftype == p.T_STEP else self._prbs if ftype == p.T_PRBS else (
            self._chirp)

    def testing(self):
        """1 while an excitation or the relay test runs."""
        return 1 if self.mode == _MODE_EXCITE or self.mode == _MODE_RELAY else 0

    def speed_held(self):
        """1 while the loop holds the host's nonzero setpoint (not the comm timeout's ramp: a
        trial or hill there would run for no host): an operating point for a trial or hill."""
        return 1 if self.mode == _MODE_SPEED and self._holding else 0

    def stream(self, mode, n):
        """Stream telemetry (protocol.STREAM_*) every `n` control steps."""
        self._decim = n
        self._decim_n = 0
        self._stream = mode

    def send_telemetry(self, write):
        """write() each frame the control step queued, oldest first; returns how many."""
        r = self._tr
        n = 0
        while r != self._tw:
            write(memoryview(self._slots[r])[: self._slot_len[r]])
            n += 1
            r = (r + 1) & self._slot_mask
            self._tr = r  # after the write: the step may fill the slot only from now on
        return n

    # ---- IRQ side: allocation-free ----------------------------------------------------

    def hall_edge(self, t_us, state):
        self.hall.edge(t_us, state)

    def control_step(self, now_us):
        rpm = self.hall.update(now_us)
        self.rpm_q4 = rpm
        if self.req:
            self.req_err = self._take(self.req, rpm)
            self.req = 0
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
            if mode != _MODE_ESTOP:
                self._end_test()
                self._idle()
                self.mode = _MODE_ESTOP
        elif faults & BLOCKING:
            if mode != _MODE_IDLE:
                self._end_test()
                self._idle()
        elif mode == _MODE_EXCITE or mode == _MODE_RELAY:
            self._end_test()  # brake or over-speed: the test is void, back where it came from

    def _mode_duty(self, rpm, cut):
        mode = self.mode
        if mode == _MODE_SPEED:
            return self._speed(rpm, cut)
        if (mode == _MODE_EXCITE or mode == _MODE_RELAY) and self.fs.comm_lost():
            self._comm_timeout()  # the host went silent during a test: idle, duty 0
            return 0
        if mode == _MODE_EXCITE:
            off = self._gen.step()
            if self._gen.done:
                self._end_test()
                return self._mode_duty(rpm, cut)
            target = self._gen_target
            if target == p.TARGET_DUTY:
                self.pid.reset(rpm, self.duty_q27)  # tracks, for a bumpless return
                return self._center + (off << DUTY_AMP_SHIFT)
            if cut:
                self.pid.reset(rpm, 0)
                return 0
            if target == p.TARGET_LOAD:  # the loop holds its setpoint against a duty load:
                return self.pid.step(self._center, rpm) + (off << DUTY_AMP_SHIFT)  # a hill
            sp = self._center + off
            self.setpoint_q4 = sp
            a = self._env_q4
            d = rpm - self._center
            if d > a or d < -a:
                # the speed left the test's envelope around its setpoint: the loop is not
                # the one to identify on; back to holding that speed
                self._end_test()
                return self._mode_duty(rpm, cut)
            return self.pid.step(sp, rpm)
        if mode == _MODE_RELAY:
            r = self.relay
            duty = r.step(rpm)
            if not r.running():
                self._end_test()
                self.pid.reset(rpm, r.bias_q27)  # from the operating point, not a relay edge
                return self._mode_duty(rpm, cut)
            self.pid.reset(rpm, self.duty_q27)
            return duty
        return 0

    def _speed(self, rpm, cut):
        trial = self.trial
        if trial.running():
            why = trial.check(self.target_q4 - rpm, self.duty_q27, self.fs.duty_max_q27,
                              self.faults(), self.fs.comm_lost())
            if why:
                self._restore(trial.stop(why))
        if self._holding and self.fs.comm_lost():
            self._comm_timeout()
        if self._ramp_sp_q12 >= 0:
            s = self._ramp_sp_q12 - self._ramp_q12
            if s < 0:
                s = 0
            self._ramp_sp_q12 = s
            self.target_q4 = s >> SP_SHIFT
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
        if self.mode == _MODE_SPEED:
            self._holding = 0  # ramp the host's setpoint down to 0
            self._ramp_sp_q12 = self.target_q4 << SP_SHIFT
        elif self.mode == _MODE_EXCITE or self.mode == _MODE_RELAY:
            self._idle()

    def _new_conn(self):
        """The motor comes to rest, or a trial starts: commands made before now are stale
        (protocol.E_STALE)."""
        self.conn_id = (self.conn_id + 1) & 0xFFFF

    def _restore(self, how):
        """After a trial ended (`Trial.stop`'s `how`): the gains that ran before it come back,
        bumplessly (1); after a limit cycle or an excursion, from the duty that held the speed
        before the trial (2); nothing to do (0)."""
        if how == 2:
            self.pid.reset(self.rpm_q4, self.trial.duty_q27)
        if how:
            self.pid.stage(self.trial.fallback)

    def _idle(self):
        self._restore(self.trial.stop())  # untried gains never outlive the run they ran in
        self.pid.sched_hold_q4 = -1
        self._new_conn()
        self.mode = _MODE_IDLE
        self.target_q4 = 0
        self.setpoint_q4 = 0
        self._holding = 0
        self._ramp_sp_q12 = -1

    def _end_test(self):
        mode = self.mode
        if mode != _MODE_EXCITE and mode != _MODE_RELAY:
            return
        self.pid.sched_hold_q4 = -1
        self._new_conn()
        if self._return_mode == _MODE_SPEED:
            self.mode = _MODE_SPEED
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
        faults = self.fs.faults | self.svc_faults
        if self._stream == p.STREAM_EXT:
            pid = self.pid
            closed = self.mode == _MODE_SPEED or (self.mode == _MODE_EXCITE
                                                  and self._gen_target != p.TARGET_DUTY)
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
            self.req_out = self.fs.clear(self.board.brake_pressed())
            if mode == _MODE_ESTOP:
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
            if mode != _MODE_ESTOP:
                self._idle()
            return 0
        if self.fs.faults & BLOCKING:
            return p.E_FAULT_ACTIVE
        if mode == _MODE_EXCITE or mode == _MODE_RELAY:
            return p.E_BUSY
        if stale_field(ftype, v, self.conn_id) >= 0:
            self.req_field = len(v) - 1
            return p.E_STALE  # the motor rested since the main loop checked it
        if ftype == p.T_SET_SETPOINT:
            self._set_setpoint(v[0], rpm)
            return 0
        if ftype == p.T_KEEP:
            how = self.trial.keep(v[0])
            if how < 0:
                return p.E_NO_TRIAL
            self._restore(how)
            return 0
        if self.trial.running():
            return p.E_BUSY  # one thing at a time: the trial's verdict first
        if ftype == p.T_TRIAL:
            if not self.speed_held():
                return p.E_OUT_OF_RANGE  # no speed held to try the gains at
            self.pid.stage(v[0])
            self.trial.start(v[1], v[2], v[3], v[4], self.faults(), self.duty_q27)
            self._new_conn()  # its frame is stale from now on; its keep carries the new id
            return 0
        self._return_mode = mode
        if ftype == p.T_RELAY:
            if mode != _MODE_SPEED:
                return p.E_OUT_OF_RANGE  # no operating point
            self.relay.start(self.target_q4, rpm, self.duty_q27)
            self.mode = _MODE_RELAY
            return 0
        # step, prbs, chirp: the generator was configured by the main loop
        target = v[0]
        if target == p.TARGET_LOAD and not self.speed_held():
            return p.E_OUT_OF_RANGE  # no speed held to load
        self._gen = self.generator(ftype)
        self._gen_target = target
        if target == p.TARGET_DUTY:
            self._center = self.duty_q27
        else:
            self._center = c = self.target_q4
            a = self._gen.amp
            a = a if a > 0 else -a
            d = rpm - c
            d = (d if d > 0 else -d) + a  # where the speed starts, as far again as the test
            self._env_q4 = d if d > a + a else a + a  # goes, or 2 x the amplitude
            if mode == _MODE_IDLE:
                self.pid.reset(rpm, 0)
            self.pid.sched_hold_q4 = c  # a table holds the entry of the operating point
        self._gen.start()
        self.mode = _MODE_EXCITE
        return 0

    def _set_setpoint(self, setpoint_q4, rpm):
        if self.mode == _MODE_IDLE:
            if setpoint_q4 == 0:
                return
            self.pid.reset(rpm, 0)
            self.mode = _MODE_SPEED
        self.target_q4 = setpoint_q4
        self._ramp_sp_q12 = -1
        self._holding = 1 if setpoint_q4 else 0
        self.fs.heard()
