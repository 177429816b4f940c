"""A gain table by speed on the board: send it point by point, read back the one that runs.

Points are the board's integers, ``(rpm_q4, kp_q23, ki_q23, kd_q23)`` (`firmware.schedule`,
`host.files.gainsfile.table`).  `send` loads them in order with ``table`` frames; the last one
makes the board build the grid and either run the table at once (``run``: it replaces the
running gains, as set_gains does) or hold it for a trial (``trial`` with its ``table`` byte).
`read` asks ``get_table`` for each point of the table in force.
"""

from __future__ import annotations

from dataclasses import dataclass

from firmware import protocol_host as p
from host.board import link as linkmod
from host.errors import Refused

FIELDS = ("run", "index", "count", "rpm_q4", "kp_q23", "ki_q23", "kd_q23")


@dataclass(frozen=True)
class Running:
    """The table the board runs: its points and the grid entry in force (None before the
    control loop has picked one)."""

    points: tuple[tuple[int, int, int, int], ...]
    entry: int | None


FIRST_POINT_TIMEOUT_S = 2.0  # point 0 may make the board load its table code first


def send(lnk: linkmod.Link, points, run: bool) -> None:
    """Load ``points`` on the board; HostError (Refused) naming the point it refused.  The
    board imports firmware/table.py and schedule.py at its first table frame (a board that
    never runs a table pays nothing for them), which from source takes longer than the link's
    reply timeout: point 0 waits up to `FIRST_POINT_TIMEOUT_S` per try."""
    n = len(points)
    timeout_s = lnk.timeout_s
    lnk.timeout_s = max(timeout_s, FIRST_POINT_TIMEOUT_S)
    try:
        for i, pt in enumerate(points):
            try:
                lnk.request(p.T_TABLE, (1 if run else 0, i, n, *pt))
            except Refused as exc:
                raise Refused(f"{exc} (table point {i} of {n}: rpm_q4 {pt[0]}, kp_q23 "
                              f"{pt[1]}, ki_q23 {pt[2]}, kd_q23 {pt[3]})", exc.error) from exc
            lnk.timeout_s = timeout_s
    finally:
        lnk.timeout_s = timeout_s


def read(lnk: linkmod.Link) -> Running | None:
    """The table the board runs (or has staged), None when it runs one gain set.  None too
    from firmware without tables (it does not know get_table)."""
    try:
        first = lnk.request(p.T_GET_TABLE, (0,))
    except Refused as exc:
        if exc.error == p.E_UNKNOWN_TYPE:
            return None
        raise
    n, entry = first[0], first[1]
    if n == 0:
        return None
    rows = [first] + [lnk.request(p.T_GET_TABLE, (i,)) for i in range(1, n)]
    return Running(tuple(tuple(r[2:6]) for r in rows), None if entry == p.ENTRY_NONE else entry)


def entry_gains(points, rpm: float) -> tuple[int, int, int]:
    """The q23 gains a table's grid runs at the setpoint ``rpm`` (firmware/schedule.py's rule).
    A setpoint step from a steady state to ``rpm`` runs these from its first control period
    (with the board's setpoint slew at 0, its default), so it is predicted as one set."""
    from firmware.fixedpoint_host import rpm_to_q4
    from host.tuning.schedule import entry_q23  # only for a prediction

    return entry_q23(points, rpm_to_q4(rpm))


def entries(points) -> list[tuple[float, tuple[int, int, int]]]:
    """Every grid entry the board makes of ``points`` (firmware/schedule.py), as (the
    setpoint in rpm at which `firmware.schedule.index` picks exactly it, its q23 gains): the
    table's points and the entries interpolated between them, each run at its own speed."""
    from firmware.schedule import grid, steps

    k = steps(len(points))
    pairs = zip(points, points[1:], strict=False)
    speeds = [(a[0] + m * (b[0] - a[0]) / k) / 16 for a, b in pairs for m in range(k)]
    speeds.append(points[-1][0] / 16)
    return list(zip(speeds, grid(points), strict=True))


def meta(running: Running | None) -> str | None:
    """A run log's ``gain_table`` metadata: ``rpm_q4:kp_q23:ki_q23:kd_q23`` per point, space
    separated (None: one gain set runs)."""
    if running is None:
        return None
    return " ".join(":".join(str(v) for v in pt) for pt in running.points)


def describe(running: Running | None) -> str:
    """One line: what the board's table is (for `host status`)."""
    if running is None:
        return "none (one gain set)"
    rpms = ", ".join(f"{pt[0] / 16:g}" for pt in running.points)
    from firmware.schedule import steps

    entries = (len(running.points) - 1) * steps(len(running.points)) + 1
    at = "not yet running" if running.entry is None else f"entry {running.entry} of {entries}"
    return f"{len(running.points)} points at {rpms} rpm, by setpoint ({at})"
