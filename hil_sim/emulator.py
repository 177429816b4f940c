"""The lockstep engine: a plant model and the real firmware, one control period at a time.

Each period of ``period_us`` simulated microseconds (docs/sil.md has the timeline):

1. scheduled actions (faults, brake, power) due by now run;
2. the plant advances one period holding the duty of the previous D reply (the duty the
   control step computed at the start of the period, as a board's PWM holds it);
3. the period's hall edges, the brake and the host's bytes (pty -> serial line) go to the
   firmware in a T message stamped with the end of the period;
4. its D reply gives the duty for the next period and the bytes for the host (serial line ->
   pty); `liveness` is watched for a hung control loop.

A control step's output therefore first shows in the speed it measures one period later: the
one-period actuation delay of a sampled loop.  Simulated time runs as fast as it can
(``speed=None``) or at ``speed`` times the wall clock (``realtime=True`` is ``speed=1``); a
paced board's comm timeout is ``speed`` times the firmware's (`board_comm_timeout_ms`), so a
host that heartbeats in wall time gets the wall time a real board gives it.  All
randomness comes from ``seed``: with the same host bytes at the same simulated times, two runs
send the host the same bytes.
"""

from __future__ import annotations

import heapq
import itertools
import pathlib
import random
import shutil
import tempfile
import threading
import time

from firmware.boards.sil import EDGES_MAX, RX_MAX
from firmware.config import Config
from hil_sim import board_folder
from hil_sim.firmware_proc import FirmwareError, FirmwareProcess
from hil_sim.motor import RoadLoad
from hil_sim.pty_port import PtyPort
from hil_sim.serial_line import SerialLine
from hil_sim.tail import TX_LOG_BYTES, ByteTail

DUTY_U16_FULL = 65535  # duty_u16 as MicroPython's PWM reads it: 65535 is always on
_LAG_RESET_S = 0.25  # further behind the wall clock than this: stop trying to catch up
_PACE_SLICE_S = 0.002  # sleep when this far ahead of the wall clock
_COMM_TIMEOUT_MAX_MS = 1_000_000  # ms_steps(ms, period) keeps ms * 1000 inside 2**30


