"""The main loop's half of the application: the serial link, the commands, the gain store.

    svc = Service(app)     # App builds it: loads the gains, then waits for bytes
    svc.poll(now_us)       # = app.service(now_us): one pass of the main loop (may allocate)

One pass counts the uptime, sends the boot frame once, answers the command the control step
has just taken from the mailbox, decodes further frames (none while the mailbox is full),
and sends the telemetry frames the control step queued in the ring.  A command is checked
whole (the protocol's ranges, then this board's), prepared (generator coefficients), and
either answered at once or posted to the mailbox (`app.post`).  Service keeps its own state
(the link, the pending reply, the uptime, the gain store) and reaches the control side only
through the interface firmware/app.py's docstring lists.
"""

import gc
import struct

from firmware import protocol as p
from firmware.config import ms_steps
from firmware.failsafe import BLOCKING
from firmware.fixedpoint import DUTY_AMP_SHIFT, MS_US, RPM_MAX_Q4, RPM_ONE, const
from firmware.pid import step_coefficients
from firmware.protocol import FAULT_STORE, FAULT_WATCHDOG, stale_field
from firmware.store import CORRUPT, LOADED, REFUSED, GainStore
from firmware.ticks import ticks_diff
from firmware.version import MAJOR, MINOR, PATCH

