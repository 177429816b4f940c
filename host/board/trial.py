"""The gain trial on a moving wheel (`host trial`, the dashboard): the board runs the gains under
its own supervisor (firmware/trial.py) for a window and reverts unless the host says KEEP in
time, so a dead laptop or a pulled cable cannot leave untried gains on the wheel.

`hold` brings the wheel to R0 and measures its noise; `run` starts the trial, steps the
setpoint, measures the step and keeps the gains only if it matches the prediction on the model
(`predict`, within `TOLERANCE`); every outcome is a result dict, never an exit.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from firmware import protocol_host as p
from firmware.fixedpoint import GAIN_Q, RPM_ONE
from firmware.protocol_host import (
    R_CHATTER,
    R_EXCURSION,
    R_FAULT,
    R_GROWING,
    R_HOST,
    R_OSCILLATION,
    R_SILENCE,
    R_STOPPED,
    R_TIMEOUT,
    TRIAL_KEPT,
    TRIAL_REVERTED,
    TRIAL_RUNNING,
)
from host import faults
from host.board import capture, experiments, motion, settle
from host.board import link as linkmod
from host.board import table as tablemod
from host.errors import HostError, Refused
from host.files import gainsfile
from host.files.runlog import read_run

if TYPE_CHECKING:
    from host.tuning import plant

REASONS = {
    R_TIMEOUT: "the window ended without a keep", R_OSCILLATION: "a limit cycle",
    R_GROWING: "a growing oscillation", R_CHATTER: "the duty chattering between its limits",
    R_EXCURSION: "the speed error beyond the trial's limit", R_FAULT: "a fault",
    R_SILENCE: "the host went silent", R_STOPPED: "the run stopped",
    R_HOST: "the host's verdict",
}
# Kept when the measured step is within this of the prediction: ITAE at most RATIO times the
# predicted plus FLOOR (the hall estimate's quantisation alone adds ~1e-3 s^2 on a 10 rpm step),
# overshoot at most OVERSHOOT_POINTS above, and the step settled inside the horizon.
TOLERANCE = {"itae_ratio": 2.0, "itae_floor_s2": 0.003, "overshoot_points": 10.0}
WINDOW_SPARE_S = 20.0  # the window outlasts the step by this: room for the host's verdict
BAND_MIN_RPM = 1.0
BAND_NOISE = 4.0  # the supervisor's noise band: this many standard deviations of the speed


def predict(model: plant.Model, gains: gainsfile.Gains, q23: tuple[int, int, int],
            from_rpm: float, to_rpm: float, horizon_s: float) -> tuple[dict, dict]:
    """(margins, step figures) of these q23 gains on ``model``, in the loop ``gains`` was tuned
    for (the board's fixed-point loop).  ValueError for a model the loop cannot run."""
    from host.tuning import engine, loopconfig

    ev = engine.predict_step(model.num, model.den, loopconfig.from_gains(gains),
                             [g / (1 << GAIN_Q) for g in q23], from_rpm, to_rpm, horizon_s,
                             dead_time_s=model.dead_time_s)
    margins = {"gain_margin_db": float(ev.margins.gain_margin_db[0]),
               "phase_margin_deg": float(ev.margins.phase_margin_deg[0])}
    return margins, ev.metrics.row(0)


def entry_margins(model: plant.Model, gains: gainsfile.Gains, points) -> list[tuple[float, dict]]:
    """The margins on ``model`` of every grid entry of the table ``points``, in the loop
    ``gains`` was tuned for: (the entry's speed in rpm, its margins), entry by entry
    (`host.board.table.entries`).  One model for every speed: the margins of a linear loop do
    not depend on the operating point, so this is exact only as far as ``model`` describes
    the plant at each entry's speed.  ValueError for a model the loop cannot run."""
    import numpy as np

    from host.tuning import discrete, loopconfig

    config = loopconfig.from_gains(gains)
    rows = tablemod.entries(points)
    q = np.array([q23 for _, q23 in rows], dtype=np.int64)
    sg = loopconfig.swarm_gains(q[:, 0], q[:, 1], q[:, 2], config)
    dplant = discrete.with_input_delay(discrete.discretise(model.num, model.den, config.rate_hz),
                                       int(round(model.dead_time_s * config.rate_hz)))
    mg = discrete.margins(dplant, sg.controller_tf(), config.delay_samples)
    return [(rpm, {"gain_margin_db": float(mg.gain_margin_db[i]),
                   "phase_margin_deg": float(mg.phase_margin_deg[i])})
            for i, (rpm, _) in enumerate(rows)]


def table_problems(entries: list[tuple[float, dict]], model_name: str) -> list[str]:
    """`host.tuning.limits.margin_problems` of each table entry (`entry_margins`) that misses
    a margin, naming the entry's speed and the one model they were all checked on ([] if
    every entry meets them)."""
    from host.tuning.limits import margin_problems

    out = [f"table entry at {rpm:.4g} rpm: " + ", ".join(problems)
           for rpm, problems in ((rpm, margin_problems(m)) for rpm, m in entries) if problems]
    if out:
        out[-1] += f" (every entry checked on {model_name}, one model for all speeds)"
    return out


def least_margins(entries: list[tuple[float, dict]]) -> str:
    """One line: the smallest gain and phase margin over the table's entries, and where."""
    gm = min(entries, key=lambda e: e[1]["gain_margin_db"])
    pm = min(entries, key=lambda e: e[1]["phase_margin_deg"])
    return (f"least gain margin {gm[1]['gain_margin_db']:.2f} dB at {gm[0]:.4g} rpm, least "
            f"phase margin {pm[1]['phase_margin_deg']:.2f} deg at {pm[0]:.4g} rpm, over "
            f"{len(entries)} entries")


def verdict(measured: dict, predicted: dict) -> str | None:
    """None if the measured step is within `TOLERANCE` of the prediction, else why not."""
    t = TOLERANCE
    limit = t["itae_ratio"] * predicted["itae"] + t["itae_floor_s2"]
    if not math.isfinite(measured["settling_time_s"]):
        return "the step did not settle inside the horizon"
    if measured["itae"] > limit:
        return (f"measured ITAE {measured['itae']:.4g} s^2 against {predicted['itae']:.4g} "
                f"predicted (at most {limit:.4g})")
    over = predicted["overshoot_percent"] + t["overshoot_points"]
    if measured["overshoot_percent"] > over:
        return (f"measured overshoot {measured['overshoot_percent']:.3g} % against "
                f"{predicted['overshoot_percent']:.3g} % predicted (at most {over:.3g})")
    return None


def held_setpoint(lnk: linkmod.Link) -> float | None:
    """The setpoint the board holds in speed mode, None when it holds none."""
    if linkmod.status(lnk)["mode"] != motion.MODE_SPEED:
        return None
    motion.stream(lnk, 10)
    live = motion.latest(lnk, 1.0)
    return live.setpoint_rpm if live is not None and live.setpoint_rpm > 0 else None


def hold(lnk, info, r0, step_rpm, seconds, timeout_s) -> float:
    """Hold r0 until steady as `host step --from-rpm` waits (the step is measured from a
    steady state, as predicted); the supervisor's noise band (rpm) from that window's spread."""
    settle.set_setpoint(lnk, r0)
    tol = experiments.STEADY_OF_STEP * abs(step_rpm)
    window_s = min(max(seconds, experiments.STANDSTILL_WINDOW_S), experiments.STEADY_WINDOW_MAX_S)
    band_rpm = max(experiments.STEADY_BAND_RPM, 0.01 * r0)
    steady = settle.wait_steady(lnk, info, f"the speed did not settle at {r0:g} rpm", window_s,
                                band_rpm, timeout_s, near_rpm=r0, near_tol_rpm=tol, drift_rpm=tol)
    import numpy as np

    rpms = np.array([row[1] for row in steady.rows])
    return max(BAND_MIN_RPM, BAND_NOISE * float(rpms.std()))


def run(lnk, info, q23, r0, r1, seconds, band_rpm, output, predicted, settle_s,
        points=None) -> dict:
    """The trial: its gains settle at r0 (the step is measured from their own steady state,
    as predicted), the step, the verdict; what happened, as a dict: ``kept``, ``by`` (host,
    board or user), ``why``, the step's figures; ``exit``: the capture's exit status when the
    user interrupted it (the board reverts when its window ends).

    With ``points`` the board tries that gain table (`host.board.table`) instead, and
    ``q23`` are the gains its grid runs at r1 (what the prediction is of); a kept table is
    read back whole.  A revert restores whatever ran before, a set or a table, whole."""
    window_ms = min(600_000, round((settle_s + seconds + capture_margin_s() + WINDOW_SPARE_S)
                                   * 1000))
    limit_rpm = max(30.0, 5.0 * abs(r1 - r0))
    if points is not None:
        tablemod.send(lnk, points, run=False)  # held for the trial below
    (trial_conn,) = lnk.request(p.T_TRIAL, (*q23, window_ms, round(band_rpm * RPM_ONE),
                                            min(32767, round(limit_rpm * RPM_ONE)),
                                            0 if points is None else 1))
    result = {"from_rpm": r0, "to_rpm": r1, "band_rpm": round(band_rpm, 3),
              "limit_rpm": limit_rpm, "window_ms": window_ms, "run_log": output}
    try:
        hold(lnk, info, r0, r1 - r0, seconds, settle_s)
    except HostError:
        ended = reverted(lnk, result)
        if ended is None:
            raise
        return ended
    summary, code = capture.record(lnk, info, output, None,
                                   extra_meta={"test": "trial", "step_rpm": r1,
                                               "step_from_rpm": r0, "step_seconds": seconds,
                                               "trial_gains_q23": " ".join(map(str, q23))},
                                   watch=experiments.StepWatch(lnk, r1, seconds),
                                   expected_s=seconds)
    if code:  # Ctrl-C: the board reverts when its window ends; the caller exits with code
        return {**result, "kept": False, "by": "user", "why": "interrupted", "exit": code}
    capture.ended_early(summary, (capture.COMPLETED,))
    ended = reverted(lnk, result)
    if ended is not None:
        return ended
    measured = experiments.step_figures(read_run(output), r1, info.rate_hz, r0)
    result.update(measured={k: measured[k] for k in ("rise_time_s", "settling_time_s",
                                                     "overshoot_percent", "itae", "iae")},
                  predicted=None if predicted is None else
                  {k: predicted[k] for k in ("rise_time_s", "settling_time_s",
                                             "overshoot_percent", "itae", "iae")})
    why = verdict(measured, predicted) if predicted is not None else None
    verdict_of(lnk, trial_conn, not why)
    state = linkmod.status(lnk)["trial"]
    if why:
        return {**result, "kept": False, "by": "host", "why": why}
    if state != TRIAL_KEPT:
        raise HostError(f"board on {lnk.port} did not keep the gains (trial state {state})")
    if points is not None:
        running = tablemod.read(lnk)
        if running is None or running.points != tuple(points):
            raise HostError(f"board on {lnk.port} kept the trial but reads back "
                            f"{'no table' if running is None else running.points}, not the "
                            "table tried")
    return {**result, "kept": True, "by": "host", "why": None}


def verdict_of(lnk, trial_conn: int, keep: bool) -> None:
    """The host's verdict on the trial the board started under ``trial_conn`` (its ACK's
    connection id): the board takes it for that trial only, so a late keep never keeps a
    later trial; HostError naming the trial if the board now runs another or rested since."""
    try:
        lnk.request(p.T_KEEP, (1 if keep else 0, trial_conn))
    except Refused as exc:
        if exc.error != p.E_STALE:
            raise
        raise HostError(f"board on {lnk.port} refused the {'keep' if keep else 'revert'} of "
                        f"the trial it started under connection id {trial_conn}: the board "
                        "rested or began another trial since, so it no longer runs these "
                        "gains") from exc


def reverted(lnk, result: dict) -> dict | None:
    """The result if the board ended the trial by itself, None while it runs."""
    st = linkmod.status(lnk)
    if st["trial"] == TRIAL_REVERTED:
        return {**result, "kept": False, "by": "board",
                "why": f"the board reverted the gains: {REASONS.get(st['trial_reason'])}"
                       + _fault_text(st, lnk.port)}
    if st["trial"] != TRIAL_RUNNING:
        raise HostError(f"board on {lnk.port} reports no trial running (state {st['trial']})")
    return None


def capture_margin_s() -> float:
    """The capture records this long before the step (`experiments.PRE_STEP_S`) and the link's
    round trips take a little: the window counts from the trial's start."""
    return experiments.PRE_STEP_S + 1.0


def _fault_text(st: dict, port: str) -> str:
    return f" ({faults.explain(st['faults'], port)})" if st["faults"] else ""


def save(lnk, info, q23) -> None:
    """Stop the wheel, then store the kept gains on the board (a kept table: ``q23`` its first
    point's gains, which the save names)."""
    settle.wait_steady(lnk, info, "the motor did not come to a standstill", 1.0, 1.0, 30.0,
                       near_rpm=0)
    lnk.request(p.T_SAVE_GAINS, q23)  # stored only if they are the ones running
