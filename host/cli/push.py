"""``host push PORT gains.json``: check the gains, set them on the board, verify, optionally save.

A file with a gain table by speed (gains.json's ``schedule``) sends the table instead of the
single set (for its chosen method): point by point, read back whole, saved whole.

The file's q23 integers are what is sent (they are what the tuner simulated); another of its
``methods`` is quantised with the firmware's own rounding (`firmware.fixedpoint.gain_to_q23`).
Refused unless ``--force``: margins below the tuner's limits (`host.tuning.engine.Constraints`), a
closed loop the tuner found unstable (a margin <= 0 or -inf), a margin not recorded (null), or a
board whose control rate is not the one the gains were tuned for.  With ``--model`` and a table,
every entry of the table's grid (`host.board.table.entries`: each runs at its own speed) must
meet the margins too, all on that one model (gains.json keeps no model per speed); without it
a table is pushed with a warning that its entries went unchecked.  A board reset anywhere in
the sequence is an error that says what the board runs and whether the gains are saved
(`push`).
"""

from __future__ import annotations

import click

from firmware import protocol_host as protocol
from firmware.fixedpoint_host import gain_to_q23, q23_to_gain
from host.board import link as linkmod
from host.board import table as tablemod
from host.errors import HostError, NoAnswer, Refused
from host.files import gainsfile
from host.tuning.limits import margin_problems


def _refuse_or_warn(problems: list[str], force: bool, what: str) -> None:
    if not problems:
        return
    text = "; ".join(problems)
    if not force:
        raise HostError(f"refusing {what}: {text} (--force pushes them anyway)")
    click.echo(f"host: warning: pushing {what} despite: {text}", err=True)


class ResetWatch:
    """Whether the board reset since this was made: a boot frame arrived (the firmware sends
    one at boot, ahead of any reply, so it comes before the reply of the first command the new
    boot answers), or the uptime in ``status`` went backwards (the boot frame may be lost; this
    sees a reset only if the board had been up longer than the reset and a retry took)."""

    def __init__(self, lnk: linkmod.Link):
        self.lnk = lnk
        self.boots = lnk.boots
        self.uptime_ms = linkmod.status(lnk)["uptime_ms"]
        self.evidence: str | None = None

    def after(self, what: str) -> bool:
        """Called after each reply: True (and `evidence` set) once a boot frame came."""
        if self.evidence is None and self.lnk.boots != self.boots:
            self.evidence = f"a boot frame came before the reply to {what}"
        return self.evidence is not None

    def uptime(self) -> bool:
        """Ask status: True (and `evidence` set) if the uptime went backwards."""
        now_ms = linkmod.status(self.lnk)["uptime_ms"]
        if not self.after("status") and now_ms < self.uptime_ms:
            self.evidence = (f"its uptime went back from {self.uptime_ms / 1000:.1f} s to "
                             f"{now_ms / 1000:.1f} s")
        return self.evidence is not None


def push(lnk: linkmod.Link, q23: tuple[int, int, int], save: bool, points=None) -> None:
    """Set, read back and compare exactly, optionally save; HostError on any mismatch, and on
    a board reset anywhere in the sequence (which would leave other gains running or saved).

    With ``points`` (a gain table, `host.board.table`) the table is sent instead of ``q23``
    and read back whole.  The save names the gains (a table: its first point's), and the
    board stores what runs only if that is what the save names.
    """
    q23 = tuple(q23) if points is None else tuple(points[0][1:])
    sent = "set_gains" if points is None else "table"
    watch = ResetWatch(lnk)
    if points is None:
        lnk.request(protocol.T_SET_GAINS, q23)
    else:
        try:
            tablemod.send(lnk, points, run=True)
        except Refused as exc:  # a reset between two points: the new boot has none begun
            if watch.after(sent):
                raise HostError(_reset_message(lnk, watch, q23, points,
                                               False if save else None)) from exc
            raise
    watch.after(sent)
    back = _running(lnk, points)
    if watch.after("get_gains" if points is None else "get_table"):
        raise HostError(_reset_message(lnk, watch, q23, points, False if save else None))
    if back != (q23 if points is None else tuple(points)):
        what = "gains" if points is None else "table"
        raise HostError(f"board on {lnk.port} reads back {what} {back} after {sent} "
                        f"{q23 if points is None else tuple(points)}: not applied as sent")
    saved: bool | None = False
    if save:
        try:
            lnk.request(protocol.T_SAVE_GAINS, q23)
            saved = True
        except NoAnswer as exc:
            raise HostError(f"{exc}; the new gains run now, but whether they are saved is "
                            "unknown: push again with --save (a repeat is harmless), or "
                            "power-cycle the board and compare the gains `host status` "
                            "shows") from exc
        except Refused as exc:
            reset = watch.after("save_gains")
            if exc.error != protocol.E_GAINS_DIFFER and not reset:
                raise HostError(f"{exc}; the new gains run now but are not saved") from exc
            watch.evidence = watch.evidence or ("save_gains was refused: the board runs other "
                                                "gains than it read back")
            raise HostError(_reset_message(lnk, watch, q23, points, False)) from exc
    if (save and watch.after("save_gains")) or watch.uptime():
        raise HostError(_reset_message(lnk, watch, q23, points, saved if save else None))


def _running(lnk: linkmod.Link, points):
    """What the board runs, in the form pushed: its gains, or its table's points (None: no
    table runs)."""
    if points is None:
        return linkmod.gains(lnk)
    running = tablemod.read(lnk)
    return None if running is None else running.points


