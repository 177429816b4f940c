"""The main loop's half of the application: the serial link, the commands, the gain store.

    svc = Service(app)     # App builds it: loads the gains, then waits for bytes
    svc.poll(now_us)       # = app.service(now_us): one pass of the main loop (may allocate)

One pass counts the uptime, sends the boot frame once, answers the command the control step
has just taken from the mailbox, decodes further frames (none while the mailbox is full),
and sends the telemetry frames the control step queued in the ring.  A command is checked
whole (the protocol's ranges, then this board's), prepared (generator coefficients), and
either answered at once or posted to the mailbox with a single store (`app._req`, last).

Service holds a reference to its App and reads and writes the App's fields directly: the
two are one application's state split by who runs it (main loop or control step), so the
control step keeps its plain attribute accesses and stays allocation-free, and no interface
layer costs RAM or calls on the board.  The fields the main loop writes on App: the mailbox
(`_req_vals`, `_req_field`, then `_req`), the stream settings, the ring's read index `_tr`,
the prepared generator (`_gen`), `_svc_faults`, `quit`.
"""

import gc
import struct

from firmware import protocol as p
from firmware.app import DUTY_AMP_SHIFT, MODE_EXCITE, MODE_RELAY, MODE_SPEED, stale_field
from firmware.failsafe import BLOCKING
from firmware.fixedpoint import RPM_MAX_Q4, RPM_ONE, const
from firmware.pid import step_coefficients
from firmware.protocol import FAULT_STORE, FAULT_WATCHDOG
from firmware.store import CORRUPT, LOADED, REFUSED, GainStore
from firmware.ticks import ticks_diff
from firmware.trial import TRIAL_RUNNING
from firmware.version import MAJOR, MINOR, PATCH

_RETRY_US = const(2_000_000)  # a repeated (seq, type, payload) within this is a retry
_RX_BUF = const(256)
_MS_US = const(1000)


