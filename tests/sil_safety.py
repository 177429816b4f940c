"""Helpers for the safety tests on the emulator: the real firmware scripted in simulated time.

A `Session` drives an `Emulator` without its thread (`host_send` + `run_for`), as a host would: it
streams extended telemetry, holds a setpoint with a ping every `HEARTBEAT_S` (host/board/link.py's
heartbeat) and keeps every reply by sequence number.  `frames(sim)` turns what the board sent into
telemetry rows stamped with board time (which is simulated time: the board boots at 0).
"""

from __future__ import annotations

from typing import NamedTuple

from firmware import protocol_host as p
from firmware.fixedpoint import RPM_ONE
from hil_sim.emulator import Emulator

HEARTBEAT_S = 0.25  # host/board/link.py pings this often while a port is open
_EXT = p.MESSAGE[p.T_TELEM_EXT][0]
_NAK = p.MESSAGE[p.T_NAK][0]


class Row(NamedTuple):
    t_s: float  # board time of the control step
    setpoint_rpm: float
    rpm: float
    duty_u12: int
    faults: int


class Session:
    """One scripted host session on an emulator (opened here, closed by `close`)."""

    def __init__(self, **emulator_kw):
        emulator_kw.setdefault("record", True)
        self.sim = Emulator(**emulator_kw).open()
        self._seq = 0
        self.replies: dict[int, tuple[int, bytes]] = {}  # seq -> (ACK or NAK, payload)
        self._decoder = p.Decoder(self._on_frame)
        self._seen = 0
        self.rows: list[Row] = []
        self.boot_wdt: list[int] = []  # per boot frame: 1 if the watchdog caused the reset
        self._t16 = None
        self.pings_s: list[float] = []  # simulated times the heartbeat pings were sent

    def close(self) -> None:
        self.sim.close()
        self._collect()

    def __enter__(self) -> Session:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def send(self, ftype: int, values: tuple = ()) -> int:
        """Queue one command for the next period; its sequence number.  A command that can
        start the motor gets the board's connection id from a ping first (a few periods)."""
        if ftype in p.CONN_COMMANDS and len(values) < len(p.REQUEST[ftype][1]):
            self._seq = (self._seq + 1) & 0xFF
            values = (*values, conn_id(self.sim, self._seq))
        self._seq = (self._seq + 1) & 0xFF
        self.sim.host_send(p.pack_command(ftype, self._seq, values))
        return self._seq

    def reply(self, seq: int) -> tuple[int, tuple]:
        """(T_ACK, reply fields) or (T_NAK, (command, error, field)) of command `seq`."""
        self._collect()
        rtype, payload = self.replies[seq]
        if rtype == p.T_NAK:
            return rtype, p.unpack(_NAK, payload)
        return rtype, p.unpack_reply(payload[0], payload)

    def run(self, seconds: float, heartbeat: bool = True) -> None:
        """Advance `seconds` of simulated time, pinging every HEARTBEAT_S if `heartbeat`."""
        if not heartbeat:
            self.sim.run_for(seconds)
            return
        end_s = self.sim.t_s + seconds
        while self.sim.t_s < end_s - 1e-9:
            self.sim.run_for(min(HEARTBEAT_S, end_s - self.sim.t_s))
            self.pings_s.append(self.sim.t_s)
            self.send(p.T_PING)

    def stream_and_hold(self, setpoint_rpm: float) -> None:
        """Stream and set the setpoint in one period (the connection id learnt before)."""
        self._seq = (self._seq + 1) & 0xFF
        conn = conn_id(self.sim, self._seq)
        self.send(p.T_STREAM, (p.STREAM_EXT, 1))
        self.send(p.T_SET_SETPOINT, (round(setpoint_rpm * RPM_ONE), conn))

    def telemetry(self) -> list[Row]:
        self._collect()
        return self.rows

    def _collect(self) -> None:
        data, self._seen = self.sim.tx_log.since(self._seen)
        self._decoder.feed(data)

    def _on_frame(self, ftype: int, seq: int, payload: memoryview) -> None:
        if ftype in (p.T_ACK, p.T_NAK):
            self.replies[seq] = (ftype, bytes(payload))
        elif ftype == p.T_BOOT:  # its last field: the watchdog caused the reset
            self.boot_wdt.append(p.unpack(p.MESSAGE[p.T_BOOT][0], payload)[-1])
        elif ftype == p.T_TELEM_EXT:
            t16, sp, rpm, duty_faults, faults, _, _, _ = p.unpack(_EXT, payload)
            self.rows.append(Row(self._unwrap(t16), sp / RPM_ONE, rpm / RPM_ONE,
                                 duty_faults >> 4, faults))

    def _unwrap(self, t16: int) -> float:
        """16-bit µs stamps -> board seconds (the first frame comes < 65 ms after boot)."""
        if self._t16 is None:
            self._t_us = t16
        else:
            self._t_us += (t16 - self._t16) & 0xFFFF
        self._t16 = t16
        return self._t_us * 1e-6


def conn_id(sim: Emulator, seq: int = 0xFE) -> int:
    """The board's present connection id, from a ping answered within a few periods: what a
    command that can start the motor must carry (host/board/link.py adds it the same way)."""
    found: list[int] = []

    def on_frame(ftype: int, rseq: int, payload: memoryview) -> None:
        if ftype == p.T_ACK and rseq == seq and payload[0] == p.T_PING:
            found.append(p.unpack_reply(p.T_PING, payload)[-1])

    start = len(sim.tx_log)
    sim.host_send(p.pack_command(p.T_PING, seq, ()))
    for _ in range(20):
        sim.run_for(sim.period_us * 1e-6)
        p.Decoder(on_frame).feed(bytes(sim.tx_log[start:]))
        if found:
            return found[-1]
    raise AssertionError("the board did not answer ping")