class Emulator:
    """The emulated board behind a pty; a context manager that runs it in a thread.

    Parameters
    ----------
    plant : str or plant object
        A `hil_sim.plants.make_plant` name (``bench``, ``road``, ``paper``) or an object with
        ``advance(duty, dt_us) -> [(t_us, state)]`` (absolute stamps) and ``rpm``.
    seed : int
        Seeds the plant, the serial-line faults and the hall dropout.
    board_dir : path or None
        The board folder (its flash); None is a fresh temporary one, removed at close.
    realtime, speed : bool, float or None
        Pacing: simulated seconds per wall second (None: as fast as possible).  The board's
        comm timeout follows it (`board_comm_timeout_ms`; `comm_timeout_ms` holds it).
    rate_hz : int
        The lockstep rate; the firmware's control rate must be equal (or a divisor).
    baud : int or None
        The serial line rate in both directions (None: unlimited).
    flash : bool
        Copy the firmware into board_dir first (a given folder keeps its other files).
    main_py, firmware_src : path or None
        What to flash (default: the repository's firmware/ and its main.py).
    hang_after_s : float
        Simulated time without a liveness advance that counts as a hung control loop.
    watchdog_s : float or None
        Reboot the firmware after this long hung or dead, as machine.WDT would (None: never).
    record : bool
        Keep (t_s, true rpm, duty_u16) of every period in `trace`.
    plant_options : dict
        Passed to make_plant.
    tx_log_bytes : int
        How many of the latest bytes delivered towards the host `tx_log` keeps (`tx_log.total`
        counts them all): a bound, so an emulator served for hours does not grow.
    """

    def __init__(self, plant="bench", seed=1, board_dir=None, realtime=False, speed=None,
                 rate_hz=200, baud=115200, flash=True, main_py=None, firmware_src=None,
                 hang_after_s=0.1, watchdog_s=None, record=False, plant_options=None,
                 micropython=None, heapsize=None, reply_timeout_s=5.0,
                 tx_log_bytes=TX_LOG_BYTES):
        if 1_000_000 % rate_hz:
            raise ValueError("rate_hz must divide 1e6 (a whole number of microseconds)")
        self.seed = seed
        self.period_us = 1_000_000 // rate_hz
        self.speed = 1.0 if realtime else speed
        self.plant = _make_plant(plant, seed, plant_options or {})
        self._tmp_dir = None if board_dir else tempfile.mkdtemp(prefix="sil-board-")
        self.board_dir = pathlib.Path(board_dir or self._tmp_dir).resolve()
        self._flash = (firmware_src or board_folder.FIRMWARE_SRC, main_py) if flash else None
        self._folder_lock = board_folder.FolderLock(self.board_dir)
        self.comm_timeout_ms = board_comm_timeout_ms(self.speed)
        self.fw = FirmwareProcess(self.board_dir, micropython, heapsize, reply_timeout_s,
                                  None if self.comm_timeout_ms == Config.comm_timeout_ms
                                  else self.comm_timeout_ms)
        self.rx_line = SerialLine(baud, seed=_derive(seed, "rx"))
        self.tx_line = SerialLine(baud, seed=_derive(seed, "tx"))
        self._edge_rng = random.Random(_derive(seed, "halls"))
        self.hall_dropout_rate = 0.0
        self.hang_after_us = int(hang_after_s * 1e6)
        self.watchdog_us = None if watchdog_s is None else int(watchdog_s * 1e6)
        self.pty: PtyPort | None = None
        self.t_us = 0  # simulated time, from 0 at construction
        self.duty_u16 = 0
        self.brake = 0
        self.liveness = None
        self.events: list[tuple[float, str, str]] = []  # (t_s, kind, detail)
        self.trace: list[tuple[float, float, int]] | None = [] if record else None
        self.tx_log = ByteTail(tx_log_bytes)  # the last bytes delivered towards the host
        self._host_in = bytearray()  # bytes from host_send, as if read from the pty
        self._edge_backlog: list[tuple[int, int]] = []
        self._boot_us = 0
        self._power_on_us: int | None = None  # while the power is off: when it comes back
        self._down_since_us: int | None = None  # firmware dead or hung since (watchdog)
        self._stall_us = 0
        self._hung = False
        self._schedule: list = []
        self._schedule_seq = itertools.count()
        self._lock = threading.Lock()
        self._close_lock = threading.Lock()  # one close at a time: each step of it once
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None  # what stopped the thread, if anything
        self.wall_s = 0.0  # wall time running (pacing included)
        self.busy_s = 0.0  # wall time stepping: sim time / busy_s is the speed it could run
        self.lag_resets = 0

    # -- lifetime ------------------------------------------------------------------------

    def open(self) -> Emulator:
        """Take the board folder, flash it, create the pty and boot the firmware.

        Without start() no thread runs: step it with run_for.  Pair with close().
        """
        self._folder_lock.acquire()
        if self._flash is not None:
            board_folder.flash(self.board_dir, *self._flash)
        self.pty = PtyPort()
        self._boot()
        return self

    def start(self) -> Emulator:
        """open(), then serve in a background thread until close()."""
        if self.pty is None:
            self.open()
        self._thread = threading.Thread(target=self._serve, name="emulator", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop the thread, quit the firmware, close the pty; idempotent and safe from two
        threads at once (a test's timer pulling the emulator away while its `finally` closes
        it): a second call waits for the first and finds nothing left to close."""
        self._stop.set()
        with self._close_lock:
            if self._thread is not None:
                self._thread.join(timeout=10)
                self._thread = None
            try:
                self.fw.close()
            finally:
                if self.pty is not None:
                    self.pty.close()
                self._folder_lock.release()
                if self._tmp_dir:
                    shutil.rmtree(self._tmp_dir, ignore_errors=True)
                    self._tmp_dir = None

    def __enter__(self) -> Emulator:
        try:
            return self.start()
        except BaseException:
            self.close()
            raise

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def port(self) -> str:
        if self.pty is None:
            raise RuntimeError("emulator not open")
        return self.pty.path

    # -- observables ---------------------------------------------------------------------

    @property
    def t_s(self) -> float:
        return self.t_us * 1e-6

    @property
    def true_rpm(self) -> float:
        """The model's true speed now (rpm)."""
        return self.plant.rpm

    @property
    def powered(self) -> bool:
        return self._power_on_us is None

    @property
    def hangs(self) -> list[float]:
        """Simulated times (s) at which the firmware's liveness stopped advancing."""
        return [t for t, kind, _ in self.events if kind == "hang"]

    def stats(self) -> dict:
        sim_s = self.t_s
        return {"sim_s": round(sim_s, 6), "wall_s": round(self.wall_s, 3),
                "speedup": round(sim_s / self.wall_s, 2) if self.wall_s else None,
                "max_speedup": round(sim_s / self.busy_s, 2) if self.busy_s else None,
                "boots": self.fw.boots, "hangs": len(self.hangs), "lag_resets": self.lag_resets,
                "edges_deferred": len(self._edge_backlog),
                "host_to_board": self.rx_line.counters(),
                "board_to_host": self.tx_line.counters(),
                "pty_dropped": self.pty.tx_dropped if self.pty else 0}

    # -- scheduling and faults (thread-safe; at_s=None: at the next period) ---------------

    def at(self, at_s, action) -> None:
        """Run ``action()`` in the emulator at simulated time at_s (None: the next period)."""
        t_us = self.t_us if at_s is None else int(round(at_s * 1e6))
        with self._lock:
            heapq.heappush(self._schedule, (t_us, next(self._schedule_seq), action))

    def set_brake(self, pressed=True, at_s=None) -> None:
        self.at(at_s, lambda: self._set("brake", 1 if pressed else 0))

    def hall_glitch(self, rate_hz, at_s=None) -> None:
        """Spurious hall pulses at rate_hz (the halls model's glitch option)."""
        self.at(at_s, lambda: self.plant.halls.set_glitch_rate(rate_hz, self.t_us))

    def hall_dead_sensor(self, sensor, level=0, at_s=None) -> None:
        """Stick one hall sensor (None revives them all)."""
        self.at(at_s, lambda: self.plant.halls.set_dead_sensor(sensor, level))

    def hall_dropout(self, rate, at_s=None) -> None:
        """Lose each hall edge with probability ``rate`` (an IRQ that did not fire)."""
        if not 0.0 <= rate <= 1.0:
            raise ValueError("hall dropout rate must be in [0, 1]")
        self.at(at_s, lambda: self._set("hall_dropout_rate", float(rate)))

    def serial_faults(self, drop_rate=None, corrupt_rate=None, direction="both",
                      at_s=None) -> None:
        """Byte loss and corruption on the serial line: ``to_board``, ``to_host`` or both."""
        lines = self._lines(direction)
        SerialLine(None).set_faults(drop_rate, corrupt_rate)  # validate in the caller's thread
        self.at(at_s, lambda: [ln.set_faults(drop_rate, corrupt_rate) for ln in lines])

    def link_cut(self, cut=True, at_s=None) -> None:
        """Pull the serial cable (both directions) or plug it back."""
        self.at(at_s, lambda: [ln.set_faults(cut=cut) for ln in self._lines("both")])

    def power_cut(self, at_s=None, off_s=0.1, during_service_s=None) -> None:
        """Kill the firmware at at_s and boot it again from its folder off_s later.

        ``during_service_s``: instead of between two periods, kill this long (wall clock)
        after sending the period's T message, so the cut lands inside the firmware's work
        (a gains save, say); where exactly is up to the operating system.
        """
        self.at(at_s, lambda: self._power_off(off_s, during_service_s))

    def grade_step(self, grade_percent, at_s=None) -> None:
        """The road plant's grade becomes ``grade_percent`` at at_s: a torque step on the wheel
        (`hil_sim.motor.Motor.set_grade`); an event records it."""
        set_grade = getattr(self.plant, "set_grade", None)
        if set_grade is None or getattr(self.plant, "load", None) is None:
            raise ValueError("a grade step needs the road plant")
        RoadLoad(grade_percent=grade_percent)  # validate in the caller's thread

        def step() -> None:
            before = self.plant.load.grade_percent
            set_grade(grade_percent)
            self._event("grade", f"{before:g} -> {grade_percent:g} %")

        self.at(at_s, step)

    def host_send(self, data: bytes) -> None:
        """Bytes from the host, as if written to the pty now (for scripted, repeatable runs)."""
        with self._lock:
            self._host_in += data

    def _set(self, name, value) -> None:
        setattr(self, name, value)

    def _lines(self, direction):
        lines = {"to_board": [self.rx_line], "to_host": [self.tx_line],
                 "both": [self.rx_line, self.tx_line]}
        if direction not in lines:
            raise ValueError("direction must be to_board, to_host or both")
        return lines[direction]

    # -- running -------------------------------------------------------------------------

    def run_for(self, seconds: float) -> None:
        """Step for ``seconds`` of simulated time in this thread (no background thread)."""
        if self._thread is not None:
            raise RuntimeError("the emulator runs in its thread: use wait_until")
        end_us = self.t_us + int(round(seconds * 1e6))
        t0 = time.perf_counter()
        try:
            while self.t_us < end_us:
                self.step()
        finally:
            self.wall_s += time.perf_counter() - t0
            self.busy_s += time.perf_counter() - t0

    def wait_until(self, t_s: float, timeout_s: float = 30.0) -> None:
        """Block until the thread's simulated time reaches t_s (raises its error, if any)."""
        deadline = time.monotonic() + timeout_s
        while self.t_s < t_s:
            if self.error is not None:
                raise RuntimeError(f"emulator stopped: {self.error}") from self.error
            if self._thread is None or not self._thread.is_alive():
                raise RuntimeError("emulator not running")
            if time.monotonic() > deadline:
                raise TimeoutError(f"simulated time {self.t_s:.3f} s, waited for {t_s} s")
            time.sleep(0.002)

    def _serve(self) -> None:
        wall0, sim0 = time.perf_counter(), self.t_us
        started, wall_before = wall0, self.wall_s
        try:
            while not self._stop.is_set():
                if self.speed is not None:
                    wall0, sim0 = self._pace(wall0, sim0)
                t0 = time.perf_counter()
                self.step()
                self.busy_s += time.perf_counter() - t0
                self.wall_s = wall_before + time.perf_counter() - started
        except BaseException as exc:  # kept for wait_until and host sim to report
            self.error = exc

    def _pace(self, wall0: float, sim0: int) -> tuple[float, int]:
        ahead_s = (self.t_us - sim0) * 1e-6 / self.speed - (time.perf_counter() - wall0)
        if ahead_s > _PACE_SLICE_S:
            self.pty.wait_readable(ahead_s)  # wakes early for host bytes: answer them sooner
        elif ahead_s < -_LAG_RESET_S:  # the machine stalled: do not race to catch up
            self.lag_resets += 1
            return time.perf_counter(), self.t_us
        return wall0, sim0

    def step(self) -> None:
        """One control period (see the module docstring)."""
        self._run_due()
        dt_us = self.period_us
        edges = self._drop_edges(self.plant.advance(self.duty_u16 / DUTY_U16_FULL, dt_us))
        self.t_us += dt_us
        self.rx_line.push(self._host_bytes())
        rx = self.rx_line.pull(dt_us, RX_MAX)
        if self.powered and self.fw.alive:
            self._exchange(edges, rx)
        else:
            self.duty_u16 = 0  # bridge off: no power, or firmware dead
            self._edge_backlog.clear()
            self._check_watchdog()
        out = self.tx_line.pull(dt_us)
        self.tx_log.append(out)
        self.pty.write(out)
        if self.trace is not None:
            self.trace.append((self.t_s, self.plant.rpm, self.duty_u16))
        if not self.powered and self.t_us >= self._power_on_us:
            self._power_on_us = None
            self._boot()

    def _run_due(self) -> None:
        while True:
            with self._lock:
                if not self._schedule or self._schedule[0][0] > self.t_us:
                    return
                _, _, action = heapq.heappop(self._schedule)
            action()

    def _host_bytes(self) -> bytes:
        data = self.pty.read()
        if self._host_in:
            with self._lock:
                data, self._host_in = bytes(self._host_in) + data, bytearray()
        return data

    def _drop_edges(self, edges):
        if not self.hall_dropout_rate or not edges:
            return edges
        rng, rate = self._edge_rng, self.hall_dropout_rate
        return [e for e in edges if rng.random() >= rate]

    def _exchange(self, edges, rx: bytes) -> None:
        boot = self._boot_us
        edges = self._edge_backlog + [(t - boot, s) for t, s in edges if t > boot]
        self._edge_backlog = edges[EDGES_MAX:]  # an IRQ backlog: delivered late, not lost
        try:
            duty_u16, liveness, tx = self.fw.exchange(self.t_us - boot, self.brake,
                                                      edges[:EDGES_MAX], rx)
        except FirmwareError as exc:
            self._firmware_down("crash", str(exc))
            return
        self.duty_u16 = duty_u16
        self._watch_liveness(liveness)
        self.tx_line.push(tx)

    def _watch_liveness(self, liveness: int) -> None:
        if liveness != self.liveness:
            self.liveness = liveness
            self._stall_us = 0
            self._hung = False
            self._down_since_us = None
            return
        self._stall_us += self.period_us
        if self._stall_us >= self.hang_after_us and not self._hung:
            self._hung = True
            self._down_since_us = self.t_us - self._stall_us
            self._event("hang", f"liveness stuck at {liveness} for {self._stall_us} us")
        self._check_watchdog()

    def _check_watchdog(self) -> None:
        down = self._down_since_us
        if self.watchdog_us is None or down is None or not self.powered:
            return
        if self.t_us - down >= self.watchdog_us:
            self._event("watchdog", "reset by the watchdog")
            self.fw.kill()
            self._boot(watchdog_reset=True)

    def _firmware_down(self, kind: str, detail: str) -> None:
        self._event(kind, detail)
        self.fw.kill()
        self.duty_u16 = 0
        self._down_since_us = self.t_us

    def _power_off(self, off_s: float, during_service_s: float | None) -> None:
        if not self.powered:
            return
        if during_service_s is not None and self.fw.alive:
            self.fw.send_t(self.t_us - self._boot_us, self.brake, [], b"")
            time.sleep(during_service_s)
        self.fw.kill()
        self.duty_u16 = 0
        self._power_on_us = self.t_us + max(self.period_us, int(round(off_s * 1e6)))
        self._event("power_off", f"back at {self._power_on_us * 1e-6:.6f} s")

    def _boot(self, watchdog_reset: bool = False) -> None:
        if self.fw.alive:
            self.fw.kill()
        self._boot_us = self.t_us
        self.liveness = None
        self._stall_us = 0
        self._hung = False
        self._down_since_us = None
        self._edge_backlog.clear()
        self.fw.start(watchdog_reset)
        self._event("boot", f"boot {self.fw.boots} from {self.board_dir}"
                    + (" (reset cause: watchdog)" if watchdog_reset else ""))

    def _event(self, kind: str, detail: str) -> None:
        self.events.append((self.t_s, kind, detail))


def board_comm_timeout_ms(speed: float | None) -> int:
    """The comm timeout (board ms) of a board emulated at ``speed``: the firmware's
    `Config.comm_timeout_ms` of wall time, as a real board gives a real host, whose heartbeat
    runs on the wall clock.  Unpaced (None), the firmware's own: a scripted host times its
    frames in simulated time."""
    if speed is None:
        return Config.comm_timeout_ms
    return max(1, min(_COMM_TIMEOUT_MAX_MS, round(Config.comm_timeout_ms * speed)))


def _make_plant(plant, seed, options):
    if not isinstance(plant, str):
        return plant
    from hil_sim.plants import make_plant

    return make_plant(plant, seed=seed, **options)


def _derive(seed, name: str) -> int:
    """A seed of its own for each random source, so that adding one changes no other."""
    return random.Random(f"{name}-{seed}").getrandbits(32)

