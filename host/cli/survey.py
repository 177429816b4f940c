"""``host survey PORT --speeds 100,200,300``: identify the plant at each speed, one model each.

At each speed in turn the board holds it and runs the excitation of `host excite` -- closed
loop on the setpoint by default (`host.board.setpoint_excite`, safe on the road), or the
duty PRBS with ``--open-loop`` -- into ``run_<speed>rpm.csv``; once every run is in and the
motor is at rest, each is identified as `host identify` does (``model_<speed>rpm.json``).
``survey.json`` sums them up (speed, DC gain, poles, zeros, dead time, fits, file names) and
``survey.png`` plots the DC gain, the slowest pole and the dead time against speed: on a road,
where drag grows with speed, the plant's gain falls and its pole moves out.  A speed the board
cannot take, or hold, and a fault or a lost link mid-survey are one `host:` line, the motor
put back to rest first.
"""

from __future__ import annotations

import json
import os
import queue
from pathlib import Path

import click

from firmware import protocol_host as protocol
from host.board import capture, experiments, motion, setpoint_excite, settle
from host.board import link as linkmod
from host.errors import HostError
from host.files.surveyfile import FORMAT, VERSION


def parse_speeds(text: str) -> list[float]:
    """The speeds of ``--speeds``, rpm, increasing; HostError for a bad list."""
    speeds = []
    for part in text.split(","):
        try:
            rpm = float(part)
        except ValueError:
            raise HostError(f"--speeds: {part.strip()!r} is not a speed in rpm "
                            "(give e.g. 100,200,300)") from None
        if not rpm > 0 or rpm != rpm or rpm == float("inf"):
            raise HostError(f"--speeds: {part.strip()} rpm: each speed must be above 0")
        speeds.append(rpm)
    if len(set(speeds)) != len(speeds):
        raise HostError(f"--speeds: {text} names a speed twice")
    return sorted(speeds)


def _name(rpm: float) -> str:
    return f"{rpm:g}rpm"


def _out_dir(path: Path) -> bool:
    """Make ``path`` (True if made here) and prove it writable before the motor moves."""
    made = not path.exists()
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".survey-probe"
        with open(probe, "w") as f:
            f.write("x")
        probe.unlink()
    except OSError as exc:
        if made and path.is_dir():
            os.rmdir(path)
        raise HostError(f"cannot write {path}: {exc.strerror}") from None
    return made


@click.command(name="survey")
@click.argument("port")
@click.option("--speeds", required=True, help="Speeds to identify at, rpm (e.g. 100,200,300).")
@click.option("--open-loop", is_flag=True,
              help="Excite the duty (a PRBS of --amplitude) instead of the setpoint.")
@click.option("--amplitude-rpm", type=click.FloatRange(0, 200, min_open=True), default=20.0,
              show_default=True, help="Setpoint amplitude (closed loop), rpm.")
@click.option("--amplitude", type=click.FloatRange(0, 0.5, min_open=True), default=0.15,
              show_default=True, help="Duty amplitude with --open-loop.")
@click.option("--bit-ms", type=click.FloatRange(0, min_open=True), default=50.0,
              show_default=True, help="PRBS bit time.")
@click.option("--seconds", type=click.FloatRange(0.1, 600), default=60.0, show_default=True,
              help="Length of each excitation (its PRBS's full period, at most this).")
@click.option("--settle-s", type=click.FloatRange(0.05, 60), default=2.0, show_default=True,
              help="How long each speed must hold still before its excitation.")
@click.option("--settle-timeout-s", type=click.FloatRange(0.1), default=60.0, show_default=True,
              help="Give up on a speed that does not settle within this long.")
@click.option("--poles", type=click.IntRange(1, 6), default=3, show_default=True)
@click.option("--zeros", type=click.IntRange(0, 5), default=1, show_default=True)
@click.option("-o", "--out-dir", default="survey", show_default=True,
              help="Folder for the runs, models, survey.json and survey.png.")
