"""``host restore PORT board.json``: put a backup's gains back on a board, verified."""

from __future__ import annotations

import click

from host.board import link as linkmod
from host.board import motion
from host.cli.push import push
from host.errors import HostError
from host.files import backupfile


@click.command(name="restore")
@click.argument("port")
@click.argument("backup_path", metavar="BOARD.json")
@click.option("--save", is_flag=True, help="Also store the gains in the board's flash "
              "(refused while the motor runs).")
@click.option("--force", is_flag=True, help="Restore onto another firmware version or "
              "control rate.")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
def command(port: str, backup_path: str, save: bool, force: bool, baud: int) -> None:
    """Set the gains (or the gain table by speed) of BOARD.json (from `host backup`, or `host
    status --json`) on the board at PORT and read them back; refused for another firmware
    version or control rate unless --force. The limits and failsafe settings are compiled
    into the firmware: a restore names those that differ from the backup's."""
    doc = backupfile.read(backup_path)
    q23 = backupfile.gains_q23(doc)
    points = backupfile.table(doc)
    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        problems = []
        if info.firmware_version != doc["firmware_version"]:
            problems.append(f"the backup is of firmware {doc['firmware_version']}, the board "
                            f"runs {info.firmware_version}")
        if info.rate_hz != doc["rate_hz"]:
            problems.append(f"the backup's gains are for {doc['rate_hz']} Hz, the board runs "
                            f"{info.rate_hz} Hz")
        if problems and not force:
            raise HostError(f"refusing {backup_path}: {'; '.join(problems)} (--force restores "
                            "anyway)")
        differ = []
        if doc.get("config") is not None:
            now = motion.board_config(lnk)
            differ = [f"{k} {doc['config'][k]} -> {now[k]}" for k in now
                      if now[k] != doc["config"][k]]
        push(lnk, q23, save, points)
    for problem in problems:
        click.echo(f"host: warning: restored despite: {problem}", err=True)
    if differ:
        click.echo(f"host: warning: the board's settings differ from the backup's (firmware "
                   f"Config, not restorable over the wire): {', '.join(differ)}", err=True)
    what = (f"kp_q23 {q23[0]} ki_q23 {q23[1]} kd_q23 {q23[2]}" if points is None else
            f"a gain table of {len(points)} points at "
            + ", ".join(f"{pt[0] / 16:g}" for pt in points) + " rpm")
    click.echo(f"{port}: restored {what} from {backup_path}, verified"
               + (", saved" if save else ", not saved (--save to keep)"))
