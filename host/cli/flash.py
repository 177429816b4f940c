"""``host flash PORT``: put this installation's firmware on the board (or the emulator)."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import click

from host.board import flash
from host.errors import HostError


def _interactive() -> bool:
    return sys.stdin.isatty()


@click.command(name="flash")
@click.argument("port")
@click.option("--board", type=click.Choice(["rp2", "esp32"]), default="rp2", show_default=True,
              help="The board's port of MicroPython (ignored for the emulator).")
@click.option("--mpy/--py", default=None,
              help="Compile with mpy-cross (--mpy) or copy the sources (--py).  Default: .mpy "
                   "where the board's MicroPython reads mpy-cross's format, else the sources.")
@click.option("--yes", is_flag=True, help="Do not ask for confirmation.")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
def command(port: str, board: str, mpy: bool | None, yes: bool, baud: int) -> None:
    """Flash the firmware to the board on PORT through mpremote, reset it, check its version.

    Flashing stops the motor.  A port served by `host sim` is flashed by writing the emulated
    board's folder and power-cycling it.
    """
    from host.board import registry

    click.echo(f"Flashing {port} stops the motor: the firmware leaves its control loop "
               "with duty 0 and the board resets", err=True)
    if not yes and _interactive() and not click.confirm("Flash now?", default=False, err=True):
        raise HostError("not flashed: cancelled")
    emulator = registry.lookup(port)
    target = "sil" if emulator else board
    with tempfile.TemporaryDirectory(prefix="ebike-flash-") as tmp:
        if emulator:
            staged = _stage(target, Path(tmp), mpy, flash.emulator_mpy(emulator.micropython))
            flash.flash_emulator(emulator, staged, port, baud)
        else:
            released = flash.release(port, baud)
            if not released:
                click.echo(f"no ebike-tune firmware answers on {port}: mpremote connects "
                           "directly", err=True)
            staged = _stage(target, Path(tmp), mpy, flash.probe_repl(port))
            flash.run_mpremote(flash.mpremote_command(port, staged), staged.root)
    info = flash.wait_for_firmware(port, baud)
    flash.check_version(info, port)
    free = flash.heap_free(port, baud)
    warning = flash.heap_warning(port, free)
    if warning:
        click.echo(warning, err=True)
    where = f"emulator folder {emulator.board_dir}" if emulator else f"{target} board"
    kind = " (mpy)" if any(f.endswith(".mpy") for f in staged.files) else ""
    heap = f", {free} bytes of heap free" if free else ""
    click.echo(f"{port}: flashed {len(staged.files)} files{kind} to the "
               f"{where}; firmware {info.firmware_version} answers at {info.rate_hz} Hz{heap}")


def _stage(target: str, dest: Path, requested: bool | None,
           board_mpy: int | None) -> flash.Staged:
    """The files for the board: .mpy where it reads them (flash.choose_mpy), else the sources."""
    compiled, why_not = flash.choose_mpy(requested, board_mpy, flash.mpy_cross_version())
    if why_not:
        click.echo(f"host: note: copying the .py sources, not .mpy files: {why_not}; compiling "
                   "them at boot needs more heap (docs/firmware.md, \"RAM\")", err=True)
    return flash.stage(target, dest, compiled)