def first(rows, cond, after_s: float = 0.0):
    """The first row (or trace entry, by its t_s in [0]) at or after after_s that meets cond."""
    for row in rows:
        if row[0] >= after_s - 1e-9 and cond(row):
            return row
    return None


# -- power cuts during a gains save ------------------------------------------------------------

GAIN_SETS = ((20_000, 90_000, 300), (30_000, 60_000, 0))  # q23; both valid at 200 Hz
_FILLER_BYTES = 300  # > the App's 256-byte read: the save waits in the board's receive buffer


def save_frames(s: Session, gains: tuple[int, int, int]) -> bytes:
    """set_gains, pings past the App's read buffer, then save_gains, as wire bytes.

    The App reads 256 bytes per service: the first period stages the gains and answers the
    pings; the save is decoded by the next service, the one the power cut lands in."""
    out = bytearray()
    for ftype, values in [(p.T_SET_GAINS, gains)] + [(p.T_PING, ())] * 60:
        s._seq = (s._seq + 1) & 0xFF
        out += p.pack_command(ftype, s._seq, values)
        if len(out) > _FILLER_BYTES:
            break
    s._seq = (s._seq + 1) & 0xFF
    return bytes(out + p.pack_command(p.T_SAVE_GAINS, s._seq, gains))


def read_back(s: Session) -> tuple[tuple[int, int, int], int]:
    """(gains in force, faults) from GET_GAINS and STATUS."""
    g, st = s.send(p.T_GET_GAINS), s.send(p.T_STATUS)
    s.run(0.03, heartbeat=False)
    (kind_g, gains), (kind_s, status) = s.reply(g), s.reply(st)
    assert kind_g == kind_s == p.T_ACK
    return tuple(gains), status[0]


def cut_during_save(s: Session, gains, delay_s: float, off_s: float = 0.02):
    """Save `gains`, kill the firmware `delay_s` (wall) after the T that runs the save, boot
    again; (gains in force after the reboot, faults)."""
    s.sim.host_send(save_frames(s, gains))
    s.sim.run_for(s.sim.period_us * 1e-6)  # stages the gains; the save is left waiting
    s.sim.power_cut(off_s=off_s, during_service_s=delay_s)
    s.sim.run_for(off_s + 2 * s.sim.period_us * 1e-6)
    return read_back(s)


def power_cut_sweep(n_cuts: int, max_delay_s: float = 2e-3, board_dir=None,
                    flash: bool = True) -> dict:
    """n_cuts saves, each cut at a delay swept over [0, max_delay_s]; the outcome counts.

    A clean save first; then each save alternates between GAIN_SETS, so "old" and "new" always
    differ; anything else read back, or the store flag (defaults in use), counts as corrupt."""
    counts = {"old": 0, "new": 0, "corrupt": 0, "first_new_delay_s": None, "last_old_delay_s": 0}
    with Session(board_dir=board_dir, flash=flash, baud=None, record=False) as s:
        s.sim.host_send(save_frames(s, GAIN_SETS[1]))  # a good record to fall back on
        s.run(0.05, heartbeat=False)
        old, faults = read_back(s)
        assert old == GAIN_SETS[1] and not faults & p.FAULT_STORE, (old, faults)
        for k in range(n_cuts):
            new = GAIN_SETS[k % 2] if GAIN_SETS[k % 2] != old else GAIN_SETS[(k + 1) % 2]
            delay_s = max_delay_s * k / max(1, n_cuts - 1)
            got, faults = cut_during_save(s, new, delay_s)
            store_ok = not faults & p.FAULT_STORE
            if got == new and store_ok:
                counts["new"] += 1
                if counts["first_new_delay_s"] is None:
                    counts["first_new_delay_s"] = delay_s
                old = new
            elif got == old and store_ok:
                counts["old"] += 1
                counts["last_old_delay_s"] = delay_s
            else:
                counts["corrupt"] += 1
                counts.setdefault("corrupt_examples", []).append((delay_s, got, faults))
        counts["boots"] = s.sim.fw.boots
    return counts


# -- the port lost during a capture -------------------------------------------------------------

LOSSES = ("link cut", "power cut", "emulator gone")


def capture_with_loss(out_path, loss: str, after_s: float, seed: int = 1) -> dict:
    """`host capture` (in this process) from an emulator at 4x, disrupted `after_s` wall
    seconds in: the cable cut, the power cut, or the emulator (and its pty) gone.  Returns
    the exit status, stderr and the parsed partial log's facts."""
    import threading

    from hosttools import run

    from host.files.runlog import read_run

    sim = Emulator(seed=seed, speed=4.0).start()
    actions = {"link cut": lambda: sim.link_cut(True), "power cut": lambda: sim.power_cut(),
               "emulator gone": sim.close}
    timer = threading.Timer(after_s, actions[loss])
    try:
        timer.start()
        r = run("capture", sim.port, "--seconds", "4", "-o", str(out_path))
    finally:
        timer.cancel()
        sim.close()
    log = read_run(out_path)
    return {"returncode": r.returncode, "stderr": r.stderr, "rows": len(log.t_s),
            "frames": int(log.meta["frames"]), "lost": int(log.meta["lost"]),
            "lost_before": int(log.lost_before.sum()), "stop_reason": log.meta["stop_reason"]}
