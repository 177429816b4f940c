"""The live dashboard (`host dashboard`): a Bokeh server page on 127.0.0.1 over a `host serve` link.

`Session` is the board side, without Bokeh: one client of the server (host/board/serve.py) that
streams telemetry through `capture.Capture` (the rows `host capture` writes: time unwrapped,
losses counted), keeps the recent rows for the pages, and runs the controls as the host
commands do (`host.board.motion`, `capture.record` for a recording, `host backup`'s own code).
`make_document` builds one browser page: plots fed by a streaming ColumnDataSource every
`REFRESH_MS`, the status panel, the controls.  Bokeh serves its own JavaScript from the
installed package (no CDN), so the page works offline.

The tuner's predictions run in a `Predictor` process, not here: this process owns the board's
port (its embedded `host serve`) and its heartbeats, which a numba compile must not starve.
"""

from __future__ import annotations

import collections
import contextlib
import math
import multiprocessing
import signal
import threading
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from firmware import protocol_host as protocol
from firmware.fixedpoint import GAIN_Q, RPM_ONE
from host import faults
from host.board import capture, motion, settle, state, trial
from host.board import link as linkmod
from host.board import table as tablemod
from host.errors import HostError
from host.files import backupfile, gainsfile
from host.files.gainsfile import Gains
from host.files.modelfile import Model
from host.tuning import engine, loopconfig
from host.tuning.limits import margin_problems

REFRESH_MS = 40  # 25 Hz: >= 20 page updates/s with jitter; every row goes, none skipped
STATUS_MS = 1000
KEEP_ROWS = 20_000  # rows a page may catch up on (100 s at 200 frames/s)
COLUMNS = ("t", "seq", "sp", "rpm", "duty", "p", "i", "d", "rx_ms")
TRIAL_SETTLE_S = 60.0  # a trial gives up on a speed that does not settle within this
TRIAL_STATES = {protocol.TRIAL_NONE: "none", protocol.TRIAL_RUNNING: "running",
                protocol.TRIAL_KEPT: "kept", protocol.TRIAL_REVERTED: "reverted"}


def predict(model: Model, gains: Gains, from_rpm: float, to_rpm: float,
            seconds: float) -> tuple[np.ndarray, np.ndarray]:
    """The tuner's step response (t s, rpm) of ``gains`` on ``model``: the firmware's
    fixed-point loop (`engine.evaluate`), from ``from_rpm`` held steady to ``to_rpm``.  A file
    with a gain table is predicted with the table's entry for ``to_rpm``, which the board runs
    from the step's first period (as `host step` predicts it), not with its single set."""
    points = gainsfile.table(gains)
    k = ([gains.kp, gains.ki, gains.kd] if points is None else
         [g / (1 << GAIN_Q) for g in tablemod.entry_gains(points, to_rpm)])
    try:
        ev = engine.predict_step(model.num, model.den, loopconfig.from_gains(gains), k,
                                 from_rpm, to_rpm, seconds, record=True,
                                 dead_time_s=model.dead_time_s)
    except ValueError as exc:
        raise HostError(f"cannot predict the step {from_rpm:g} -> {to_rpm:g} rpm: {exc}") from exc
    assert ev.run.rpm is not None
    return ev.run.t_s, ev.run.rpm[:, 0]


class Predictor:
    """`predict` and `trial.predict` in one worker process of their own (spawned: nothing of
    this process, its port and threads included, goes with it), which keeps numba's compiled
    loop warm between calls.  `warm` starts the worker and compiles (or loads from numba's
    cache) the loop for these model and gains, before a step or trial needs it."""

    def __init__(self):
        self._pool = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                         initializer=signal.signal,
                                         initargs=(signal.SIGINT, signal.SIG_IGN))

    def warm(self, model: Model, gains: Gains):
        return self._pool.submit(predict, model, gains, 0.0, 1.0, 0.1)

    def step(self, model: Model, gains: Gains, from_rpm: float, to_rpm: float,
             seconds: float) -> tuple[np.ndarray, np.ndarray]:
        return self._pool.submit(predict, model, gains, from_rpm, to_rpm, seconds).result()

    def trial(self, model: Model, gains: Gains, q23: tuple[int, int, int], from_rpm: float,
              to_rpm: float, seconds: float) -> tuple[dict, dict]:
        return self._pool.submit(trial.predict, model, gains, q23, from_rpm, to_rpm,
                                 seconds).result()

    def table(self, model: Model, gains: Gains, points, to_rpm: float):
        return self._pool.submit(table_check, model, gains, points, to_rpm).result()

    def close(self) -> None:
        self._pool.shutdown(wait=False, cancel_futures=True)


