"""``host sim``: the emulated board (real firmware, motor model) on a pty, until Ctrl-C.

The first line on stdout is the port path, so a script can read it and point every other
command at it: ``host capture $(head -1) ...``.  Events (boots, crashes, hangs, power cuts) and
the closing summary go to stderr.
"""

from __future__ import annotations

import signal
import sys
import time

import click

from host.errors import HostError

_POLL_S = 0.1


@click.command(name="sim")
@click.option("--plant", type=click.Choice(["bench", "road", "paper"]), default="bench",
              show_default=True, help="Motor model: wheel lifted, on a road, or the paper's G(s).")
@click.option("--set", "params", multiple=True, metavar="NAME=VALUE",
              help="A motor or road parameter of the plant (repeatable), e.g. --set r_ohm=0.3 "
                   "--set grade_percent=4: the fields of hil_sim.motor.MotorParams (bench, road) "
                   "and RoadLoad (road), pole_pairs (paper); jitter_us (any: the hall stamps' "
                   "jitter, a std in us); docs/emulator.md has their sources.")
@click.option("--realtime", is_flag=True,
              help="Pace at exactly 1x the wall clock and warn when the emulator falls behind.")
@click.option("--speed", type=click.FloatRange(0.01, 100.0), default=1.0, show_default=True,
              help="Simulated seconds per wall second.  The board's comm timeout is scaled "
                   "with it (2 s of wall time at any speed); other host timeouts assume 1x.")
@click.option("--seed", type=int, default=1, show_default=True, help="Seeds every random source.")
@click.option("--board-dir", type=click.Path(file_okay=False), default=None,
              help="The board's flash folder (default: a persistent one in ~/.cache, so saved "
                   "gains survive a restart).")
@click.option("--fresh", is_flag=True, help="Start from an empty temporary folder instead.")
@click.option("--firmware", "firmware_dir", type=click.Path(exists=True, file_okay=False),
              default=None, help="Flash this firmware package folder (with its main.py) "
                                 "instead of the installed one.")
@click.option("--rate-hz", type=int, default=200, show_default=True, help="Lockstep rate.")
@click.option("--baud", type=click.IntRange(1200), default=115200, show_default=True,
              help="Serial line rate the pty is limited to.")