class Service:
    def __init__(self, app):
        self.app = app
        self.board = app.board
        self._rx = bytearray(_RX_BUF)
        self._rx_view = memoryview(self._rx)
        self._rx_pos = 0
        self._rx_n = 0
        self.decoder = p.Decoder(self._on_frame, self._on_bad)
        # (type, seq, crc) of the command in the mailbox, awaiting its reply
        self._pending = None  # type: tuple | None
        self._last_key = None  # (type, seq, payload crc) of the last command answered
        self._last_reply = b""
        self._last_us = 0
        self._now_us = 0
        self._booted = 0
        self._svc_us = None
        self._up_us = 0
        self.uptime_ms = 0
        self.frames_tx = 0
        self.store = GainStore(self.board.fs_root)
        self._load_gains()

    def _load_gains(self):
        app = self.app
        status = self.store.load()
        gains = self.store.gains
        if status != LOADED or gains is None:
            gains = app.config.default_gains_q23
        try:
            app.pid.set_gains(gains[0], gains[1], gains[2])
        except ValueError:  # valid record, but not at this rate and filter
            status = REFUSED
            gains = app.config.default_gains_q23
            app.pid.set_gains(gains[0], gains[1], gains[2])
        self.store_status = status
        # faults owned by the main loop, or'ed into what the control step reports: nothing
        # saved yet (a new board) runs the defaults and is no fault; an unreadable record is
        app._svc_faults = FAULT_STORE if status >= CORRUPT else 0
        if getattr(self.board, "wdt_reset", 0):
            app._svc_faults |= FAULT_WATCHDOG

    def poll(self, now_us):
        self._now_us = now_us
        self._count_uptime(now_us)
        if not self._booted:
            self._booted = 1
            boot = struct.pack(p.MESSAGE[p.T_BOOT], MAJOR, MINOR, PATCH,
                               self.app.config.rate_hz,
                               1 if getattr(self.board, "wdt_reset", 0) else 0)
            self.board.write_serial(b"\x00" + p.encode(p.T_BOOT, 0, boot))
        pending = self._pending
        if pending is not None and not self.app._req:
            self._finish(pending)
        if self._pending is None:
            self._receive()
        self._send_telemetry()

    def _count_uptime(self, now_us):
        if self._svc_us is not None:
            self._up_us += ticks_diff(now_us, self._svc_us)
            ms = self._up_us // _MS_US
            self.uptime_ms += ms
            self._up_us -= ms * _MS_US
        self._svc_us = now_us

    def _receive(self):
        """Feed the decoder frame by frame, stopping while a command waits in the mailbox."""
        if self._rx_pos >= self._rx_n:
            self._rx_n = self.board.read_serial(self._rx)
            self._rx_pos = 0
        buf = self._rx
        n = self._rx_n
        i = self._rx_pos
        while i < n and self._pending is None:
            start = i
            while i < n and buf[i] != 0:
                i += 1
            if i < n:
                i += 1  # the delimiter ends the frame
            self.decoder.feed(self._rx_view[start:i])
        self._rx_pos = i

    def _send_telemetry(self):
        app = self.app
        r = app._tr
        while r != app._tw:
            self.board.write_serial(memoryview(app._slots[r])[: app._slot_len[r]])
            self.frames_tx += 1
            r = (r + 1) & app._slot_mask
            app._tr = r

    def _send(self, frame, ftype, seq, crc):
        self._last_key = (ftype, seq, crc)
        self._last_reply = frame
        self._last_us = self._now_us
        self.board.write_serial(frame)

    def _on_bad(self, error, ftype, seq):
        if ftype >= 0 and seq >= 0:  # the host retries at once on a bad-CRC NAK
            self.board.write_serial(p.pack_nak(ftype, seq, error))

    def _on_frame(self, ftype, seq, payload):
        self.app.fs.heard()
        crc = p.crc16(payload, 0, len(payload))
        key = (ftype, seq, crc)
        if key == self._last_key and ticks_diff(self._now_us, self._last_us) < _RETRY_US:
            self.board.write_serial(self._last_reply)  # a retry: answer, do not act again
            return
        if ftype not in p.REQUEST:
            self._send(p.pack_nak(ftype, seq, p.E_NOT_RESPONSE), ftype, seq, crc)
            return
        values = p.unpack_request(ftype, payload)
        bad = self.decoder.check(ftype, values)  # counts out_of_range
        reply = None
        if bad < 0:
            bad, reply = self._command(ftype, seq, values)
            if bad >= 0:  # within the wire's ranges, outside this board's
                self.decoder.out_of_range += 1
        if bad >= 0:
            self._send(p.pack_nak(ftype, seq, p.E_OUT_OF_RANGE, bad), ftype, seq, crc)
        elif reply is not None:
            self._send(reply, ftype, seq, crc)
        else:
            self._pending = key

    def _finish(self, pending):
        app = self.app
        ftype, seq, crc = pending
        self._pending = None
        err = app._req_result
        if err:
            frame = p.pack_nak(ftype, seq, err, app._req_field)
        elif ftype == p.T_CLEAR_FAULTS:
            frame = p.pack_ack(ftype, seq, (app._req_out | self._clear_svc_faults(),))
        else:
            frame = p.pack_ack(ftype, seq)
        self._send(frame, ftype, seq, crc)
        if ftype == p.T_REPL and not err:
            app.quit = 1

    def _clear_svc_faults(self):
        app = self.app
        app._svc_faults &= FAULT_STORE  # the store flag stays until a good save
        return app._svc_faults

    def _post(self, ftype, values):
        app = self.app
        app._req_vals = values
        app._req_field = p.NO_FIELD
        app._req = ftype  # last: the control step acts on it from here on
        return -1, None

    def _command(self, ftype, seq, values):
        """Check and run one in-range command: (bad field or -1, reply frame or None to post)."""
        app = self.app
        if ftype == p.T_PING:
            return -1, p.pack_ack(ftype, seq, (p.VERSION, MAJOR, MINOR, PATCH,
                                               app.config.rate_hz, p.MAX_FRAME, app.conn_id))
        if ftype == p.T_GET_GAINS:
            return -1, p.pack_ack(ftype, seq, app.pid.gains_q23())
        if ftype == p.T_STATUS:
            return -1, p.pack_ack(ftype, seq, self._status())
        if ftype == p.T_CONFIG:
            return -1, p.pack_ack(ftype, seq, self._config())
        if ftype == p.T_COUNTERS:
            return -1, p.pack_ack(ftype, seq, self._counters())
        if ftype == p.T_RELAY_RESULT:  # the last relay test's sums (state: running, done, ...)
            return -1, p.pack_ack(ftype, seq, app._relay.result())
        if ftype == p.T_SET_GAINS:
            if app.trial.state == TRIAL_RUNNING:  # the trial's fallback would be lost
                return -1, p.pack_nak(ftype, seq, p.E_BUSY)
            return self._set_gains(ftype, seq, values)
        if ftype == p.T_KEEP:
            return self._post(ftype, values)
        if ftype == p.T_SAVE_GAINS:
            return -1, self._save(ftype, seq, values)
        if ftype == p.T_STREAM:
            app._decim = values[1]
            app._decim_n = 0
            app._stream = values[0]
            return -1, p.pack_ack(ftype, seq)
        refuse = 0 if ftype == p.T_SET_SETPOINT and values[0] == 0 else self._refuse(ftype)
        if refuse:  # the state forbids it: say so before checking its values against the state
            return -1, p.pack_nak(ftype, seq, refuse)
        stale = stale_field(ftype, values, app.conn_id)
        if stale >= 0:  # made before the motor last came to rest: a replay, or a late copy
            return -1, p.pack_nak(ftype, seq, p.E_STALE, stale)
        if ftype == p.T_SET_SETPOINT:
            if not 0 <= values[0] <= app._setpoint_max_q4:
                return 0, None
        elif _is_test(ftype):
            bad = self._configure(ftype, values)
            if bad >= 0:
                return bad, None
        elif ftype == p.T_RELAY:
            bad = self._configure_relay(values)
            if bad >= 0:
                return bad, None
        elif ftype == p.T_TRIAL:
            return self._prepare_trial(values)
        return self._post(ftype, values)

    def _prepare_trial(self, values):
        """The trial's and the fallback's coefficients, made here where allocating is fine."""
        app = self.app
        if app.mode != MODE_SPEED or app.target_q4 <= 0:
            return p.NO_FIELD, None  # no speed held to try the gains at: set a setpoint first
        cfg = app.config
        try:
            trial = step_coefficients(values[0], values[1], values[2], cfg.rate_hz,
                                      cfg.d_filter_hz)
        except ValueError:  # kd too large for this rate and filter
            return 2, None
        g = app.pid.gains_q23()
        fallback = step_coefficients(g[0], g[1], g[2], cfg.rate_hz, cfg.d_filter_hz)
        return self._post(p.T_TRIAL, (trial, fallback, max(1, self._steps(values[3])),
                                      values[4], values[5]))

    def _refuse(self, ftype):
        """The error code for a command the present state forbids, else 0 (the control step
        checks again when it takes the command)."""
        if (ftype != p.T_SET_SETPOINT and ftype != p.T_RELAY and ftype != p.T_TRIAL
                and not _is_test(ftype)):
            return 0
        app = self.app
        if app.fs.faults & BLOCKING:
            return p.E_FAULT_ACTIVE
        if app.mode == MODE_EXCITE or app.mode == MODE_RELAY:
            return p.E_BUSY
        if ftype != p.T_SET_SETPOINT and app.trial.state == TRIAL_RUNNING:
            return p.E_BUSY  # the trial's verdict first
        return 0

    def _set_gains(self, ftype, seq, values):
        try:
            self.app.pid.set_gains(values[0], values[1], values[2])
        except ValueError:  # the range table is inclusive; the Pid also bounds kd by the rate
            lims = p.RANGES[ftype]
            for i in range(3):
                if values[i] >= lims[i][1]:
                    return i, None
            return 2, None
        return -1, p.pack_ack(ftype, seq)

    def _save(self, ftype, seq, values):
        """Store the running gains if they are the ones the save names: a host that set them
        before a reset would otherwise store whatever the board booted with."""
        app = self.app
        kp, ki, kd = app.pid.gains_q23()
        if values[0] != kp or values[1] != ki or values[2] != kd:
            return p.pack_nak(ftype, seq, p.E_GAINS_DIFFER)
        if app.rpm_q4 != 0 or app.duty_q27 != 0:
            return p.pack_nak(ftype, seq, p.E_RUNNING)  # flash writes stall the CPU: stop first
        try:
            self.store.save(kp, ki, kd)
        except OSError:
            return p.pack_nak(ftype, seq, p.E_STORE_FAILED)
        app._svc_faults &= ~FAULT_STORE
        self.store_status = LOADED
        return p.pack_ack(ftype, seq)

    def _steps(self, duration_ms):
        return duration_ms * _MS_US // self.app.period_us

    def _configure(self, ftype, values):
        """Prepare the generator for a step/prbs/chirp (none runs); the bad field, or -1."""
        app = self.app
        if values[0] == p.TARGET_LOAD and (app.mode != MODE_SPEED or app.target_q4 <= 0):
            return p.NO_FIELD  # a load needs a speed held against it: set a setpoint first
        if not self._within(values[0], values[1], ftype == p.T_STEP):
            return 1
        amp = values[1]
        cap = self._steps(app.config.test_max_s * _MS_US)
        if ftype == p.T_STEP:
            n = self._steps(values[2])
            if n > cap:
                return 2
            app._step.configure(amp, n)
            app._gen = app._step
        elif ftype == p.T_PRBS:
            if (1 << values[2]) - 1 > cap:
                return 2  # even one step a bit is too long: the order
            if ((1 << values[2]) - 1) * values[4] > cap:
                return 4
            app._prbs.configure(amp, values[2], values[3], values[4])
            app._gen = app._prbs
        else:
            n = max(1, self._steps(values[4]))
            if n > cap:
                return 4
            try:
                app._chirp.configure(amp, values[2], values[3], n, app.period_us)
            except ValueError as exc:
                return 3 if "f1" in exc.args[0] else 2
            app._gen = app._chirp
        return -1

    def _within(self, target, amp, one_sided):
        """Whether operating point +- amp (+ amp only for a step) stays inside the limits.

        Clipping would corrupt the identification: start a duty excitation from a
        closed-loop operating point (set a setpoint first).  A load is checked against the
        duty running now: the duty that holds the speed, moved by the load at once.
        """
        app = self.app
        if target == p.TARGET_SETPOINT:
            center, hi = app.target_q4, app._setpoint_max_q4
        else:
            center, hi = app.duty_q27, app.fs.duty_max_q27
            amp <<= DUTY_AMP_SHIFT
        lo = center + amp if one_sided else center - (amp if amp > 0 else -amp)
        top = center + amp if one_sided else center + (amp if amp > 0 else -amp)
        return 0 <= lo and top <= hi

    def _configure_relay(self, values):
        app = self.app
        amp_q27 = values[0] << DUTY_AMP_SHIFT
        if app.mode != MODE_SPEED or app.target_q4 <= 0:
            return p.NO_FIELD  # no operating point to oscillate around: set a setpoint first
        if app.duty_q27 - amp_q27 < 0 or app.duty_q27 + amp_q27 > app.fs.duty_max_q27:
            return 0  # the relay would clip: Ku from a clipped relay is wrong
        cfg = app.config
        limit_q4 = cfg.relay_limit_rpm * RPM_ONE
        if values[1] >= limit_q4:
            return 1
        app._relay.configure(amp_q27, values[1], cfg.relay_cycles,
                             self._steps(cfg.relay_timeout_ms), limit_q4,
                             min(RPM_MAX_Q4, cfg.overspeed_rpm * RPM_ONE))
        return -1

    def _status(self):
        app = self.app
        d = self.decoder
        return (app.faults(), app.mode, MAJOR, MINOR, PATCH, app.config.rate_hz,
                self.uptime_ms & 0xFFFFFFFF, d.frames_ok, d.bad_crc, d.bad_length,
                d.unknown_type, d.wrong_version, d.out_of_range, self.frames_tx,
                app.tx_dropped, app.hall.state, app.hall.direction, self.store_status,
                app.trial.state, app.trial.reason, _heap_free())

    def _counters(self):
        fs = self.app.fs
        h = self.app.hall
        return (_u16(fs.overruns), _u16(fs.stalls), _u16(fs.overspeed_cuts), _u16(h.glitches),
                _u16(h.invalid), _u16(h.skipped), _u16(h.overruns))

    def _config(self):
        c = self.app.config
        return (c.rate_hz, c.d_filter_hz, c.slew_rpm_per_s, c.pole_pairs, c.hall_n_avg,
                c.hall_timeout_us // _MS_US, c.duty_max_pct, c.duty_slew_pct_per_s,
                c.setpoint_max_rpm, c.overspeed_rpm, c.overspeed_release_rpm, c.stall_duty_pct,
                c.stall_ms, c.comm_timeout_ms, c.comm_ramp_rpm_per_s, c.relay_cycles,
                c.relay_timeout_ms, c.relay_limit_rpm)


def _u16(n):
    return n if n < 0xFFFF else 0xFFFF


def _heap_free():
    """Free heap bytes after a collection (`host flash` warns when little is left after boot);
    0 where the interpreter does not say (CPython)."""
    mem_free = getattr(gc, "mem_free", None)
    if mem_free is None:
        return 0
    gc.collect()
    return mem_free() & 0xFFFFFFFF


def _is_test(ftype):
    return ftype == p.T_STEP or ftype == p.T_PRBS or ftype == p.T_CHIRP