def table_check(model: Model, gains: Gains, points,
                to_rpm: float) -> tuple[tuple[int, int, int], list[tuple[float, dict]]]:
    """(the q23 gains the table ``points`` runs at ``to_rpm``, every entry's margins on
    ``model``: `trial.entry_margins`), as `host trial` checks a table (in the worker)."""
    return tablemod.entry_gains(points, to_rpm), trial.entry_margins(model, gains, points)


class Session:
    """The dashboard's link to the board (through `host serve`'s URL) and its actions.

    With a ``model`` and ``gains`` (model.json, gains.json), a step also gives the tuner's
    prediction of it (`prediction`: board time, rpm) to draw over the measured response.
    """

    def __init__(self, url: str, extended: bool = False, model: Model | None = None,
                 gains: Gains | None = None):
        self.url = url
        self.extended = extended
        self.model, self.gains = model, gains
        self.predictor = Predictor() if model is not None and gains is not None else None
        self.prediction: tuple[list[float], list[float]] | None = None
        self.prediction_error: str | None = None
        self.link = linkmod.Link(url)
        try:
            self.info = linkmod.hello(self.link)
            self.config = motion.board_config(self.link)
        except HostError:
            self.link.close()
            if self.predictor is not None:
                self.predictor.close()
            raise
        self._rows: collections.deque = collections.deque(maxlen=KEEP_ROWS)
        self._count = 0  # rows ever taken: a page asks for those after its own count
        self._lock = threading.Lock()
        self.cap = capture.Capture(self.link, None, 1e6 / self.info.rate_hz, extended, self._row)
        self.ended: str | None = None
        self._recording: tuple[str, threading.Event, threading.Thread] | None = None
        self.recorded: dict | None = None  # the last recording's summary
        self._trial: threading.Thread | None = None
        self.trial_outcome: str | None = None  # the last trial's line, once it has ended
        self.link.keep_telemetry = True
        mode = protocol.STREAM_EXT if extended else protocol.STREAM_BASIC
        self.link.request(protocol.T_STREAM, (mode, 1))
        self._reader = threading.Thread(target=self._read, name="dashboard telemetry",
                                        daemon=True)
        self._reader.start()
        if self.predictor is not None:  # compile the loop before the first step
            self.predictor.warm(model, gains).add_done_callback(self._warmed)

    def _warmed(self, done) -> None:
        exc = done.exception() if not done.cancelled() else None
        if isinstance(exc, HostError):
            self.prediction_error = f"steps will not be predicted: {exc}"

    def _read(self) -> None:
        self.cap.run(None, lambda cap: None)
        self.ended = self.cap.stop_reason

    def _row(self, row) -> None:
        with self._lock:
            self._rows.append((row, time.time() * 1000))
            self._count += 1
        return None

    def rows_since(self, count: int) -> tuple[dict[str, list], int]:
        """The rows after the first ``count`` (as plot columns) and the new count."""
        with self._lock:
            new = min(self._count - count, len(self._rows))
            taken = list(self._rows)[len(self._rows) - new:] if new > 0 else []
            total = self._count
        cols: dict[str, list] = {c: [] for c in COLUMNS}
        for row, rx_ms in taken:
            for c, v in zip(COLUMNS, (row.t_s, row.seq, row.setpoint_rpm, row.rpm, row.duty,
                                      row.p_duty, row.i_duty, row.d_duty, rx_ms), strict=True):
                cols[c].append(v)
        return cols, total

    def latest(self):
        with self._lock:
            return self._rows[-1][0] if self._rows else None

    # ---- controls: each returns a line for the page ----

    def hold(self, rpm: float) -> str:
        motion.check_setpoint(rpm, self.config)
        motion.refuse_if_blocked(self.link)
        if linkmod.status(self.link)["mode"] in (motion.MODE_EXCITE, motion.MODE_RELAY):
            self.link.request(protocol.T_STOP)
        motion.set_setpoint(self.link, rpm)
        return f"holding {rpm:g} rpm"

    def step(self, rpm: float, seconds: float) -> str:
        """A setpoint step from the held speed to ``rpm`` for ``seconds`` (the board's step
        test: it returns to the held speed after, and ends on a stop or host silence)."""
        motion.check_setpoint(rpm, self.config, "step to")
        motion.refuse_if_blocked(self.link)
        row = self.latest()
        base = row.setpoint_rpm if row is not None else 0.0
        amp = round((rpm - base) * RPM_ONE)
        if amp == 0:
            raise HostError(f"step to {rpm:g} rpm: the setpoint is {base:g} rpm already")
        self.link.request(protocol.T_STEP, (1, amp, round(seconds * 1000)))
        if self.model is None or self.gains is None or self.predictor is None:
            return f"step {base:g} -> {rpm:g} rpm for {seconds:g} s"
        now = self.latest()  # the board steps at its next period
        t0 = now.t_s if now is not None else 0.0
        model, gains, predictor = self.model, self.gains, self.predictor

        def draw() -> None:  # off the page's event loop: it waits for the predictor
            try:
                t, w = predictor.step(model, gains, base, rpm, seconds)
            except HostError as exc:
                self.prediction_error = str(exc)
                return
            self.prediction = ((t + t0).tolist(), w.tolist())

        threading.Thread(target=draw, name="dashboard prediction", daemon=True).start()
        return (f"step {base:g} -> {rpm:g} rpm for {seconds:g} s (predicted by {gains.method}'s "
                "gains on the model: dashed)")

    def stop(self) -> str:
        """End any test and cut the setpoint to 0 (the wheel coasts down); never refused."""
        if linkmod.status(self.link)["mode"] in (motion.MODE_EXCITE, motion.MODE_RELAY):
            self.link.request(protocol.T_STOP)
        motion.set_setpoint(self.link, 0.0)
        return "stopped: setpoint 0"

    def clear_faults(self) -> str:
        (still,) = self.link.request(protocol.T_CLEAR_FAULTS)
        return ("faults cleared" if not still
                else f"still active: {faults.explain(still, self.url)}")

    def backup(self, path: str) -> str:
        """`host backup` into ``path``, on a link of its own."""
        with linkmod.Link(self.url) as lnk:
            doc = state.backup_doc(lnk)
        backupfile.write(path, doc)
        return f"backup written to {path}"

    def start_recording(self, path: str) -> str:
        """`host capture` into ``path`` on a link of its own, until `stop_recording`."""
        if self._recording is not None:
            raise HostError(f"already recording to {self._recording[0]}")
        done = threading.Event()

        def run() -> None:
            try:
                with linkmod.Link(self.url) as lnk:
                    info = linkmod.hello(lnk)
                    self.recorded, _ = capture.record(
                        lnk, info, path, None, 1, self.extended,
                        watch=lambda row: capture.COMPLETED if done.is_set() else None)
            except HostError as exc:
                self.recorded = {"output": path, "stop_reason": str(exc)}

        thread = threading.Thread(target=run, name="dashboard recording", daemon=True)
        self._recording = (path, done, thread)
        thread.start()
        return f"recording to {path}"

    def stop_recording(self) -> str:
        if self._recording is None:
            raise HostError("not recording")
        path, done, thread = self._recording
        done.set()
        thread.join(timeout=5.0)
        self._recording = None
        return capture.describe(self.recorded) if self.recorded and "frames" in \
            self.recorded else f"{path}: {self.recorded}"

    def start_trial(self, from_rpm: float, step_rpm: float, seconds: float, path: str) -> str:
        """`host trial` of the loaded gains.json (its chosen method: its gain table if the file
        holds one, as `host trial` tries it) at ``from_rpm``, on a link of its own, in a
        thread: checked first on the loaded model as `host trial --model` checks them (a
        table: every entry; the page has no --force), then run under the board's supervisor,
        the step's run log in ``path``; the wheel is at rest after it.  `trial_outcome` says
        how it ended, a refusal included."""
        if self.model is None or self.gains is None or self.predictor is None:
            raise HostError("a trial needs the gains and the model they were tuned on: start "
                            "the dashboard with --model and --gains")
        if self.trial_running():
            raise HostError("a trial is running already")
        if self.gains.rate_hz != self.info.rate_hz:
            raise HostError(f"refusing the trial: the gains were tuned for {self.gains.rate_hz}"
                            f" Hz, the board runs {self.info.rate_hz} Hz")
        if not (math.isfinite(step_rpm) and step_rpm != 0):
            raise HostError(f"the trial's step {step_rpm:g} rpm must be a non-zero change")
        r0 = round(from_rpm * RPM_ONE) / RPM_ONE
        r1 = r0 + step_rpm
        motion.check_setpoint(r0, self.config, "trial at")
        motion.check_setpoint(r1, self.config, "the trial step's setpoint")
        motion.refuse_if_blocked(self.link)
        name, q23 = gainsfile.choose(self.gains, None)
        points = gainsfile.table(self.gains)  # the chosen method's table, as host trial tries
        what = f"{name}'s gains" if points is None else f"{name}'s table of {len(points)} points"
        self.trial_outcome = None
        model, gains, predictor = self.model, self.gains, self.predictor

        def run() -> None:
            nonlocal q23
            try:
                try:  # off the page's event loop: it waits for the predictor
                    if points is not None:  # every entry runs at its own speed
                        q23, entries = predictor.table(model, gains, points, r1)
                        problems = trial.table_problems(entries, "the model")
                        if problems:
                            raise HostError(f"refusing to try {what}: " + "; ".join(problems))
                    margins, predicted = predictor.trial(model, gains, q23, r0, r1, seconds)
                except ValueError as exc:
                    raise HostError(f"cannot predict the trial on the model: {exc}") from exc
                problems = margin_problems(margins)
                if problems:
                    raise HostError(f"refusing to try {what}: " + "; ".join(problems)
                                    + " on the model")
                with linkmod.Link(self.url) as lnk:
                    info = linkmod.hello(lnk)
                    failed = True
                    try:
                        band = trial.hold(lnk, info, r0, step_rpm, seconds, TRIAL_SETTLE_S)
                        result = trial.run(lnk, info, q23, r0, r1, seconds, band, path,
                                           predicted, TRIAL_SETTLE_S, points)
                        failed = False
                    finally:
                        settle.finish(lnk, stop_test=False, failed=failed)
                self.trial_outcome = _trial_line(what, result)
            except HostError as exc:
                self.trial_outcome = f"host: {exc}"

        self._trial = threading.Thread(target=run, name="dashboard trial", daemon=True)
        self._trial.start()
        return (f"trial of {what} at {r0:g} -> {r1:g} rpm: checking them on the model, "
                "then on the wheel (the board reverts them by itself unless the step matches "
                "the prediction)")

    def trial_running(self) -> bool:
        return self._trial is not None and self._trial.is_alive()

    def status_text(self) -> str:
        st = linkmod.status(self.link)
        hall = "none yet" if st["hall_state"] == 0xFF else f"{st['hall_state']:03b}"
        names = ", ".join(faults.names(st["faults"])) or "none"
        tried = TRIAL_STATES.get(st["trial"], str(st["trial"]))
        if st["trial"] == protocol.TRIAL_REVERTED:
            tried += f" ({trial.REASONS.get(st['trial_reason'], st['trial_reason'])})"
        return (f"mode: {motion.MODE_NAMES.get(st['mode'], st['mode'])} | faults: {names} | "
                f"trial: {tried} | "
                f"hall: {hall} dir {st['direction']:+d} | board rx {st['frames_rx']} "
                f"bad_crc {st['bad_crc']} tx {st['frames_tx']} dropped {st['tx_dropped']} | "
                f"host frames {self.cap.tracker.frames} lost {self.cap.tracker.lost} "
                f"damaged {self.link.decoder.bad_frames()}")

    def close(self) -> None:
        if self._recording is not None:
            with contextlib.suppress(HostError):
                self.stop_recording()
        with contextlib.suppress(HostError):
            self.link.request(protocol.T_STREAM, (protocol.STREAM_OFF, 1))
        self.link.close()
        if self.predictor is not None:
            self.predictor.close()


def _trial_line(what: str, result: dict) -> str:
    """The page's line for a trial of ``what`` (the method's gains or table) that ended: kept
    or reverted, why, the step's ITAE."""
    figures = ""
    if result.get("measured"):
        figures = f"; step ITAE measured {result['measured']['itae']:.4g} s^2"
        if result.get("predicted"):
            figures += f", predicted {result['predicted']['itae']:.4g}"
    verdict = "kept" if result["kept"] else f"reverted: {result['why']}"
    return f"trial of {what}: {verdict}{figures} (the wheel is at rest)"