@click.option("--json", "as_json", is_flag=True, help="Print survey.json on stdout.")
@click.option("--baud", default=115200, show_default=True, help="Line rate (ignored by USB CDC).")
def command(port: str, speeds: str, open_loop: bool, amplitude_rpm: float, amplitude: float,
            bit_ms: float, seconds: float, settle_s: float, settle_timeout_s: float, poles: int,
            zeros: int, out_dir: str, as_json: bool, baud: int) -> None:
    """Identify the motor on PORT at each of --speeds (closed loop by default)."""
    from host.cli.identify import identify_file
    from host.files import modelfile
    from host.files.atomic import atomic_write_text

    rpms = parse_speeds(speeds)
    if zeros >= poles:
        raise HostError(f"survey: {zeros} zeros need more than {zeros} poles")
    folder = Path(out_dir)
    runs = _capture(port, baud, rpms, folder, open_loop, amplitude_rpm, amplitude, bit_ms,
                    seconds, settle_s, settle_timeout_s)
    entries = []
    for rpm, csv in runs:
        result, model = identify_file(csv, poles, zeros, False, None, "auto", False)
        path = folder / f"model_{_name(rpm)}.json"
        modelfile.write_model(path, model)
        entries.append({"setpoint_rpm": rpm, "operating_rpm": model.operating_point_rpm,
                        "operating_duty": model.operating_point_duty, "dc_gain": model.dc_gain,
                        "dc_gain_std": model.dc_gain_std,
                        "poles": [[p.real, p.imag] for p in model.poles],
                        "zeros": [[z.real, z.imag] for z in model.zeros],
                        "dead_time_s": model.dead_time_s,
                        "fit_estimation_percent": model.fit_estimation_percent,
                        "fit_validation_percent": model.fit_validation_percent,
                        "gate_passed": not model.gate_failures,
                        "method": model.source["method"], "model": path.name,
                        "run": csv.name})
    doc = {"format": FORMAT, "version": VERSION,
           "excitation": "duty PRBS" if open_loop else "setpoint PRBS (closed loop)",
           "speeds": entries}
    atomic_write_text(folder / "survey.json", json.dumps(doc, indent=2) + "\n")
    from host import plots

    plots.survey(entries, folder / "survey.png")
    click.echo(json.dumps(doc, indent=2) if as_json else _table(entries, folder))


def _capture(port: str, baud: int, rpms: list[float], folder: Path, open_loop: bool,
             amplitude_rpm: float, amplitude: float, bit_ms: float, seconds: float,
             settle_s: float, settle_timeout_s: float) -> list[tuple[float, Path]]:
    """One run log per speed, the board back at rest afterwards whatever happened."""
    with linkmod.Link(port, baud) as lnk:
        info = linkmod.hello(lnk)
        config = motion.board_config(lnk)
        target = protocol.TARGET_DUTY if open_loop else protocol.TARGET_SETPOINT
        ex = experiments.excitation("prbs", amplitude if open_loop else amplitude_rpm, None, 1,
                                    bit_ms, 0.05, 5.0, seconds, info.rate_hz, target)
        for rpm in rpms:  # every speed checked before the motor moves
            motion.check_setpoint(rpm, config, "--speeds")
            if not open_loop:
                setpoint_excite.check_room(ex.kind, rpm, amplitude_rpm, config)
        _out_dir(folder)
        runs, failed = [], True
        try:
            for rpm in rpms:
                csv = folder / f"run_{_name(rpm)}.csv"
                try:
                    if open_loop:
                        summary, code, _ = experiments.run_open_loop(
                            lnk, info, ex, amplitude, rpm, 0.0, settle_s, settle_timeout_s,
                            str(csv))
                    else:
                        summary, code, _ = setpoint_excite.run(
                            lnk, info, ex, amplitude_rpm, rpm, 0.0, settle_s, settle_timeout_s,
                            str(csv))
                    lnk.request(protocol.T_STOP)  # the capture ends a little before the test
                    _drain(lnk)  # its last frames must not open the next speed's stream
                    if code:
                        raise HostError("interrupted (Ctrl-C)")
                    capture.ended_early(summary, (capture.COMPLETED,))
                    capture.check_losses(summary)
                except HostError as exc:
                    raise HostError(f"survey at {rpm:g} rpm: {exc}; the motor is put to rest"
                                    ) from None
                runs.append((rpm, csv))
            failed = False
        finally:
            settle.finish(lnk, stop_test=True, failed=failed)
    return runs


def _drain(lnk: linkmod.Link) -> None:
    while True:
        try:
            lnk.telemetry.get_nowait()
        except queue.Empty:
            return


def _table(entries: list[dict], folder: Path) -> str:
    rows = ["speed rpm  DC gain rpm/duty  slowest pole 1/s  dead time ms  fit val %  model"]
    for e in entries:
        slow = max(p[0] for p in e["poles"])
        gain = "inf" if e["dc_gain"] is None else f"{e['dc_gain']:.2f}"
        rows.append(f"{e['setpoint_rpm']:9g}  {gain:>16}  {slow:16.4g}  "
                    f"{e['dead_time_s'] * 1e3:12.3g}  {e['fit_validation_percent']:9.2f}  "
                    f"{e['model']}")
    rows.append(f"written: {folder / 'survey.json'}, {folder / 'survey.png'}")
    return "\n".join(rows)