_RETRY_US = const(2_000_000)  # a repeated (seq, type, payload) within this is a retry
_RX_BUF = const(256)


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
        # the gains: the stored set or table if it loads and fits this rate and filter, else
        # the defaults
        self._tab = None  # firmware/table.py's Tables, once a table is used
        self.store = GainStore(self.board.fs_root)
        status = self.store.load()
        gains = self.store.gains or app.config.default_gains_q23
        try:
            if self.store.table is not None:
                from firmware.table import unpack

                app.pid.stage(self._tables().build(unpack(self.store.table)))
            else:
                app.pid.set_gains(gains[0], gains[1], gains[2])
        except ValueError:  # valid record, but not at this rate and filter
            status = REFUSED
            gains = app.config.default_gains_q23
            app.pid.set_gains(gains[0], gains[1], gains[2])
        self.store_status = status
        # faults owned by the main loop, or'ed into what the control step reports: nothing
        # saved yet (a new board) runs the defaults and is no fault; an unreadable record is
        app.svc_faults = FAULT_STORE if status >= CORRUPT else 0
        if getattr(self.board, "wdt_reset", 0):
            app.svc_faults |= FAULT_WATCHDOG

    def poll(self, now_us):
        self._now_us = now_us
        if self._svc_us is not None:
            self._up_us += ticks_diff(now_us, self._svc_us)
            ms = self._up_us // MS_US
            self.uptime_ms += ms
            self._up_us -= ms * MS_US
        self._svc_us = now_us
        if not self._booted:
            self._booted = 1
            boot = struct.pack(p.MESSAGE[p.T_BOOT], MAJOR, MINOR, PATCH,
                               self.app.config.rate_hz,
                               1 if getattr(self.board, "wdt_reset", 0) else 0)
            self.board.write_serial(b"\x00" + p.encode(p.T_BOOT, 0, boot))
        pending = self._pending
        if pending is not None and not self.app.req:
            self._finish(pending)
        if self._pending is None:
            self._receive()
        self.frames_tx += self.app.send_telemetry(self.board.write_serial)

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

    def _send(self, data, key):
        """Send the reply to the command `key` (type, seq, payload crc), kept for its retries."""
        self._last_key = key
        self._last_reply = data
        self._last_us = self._now_us
        self.board.write_serial(data)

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
            self._send(p.pack_nak(ftype, seq, p.E_NOT_RESPONSE), key)
            return
        values = p.unpack_request(ftype, payload)
        bad = self.decoder.check(ftype, values)  # counts out_of_range
        reply = None
        if bad < 0:
            bad, reply = self._command(ftype, seq, values)
            if bad >= 0:  # within the wire's ranges, outside this board's
                self.decoder.out_of_range += 1
        if bad >= 0:
            self._send(p.pack_nak(ftype, seq, p.E_OUT_OF_RANGE, bad), key)
        elif reply is not None:
            self._send(reply, key)
        else:
            self._pending = key

    def _finish(self, key):
        """Answer the command `key` the control step has taken from the mailbox."""
        app = self.app
        ftype, seq = key[0], key[1]
        self._pending = None
        err = app.req_err
        if err:
            data = p.pack_nak(ftype, seq, err, app.req_field)
        elif ftype == p.T_CLEAR_FAULTS:
            app.svc_faults &= FAULT_STORE  # the store flag stays until a good save
            data = p.pack_ack(ftype, seq, (app.req_out | app.svc_faults,))
        else:  # a trial's ACK: the connection id it runs under, which its keep must carry
            data = p.pack_ack(ftype, seq, (app.conn_id,) if ftype == p.T_TRIAL else ())
        self._send(data, key)
        if ftype == p.T_REPL and not err:
            app.quit = 1

    def _post(self, ftype, values):
        self.app.post(ftype, values)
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
            return -1, p.pack_ack(ftype, seq, app.relay.result())
        if ftype == p.T_SET_GAINS:
            if app.trial.running():  # the trial's fallback would be lost
                return -1, p.pack_nak(ftype, seq, p.E_BUSY)
            return self._set_gains(ftype, seq, values)
        if ftype == p.T_TABLE:
            if values[0] and app.trial.running():  # the trial's fallback would be lost
                return -1, p.pack_nak(ftype, seq, p.E_BUSY)
            bad, table = self._tables().point(values, app.conn_id)
            if table is not None:
                app.pid.stage(table)  # replaces the gains, as set_gains
            return bad, None if bad >= 0 else p.pack_ack(ftype, seq)
        if ftype == p.T_GET_TABLE:
            t = app.pid.source()
            if isinstance(t, tuple):  # one gain set: no table code to load
                return -1, p.pack_ack(ftype, seq, (0, 0xFF, 0, 0, 0, 0))
            from firmware.table import reply

            return -1, p.pack_ack(ftype, seq, reply(t, values[0], app.pid.schedule is t))
        if ftype == p.T_SAVE_GAINS:
            return -1, self._save(ftype, seq, values)
        if ftype == p.T_STREAM:
            app.stream(values[0], values[1])
            return -1, p.pack_ack(ftype, seq)
        refuse = 0 if ftype == p.T_SET_SETPOINT and values[0] == 0 else self._refuse(ftype)
        if refuse:  # the state forbids it: say so before checking its values against the state
            return -1, p.pack_nak(ftype, seq, refuse)
        stale = stale_field(ftype, values, app.conn_id)
        if stale >= 0:  # made before the motor last came to rest: a replay, or a late copy
            return -1, p.pack_nak(ftype, seq, p.E_STALE, stale)
        if ftype == p.T_SET_SETPOINT:
            if not 0 <= values[0] <= app.setpoint_max_q4:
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
        if not app.speed_held():
            return p.NO_FIELD, None  # no speed held to try the gains at: set a setpoint first
        cfg = app.config
        if values[6]:  # the table held by T_TABLE (run 0) since the motor last rested, once
            tab = self._tab
            if tab is None or tab.held is None or tab.conn_id != app.conn_id:
                return 6, None
            trial = tab.held
            tab.held = None
        else:
            try:
                trial = step_coefficients(values[0], values[1], values[2], cfg.rate_hz,
                                          cfg.d_filter_hz)
            except ValueError:  # kd too large for this rate and filter
                return 2, None
        # the fallback is what runs, whole: a gain set's coefficients, or a table
        return self._post(p.T_TRIAL, (trial, app.pid.source(), max(1, self._steps(values[3])),
                                      values[4], values[5], values[7]))

    def _refuse(self, ftype):
        """The error code for a command the present state forbids, else 0 (the control step
        checks again when it takes the command): for the commands that can start the motor
        or a trial; a keep is the trial's own."""
        if ftype == p.T_KEEP or ftype not in p.CONN_COMMANDS:
            return 0
        app = self.app
        if app.fs.faults & BLOCKING:
            return p.E_FAULT_ACTIVE
        if app.testing():
            return p.E_BUSY
        if ftype != p.T_SET_SETPOINT and app.trial.running():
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

    def _tables(self):
        if self._tab is None:
            from firmware.table import Tables

            self._tab = Tables(self.app.config.rate_hz, self.app.config.d_filter_hz)
        return self._tab

    def _save(self, ftype, seq, values):
        """Store what runs if it is what the save names (a table: by its first point's gains):
        a host that set them before a reset would otherwise store whatever the board booted
        with."""
        app = self.app
        t = app.pid.source()
        table = None if isinstance(t, tuple) else t.points
        kp, ki, kd = table[0][1:] if table else app.pid.gains_q23()
        if values[0] != kp or values[1] != ki or values[2] != kd:
            return p.pack_nak(ftype, seq, p.E_GAINS_DIFFER)
        if app.rpm_q4 != 0 or app.duty_q27 != 0:
            return p.pack_nak(ftype, seq, p.E_RUNNING)  # flash writes stall the CPU: stop first
        try:
            if table:
                from firmware.table import pack

                self.store.write(pack(table))
            else:
                self.store.save(kp, ki, kd)
        except OSError:
            return p.pack_nak(ftype, seq, p.E_STORE_FAILED)
        app.svc_faults &= ~FAULT_STORE
        self.store_status = LOADED
        return p.pack_ack(ftype, seq)

    def _steps(self, ms):
        return ms_steps(ms, self.app.period_us)

    def _configure(self, ftype, values):
        """Prepare the generator for a step/prbs/chirp (none runs); the bad field, or -1."""
        app = self.app
        if values[0] == p.TARGET_LOAD and not app.speed_held():
            return p.NO_FIELD  # a load needs a speed held against it: set a setpoint first
        if not self._within(ftype, values):
            return 1
        amp = values[1]
        cap = self._steps(app.config.test_max_s * MS_US)
        if ftype == p.T_STEP:
            n = self._steps(values[2])
            if n > cap:
                return 2
            app.generator(ftype).configure(amp, n)
        elif ftype == p.T_PRBS:
            if (1 << values[2]) - 1 > cap:
                return 2  # even one step a bit is too long: the order
            if ((1 << values[2]) - 1) * values[4] > cap:
                return 4
            app.generator(ftype).configure(amp, values[2], values[3], values[4])
        else:
            n = max(1, self._steps(values[4]))
            if n > cap:
                return 4
            try:
                app.generator(ftype).configure(amp, values[2], values[3], n, app.period_us)
            except ValueError as exc:
                return 3 if exc.args[0] == "f1_mhz" else 2
        return -1

    def _within(self, ftype, values):
        """Whether the test's operating point +- its amplitude (+ only, for a step) stays
        inside the limits.

        Clipping would corrupt the identification: start a duty excitation from a
        closed-loop operating point (set a setpoint first).  A load is checked against the
        duty running now: the duty that holds the speed, moved by the load at once.
        """
        app = self.app
        amp = values[1]
        one_sided = ftype == p.T_STEP
        if values[0] == p.TARGET_SETPOINT:
            center, hi = app.target_q4, app.setpoint_max_q4
        else:
            center, hi = app.duty_q27, app.fs.duty_max_q27
            amp <<= DUTY_AMP_SHIFT
        lo = center + amp if one_sided else center - (amp if amp > 0 else -amp)
        top = center + amp if one_sided else center + (amp if amp > 0 else -amp)
        return 0 <= lo and top <= hi

    def _configure_relay(self, values):
        app = self.app
        amp_q27 = values[0] << DUTY_AMP_SHIFT
        if not app.speed_held():
            return p.NO_FIELD  # no operating point to oscillate around: set a setpoint first
        if app.duty_q27 - amp_q27 < 0 or app.duty_q27 + amp_q27 > app.fs.duty_max_q27:
            return 0  # the relay would clip: Ku from a clipped relay is wrong
        cfg = app.config
        limit_q4 = cfg.relay_limit_rpm * RPM_ONE
        if values[1] >= limit_q4:
            return 1
        app.relay.configure(amp_q27, values[1], cfg.relay_cycles,
                             self._steps(cfg.relay_timeout_ms), limit_q4,
                             min(RPM_MAX_Q4, cfg.overspeed_rpm * RPM_ONE))
        return -1

    def _status(self):
        app = self.app
        d = self.decoder
        # free heap bytes after a collection (`host flash` warns when little is left after
        # boot); 0 where the interpreter does not say (CPython)
        heap_free = 0
        if hasattr(gc, "mem_free"):
            gc.collect()
            heap_free = gc.mem_free() & 0xFFFFFFFF
        return (app.faults(), app.mode, MAJOR, MINOR, PATCH, app.config.rate_hz,
                self.uptime_ms & 0xFFFFFFFF, d.frames_ok, d.bad_crc, d.bad_length,
                d.unknown_type, d.wrong_version, d.out_of_range, self.frames_tx,
                app.tx_dropped, app.hall.state, app.hall.direction, self.store_status,
                app.trial.state, app.trial.reason, heap_free)

    def _counters(self):
        fs = self.app.fs
        h = self.app.hall
        return (_u16(fs.overruns), _u16(fs.stalls), _u16(fs.overspeed_cuts), _u16(h.glitches),
                _u16(h.invalid), _u16(h.skipped), _u16(h.overruns))

    def _config(self):
        c = self.app.config
        return (c.rate_hz, c.d_filter_hz, c.slew_rpm_per_s, c.pole_pairs, c.hall_n_avg,
                c.hall_timeout_us // MS_US, c.duty_max_pct, c.duty_slew_pct_per_s,
                c.setpoint_max_rpm, c.overspeed_rpm, c.overspeed_release_rpm, c.stall_duty_pct,
                c.stall_ms, c.comm_timeout_ms, c.comm_ramp_rpm_per_s, c.relay_cycles,
                c.relay_timeout_ms, c.relay_limit_rpm)


def _u16(n):
    return n if n < 0xFFFF else 0xFFFF


def _is_test(ftype):
    return ftype == p.T_STEP or ftype == p.T_PRBS or ftype == p.T_CHIRP