@click.option("--duration", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Stop after this many simulated seconds (default: at Ctrl-C).")
@click.option("--hall-dropout", type=click.FloatRange(0, 1), default=0.0,
              help="Probability that a hall edge is lost.")
@click.option("--hall-glitch", type=click.FloatRange(0), default=0.0,
              help="Spurious hall pulses per second.")
@click.option("--serial-corrupt", type=click.FloatRange(0, 1), default=0.0,
              help="Probability that a serial byte (either way) has a bit flipped.")
@click.option("--serial-drop", type=click.FloatRange(0, 1), default=0.0,
              help="Probability that a serial byte (either way) is lost.")
@click.option("--brake-at", type=click.FloatRange(0), default=None,
              help="Press the brake at this simulated time (s).")
@click.option("--power-cut-at", type=click.FloatRange(0), multiple=True,
              help="Cut the power at this simulated time (s); repeatable.")
@click.option("--power-off", type=click.FloatRange(0), default=0.5, show_default=True,
              help="Seconds the power stays off after a cut.")
@click.option("--grade-step-at", type=click.FloatRange(0), default=None,
              help="Road plant: the grade steps to --grade-percent at this simulated time (s), "
                   "a torque step on the wheel (a hill's foot).")
@click.option("--grade-percent", type=click.FloatRange(-100, 100), default=None,
              help="The grade after --grade-step-at (%, positive uphill).")
def command(plant, params, realtime, speed, seed, board_dir, fresh, firmware_dir, rate_hz, baud,
            duration, hall_dropout, hall_glitch, serial_corrupt, serial_drop, brake_at,
            power_cut_at, power_off, grade_step_at, grade_percent) -> None:
    """Run the firmware in the MicroPython unix port against a motor model, served on a pty.

    Simulated time runs at --speed times the wall clock (1x by default: the host's timeouts,
    heartbeats and `capture --seconds` are wall-clock times).  Ctrl-C stops it (exit 0).
    """
    from hil_sim import board_folder
    from hil_sim.emulator import Emulator

    if realtime and speed != 1.0:
        raise HostError("--realtime runs at 1x: leave out --speed")
    if fresh and board_dir:
        raise HostError("--fresh and --board-dir exclude each other")
    if (grade_step_at is None) != (grade_percent is None):
        raise HostError("--grade-step-at and --grade-percent go together")
    if grade_step_at is not None and plant != "road":
        raise HostError(f"--grade-step-at needs --plant road (the {plant} plant has no road)")
    options = _plant_options(plant, params)
    folder = None if fresh else (board_dir or board_folder.default_board_dir())
    sim = Emulator(plant=plant, seed=seed, board_dir=folder, speed=speed, rate_hz=rate_hz,
                   baud=baud, firmware_src=firmware_dir, plant_options=options)
    _schedule_faults(sim, hall_dropout, hall_glitch, serial_corrupt, serial_drop, brake_at,
                     power_cut_at, power_off)
    if grade_step_at is not None:
        sim.grade_step(grade_percent, at_s=grade_step_at)
    from host.board import registry

    reboots: list[int] = []  # SIGUSR1 only records; the serve loop acts between two periods
    previous = signal.signal(signal.SIGTERM, _interrupt)
    previous_usr1 = signal.signal(registry.REBOOT_SIGNAL, lambda signum, frame: reboots.append(1))
    published = None
    try:
        _open(sim)
        published = sim.port
        registry.publish(published, sim.board_dir, micropython=sim.fw.micropython)  # host flash
        click.echo(sim.port)
        sys.stdout.flush()
        _serve(sim, duration, warn_lag=realtime, reboots=reboots)
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(registry.REBOOT_SIGNAL, previous_usr1)
        if published:
            registry.unpublish(published)
        sim.close()
    click.echo(_summary(sim), err=True)
    crashes = [detail for _, kind, detail in sim.events if kind == "crash"]
    if crashes:  # the emulator served on, as a crashed board sits there; the user must know
        raise HostError(f"the firmware crashed {len(crashes)} time(s); first: "
                        f"{crashes[0].splitlines()[0][:200]}")


def _plant_options(plant: str, params: tuple[str, ...]) -> dict:
    """--set values, typed and checked by building the plant once (so a bad value is one line
    before anything starts)."""
    from hil_sim import plants

    try:
        options = plants.parse_options(plant, params)
        plants.make_plant(plant, **options)
    except ValueError as exc:
        raise HostError(f"--set: {exc}") from None
    return options


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _open(sim) -> None:
    from hil_sim.board_folder import FolderBusy
    from hil_sim.firmware_proc import FirmwareError

    try:
        sim.start()
        # the port is named once the firmware has run its first period, as a board answers
        # once booted: its interpreter's start (seconds on a loaded machine) is not the host's
        # 3 tries of 0.3 s; a firmware that crashes or hangs there ends the period too
        sim.wait_until(2 * sim.period_us * 1e-6, timeout_s=60)  # the first period's reply
    except FolderBusy as exc:
        raise HostError(f"{exc}: use --board-dir or --fresh") from exc
    except (FirmwareError, OSError, RuntimeError) as exc:  # OSError: no main.py, no pty
        raise HostError(f"cannot start the emulator: {exc}") from exc


def _schedule_faults(sim, hall_dropout, hall_glitch, serial_corrupt, serial_drop, brake_at,
                     power_cut_at, power_off) -> None:
    if hall_dropout:
        sim.hall_dropout(hall_dropout, at_s=0.0)
    if hall_glitch:
        sim.hall_glitch(hall_glitch, at_s=0.0)
    if serial_corrupt or serial_drop:
        sim.serial_faults(drop_rate=serial_drop, corrupt_rate=serial_corrupt, at_s=0.0)
    if brake_at is not None:
        sim.set_brake(True, at_s=brake_at)
    for t_s in power_cut_at:
        sim.power_cut(at_s=t_s, off_s=power_off)


def _serve(sim, duration, warn_lag: bool, reboots: list[int]) -> None:
    """Report events until Ctrl-C, the duration, or an emulator failure; reboot on request."""
    shown, lags = 0, 0
    try:
        while duration is None or sim.t_s < duration:
            time.sleep(_POLL_S)
            if reboots:  # `host flash` rewrote the board folder: power-cycle, as a board resets
                reboots.clear()
                sim.power_cut(at_s=None, off_s=0.1)
            shown = _show_events(sim, shown)
            if sim.error is not None:
                raise HostError(f"emulator stopped: {sim.error}")
            if warn_lag and sim.lag_resets > lags:
                lags = sim.lag_resets
                click.echo(f"sim: fell behind the wall clock ({lags} times)", err=True)
    except KeyboardInterrupt:
        pass
    _show_events(sim, shown)


def _show_events(sim, shown: int) -> int:
    events = sim.events
    for t_s, kind, detail in events[shown:]:
        click.echo(f"sim: {t_s:10.3f} s  {kind}: {detail}", err=True)
    return len(events)


def _summary(sim) -> str:
    s = sim.stats()
    return (f"sim: {s['sim_s']:.3f} simulated s in {s['wall_s']:.3f} wall s "
            f"({s['speedup'] or 0:.2f}x; could run at {s['max_speedup'] or 0:.1f}x), "
            f"{s['boots']} boots, {s['hangs']} hangs")