def _reset_message(lnk: linkmod.Link, watch: ResetWatch, q23: tuple, points,
                   saved: bool | None) -> str:
    """What a reset during the push left: the gains the board runs now, and what was saved
    (``saved`` None: no save was asked for)."""
    pushed = q23 if points is None else tuple(points)
    what = "gains" if points is None else "table"
    try:
        now = _running(lnk, points)
        other = f"other gains {linkmod.gains(lnk)}" if now is None else f"other {what} {now}"
    except HostError:
        now = other = None
    if now == pushed:
        runs = f"runs the pushed {what}"
    else:
        runs = f"runs {what} that could not be read" if other is None else f"runs {other}"
    done = saved is not False and now == pushed
    if saved is None:
        stored = ""
    elif points is None:
        stored = (f", and {'they' if now == pushed else 'the pushed gains'} are"
                  f"{'' if saved else ' not'} saved")
    else:
        stored = f", and the pushed table is{'' if saved else ' not'} saved"
    return (f"board on {lnk.port} reset during the push ({watch.evidence}): it {runs}"
            f"{stored}" + ("" if done else "; push again"))


@click.command(name="push")
@click.argument("port")
@click.argument("gains_path", metavar="GAINS.JSON")
@click.option("--method", default=None, help="Push this one of the file's methods "
              "(default: the file's chosen method).")
@click.option("--save", is_flag=True, help="Also store them in the board's flash "
              "(refused while the motor runs).")
@click.option("--force", is_flag=True, help="Push gains that fail the safety checks.")
@click.option("--model", "model_path", default=None, metavar="MODEL.json",
              help="Check the margins of the gains pushed on this model (the one they were "
                   "tuned on) instead of the margins the file recorded; a table's every entry "
                   "is checked on it.")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
def command(port: str, gains_path: str, method: str | None, save: bool, force: bool,
            model_path: str | None, baud: int) -> None:
    """Validate GAINS.JSON, set its gains (or its gain table by speed) on the board at PORT and
    verify them.

    The gains run at once (the firmware switches bumplessly); --save makes them survive a
    reset.  Refused unless --force: margins below 6 dB / 30 deg on the model they were tuned
    on, an unstable loop, margins not recorded, or a board whose control rate differs from the
    file's rate_hz.
    """
    gains = gainsfile.read(gains_path)
    name, q23 = gainsfile.choose(gains, method)
    # the file's table goes with its chosen method; another method is one set
    points = gainsfile.table(gains) if name == gains.method else None
    what = f"{gains_path} (method {name})"
    row = dict(gains.methods[name])
    if model_path is not None:  # the margins of what is pushed, on the model it names
        from host.cli.tune import predict

        obj = gains.objective
        margins, _ = predict(model_path, gains, q23, float(obj.get("from_rpm", 0.0)),
                             float(obj["setpoint_rpm"]), float(obj["horizon_s"]))
        row.update(margins)
        where = f"on {model_path}"
    else:
        recorded = tuple(gain_to_q23(row[k]) for k in ("kp", "ki", "kd"))
        if recorded != q23:  # the file's gains were edited after the tuner scored them
            _refuse_or_warn([f"its gains {q23} are not the ones the tuner scored {recorded}: "
                             "its margins do not describe them (--model MODEL.json computes "
                             "them)"], force, what)
        where = "as the tuner recorded them"
    _refuse_or_warn(margin_problems(row), force, what)
    entries = None
    if points is not None and model_path is not None:  # each entry runs at its own speed
        from host.board.trial import table_problems
        from host.cli.trial import table_margins

        entries = table_margins(model_path, gains, points)
        _refuse_or_warn(table_problems(entries, model_path), force, f"the table of {what}")
    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        if info.rate_hz != gains.rate_hz:
            _refuse_or_warn([f"tuned for {gains.rate_hz} Hz, the board runs {info.rate_hz} Hz"],
                            force, what)
        push(lnk, q23, save, points)
    if points is not None and entries is None:  # the file records its single set's margins
        click.echo(f"host: warning: the table's entries are not checked on a model: the margins "
                   f"{gains_path} records are its single set's (--model MODEL.json checks each "
                   "entry)", err=True)
    click.echo(f"{port}: method {name}" + ("" if points is None else
                                           f", a table of {len(points)} points by setpoint")
               + ", verified" + (", saved" if save else ", not saved (--save to keep)"))
    if points is not None:
        for pt in points:
            click.echo(f"  at {pt[0] / 16:g} rpm: " + "  ".join(
                f"{k} {q23_to_gain(v):.9g}" for k, v in zip(("kp", "ki", "kd"), pt[1:],
                                                             strict=True)))
        if entries is not None:
            from host.board.trial import least_margins

            click.echo(f"  table on {model_path}: {least_margins(entries)}")
        click.echo("  the single set below stays in the file for firmware without tables:")
    for key, value in zip(("kp", "ki", "kd"), q23, strict=True):
        click.echo(f"  {key} = {q23_to_gain(value):.9g}  ({key}_q23 {value})")
    for key, unit in (("gain_margin_db", "dB"), ("phase_margin_deg", "deg")):
        value = row.get(key)
        click.echo(f"  {key} = " + ("not recorded" if value is None else
                                    f"{value:.2f} {unit} ({where})"))
