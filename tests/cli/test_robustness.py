"""Every host command, given bad input: one `host: ...` line, exit != 0, no traceback, and the
output files it would write left exactly as they were (each is created beforehand).

Bad files (empty, truncated, wrong version, non-numeric, NaN, binary junk) for the commands that
read one; a missing port, a busy port and a board that never answers for the commands that open
one; the port lost at a random moment of a capture on the emulator.  In-process
(tests/hosttools.run) for speed, and each command once as a real subprocess.
"""

from __future__ import annotations

import contextlib
import json
import os
import resource
import signal
import subprocess
import sys

import numpy as np
import pytest
import serial
from hosttools import ROOT, gains, host, one_line_error, run
from sil_safety import LOSSES, capture_with_loss

from hil_sim import board_folder
from host.files import gainsfile, modelfile
from host.files.runlog import RunLogWriter, read_run
from tests.peer import Peer

KEEP = "known content: must survive a failed command\n"
JUNK = bytes((i * 97 + 13) & 0xFF for i in range(1024))  # deterministic binary noise
MISSING_PORT = "/dev/ebike-tune-no-such-port"


def write_run_csv(path) -> None:
    """A valid run log: a first-order motor under a PRBS on duty, 200 Hz, 20 s."""
    rng = np.random.default_rng(1)
    n = 4000
    duty = 0.4 + 0.1 * np.sign(rng.standard_normal(n // 40)).repeat(40)
    rpm = np.zeros(n)
    for k in range(1, n):
        rpm[k] = rpm[k - 1] + (400 * duty[k - 1] - rpm[k - 1]) * 0.05
    with RunLogWriter(path, {"firmware_version": "0.1.0", "rate_hz": 200}) as log:
        for k in range(n):
            log.write_row((k / 200, k & 0xFF, 0.0, rpm[k], duty[k], 0, 0))


def write_model_json(path) -> None:
    modelfile.write_model(path, modelfile.Model(
        num=(2000.0,), den=(1.0, 5.0), sample_rate_hz=200.0, operating_point_duty=0.4,
        operating_point_rpm=160.0, fit_estimation_percent=95.0, fit_validation_percent=94.0,
        source={"file": "run.csv"}))


def write_gains_json(path) -> None:
    gainsfile.write(path, gains())


VALID = {"csv": write_run_csv, "model": write_model_json, "gains": write_gains_json}


def _swap_number(text: str, new: str) -> str:
    """Replace the first number on the first data row (CSV) or in "num" (JSON)."""
    if text.startswith("#"):
        lines = text.splitlines(keepends=True)
        row = next(i for i, ln in enumerate(lines) if ln[:1].isdigit())
        lines[row] = new + lines[row][lines[row].index(","):]
        return "".join(lines)
    doc = json.loads(text)
    key = "num" if "num" in doc else "kp"
    doc[key] = [new] if key == "num" else new
    return json.dumps(doc).replace(f'"{new}"', new if new == "NaN" else f'"{new}"')


def _wrong_version(text: str) -> str:
    if text.startswith("#"):
        return text.replace("# format_version: 1", "# format_version: 7")
    doc = json.loads(text)
    doc["version"] = 7
    return json.dumps(doc)


BAD = {
    "empty": lambda text: b"",
    "truncated": lambda text: text.encode()[: len(text) // 2],
    "wrong version": lambda text: _wrong_version(text).encode(),
    "non-numeric": lambda text: _swap_number(text, "abc").encode(),
    "NaN": lambda text: _swap_number(text, "NaN").encode(),
    "binary junk": lambda text: JUNK,
}


def bad_file(tmp_path, kind: str, bad: str, name: str):
    path = tmp_path / name
    VALID[kind](path)
    path.write_bytes(BAD[bad](path.read_text()))
    return path


def outputs(tmp_path, *names: str) -> list:
    paths = [tmp_path / n for n in names]
    for p in paths:
        p.write_text(KEEP)
    return paths


def unchanged(paths) -> None:
    for p in paths:
        assert p.read_text() == KEEP, p
    stray = [p.name for p in paths[0].parent.iterdir() if p.name.endswith(".tmp")] if paths else []
    assert stray == []


# -- files --------------------------------------------------------------------------------


@pytest.mark.parametrize("bad", BAD)
def test_identify_bad_run_log(tmp_path, bad):
    run_csv = bad_file(tmp_path, "csv", bad, "run.csv")
    outs = outputs(tmp_path, "model.json", "fit.png")
    r = run("identify", str(run_csv), "-o", str(outs[0]), "--plot", str(outs[1]))
    one_line_error(r, "run.csv")
    unchanged(outs)


@pytest.mark.parametrize("bad", BAD)
def test_tune_bad_model(tmp_path, bad):
    model = bad_file(tmp_path, "model", bad, "model.json")
    outs = outputs(tmp_path, "gains.json", "step.png")
    r = run("tune", str(model), "-o", str(outs[0]), "--plot", str(outs[1]))
    one_line_error(r, "model.json")
    unchanged(outs)


@pytest.fixture(scope="module")
def peer():
    with Peer(exact=True) as board:  # host trial waits for the exact setpoint
        yield board


@pytest.mark.parametrize("bad", BAD)
def test_push_bad_gains(tmp_path, peer, bad):
    path = bad_file(tmp_path, "gains", bad, "gains.json")
    before = peer.gains
    one_line_error(run("push", peer.path, str(path), "--save"), "gains.json")
    assert peer.gains == before and peer.saved_gains is None  # nothing reached the board


def test_sim_firmware_folder_without_main(tmp_path):
    (tmp_path / "fw").mkdir()
    one_line_error(run("sim", "--fresh", "--firmware", str(tmp_path / "fw")), "main.py")


@pytest.mark.parametrize("args, words", [
    (("--set", "r_ohm=-1"), ("r_ohm must be > 0",)),
    (("--set", "nope=1"), ("no parameter 'nope'", "r_ohm")),
    (("--plant", "paper", "--set", "r_ohm=0.3"), ("no parameter 'r_ohm'",)),
    (("--set", "v_bus_v"), ("NAME=VALUE",)),
])
def test_sim_bad_parameters_are_one_line_before_anything_starts(tmp_path, args, words):
    board = tmp_path / "board"
    one_line_error(run("sim", "--board-dir", str(board), *args), "--set", *words)
    assert not board.exists()  # nothing flashed, nothing locked


@pytest.mark.parametrize("args, words", [
    (("--grade-step-at", "5"), ("go together",)),
    (("--grade-percent", "4"), ("go together",)),
    (("--grade-step-at", "5", "--grade-percent", "4"), ("--plant road", "bench")),
])
def test_sim_grade_step_errors_are_one_line_before_anything_starts(tmp_path, args, words):
    board = tmp_path / "board"
    one_line_error(run("sim", "--board-dir", str(board), *args), *words)
    assert not board.exists()


def test_sim_parameters_reach_the_emulators_plant(monkeypatch):
    import hil_sim.emulator

    seen = {}

    class Stop(Exception):
        pass

    def fake(**kw):
        seen.update(kw)
        raise Stop

    monkeypatch.setattr(hil_sim.emulator, "Emulator", fake)
    with pytest.raises(Stop):
        run("sim", "--fresh", "--plant", "road", "--set", "grade_percent=4", "--set",
            "i_max_a=30", "--set", "synchronous=false")
    assert seen["plant"] == "road"
    assert seen["plant_options"] == {"grade_percent": 4.0, "i_max_a": 30.0, "synchronous": False}


def test_sim_board_folder_in_use(tmp_path):
    lock = board_folder.FolderLock(tmp_path)
    lock.acquire()
    try:
        one_line_error(run("sim", "--board-dir", str(tmp_path)), "in use")
    finally:
        lock.release()


def number_options(command: str) -> list[str]:
    """The longest name of every option of ``command`` that takes a float, from click's own
    command table: a new one joins the walk below by itself."""
    import click

    from host.cli import cli

    return sorted(max(p.opts, key=len) for p in cli.get_command(click.Context(cli), command).params
                  if isinstance(p, click.Option) and isinstance(p.type, click.types.FloatParamType))


def test_the_walk_sees_the_tune_limits():
    assert {"--max-ms", "--max-duty-noise", "--max-overshoot"} <= set(number_options("tune"))


@pytest.mark.parametrize("option", number_options("tune"))
@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_tune_number_options_refuse_non_finite_values(tmp_path, option, value):
    """Each float option of `host tune` (the hard limits --max-ms and --max-duty-noise among
    them), given a non-finite value: one `host:` line naming the option, nothing written."""
    model = tmp_path / "model.json"
    modelfile.write_model(model, modelfile.Model((800.0,), (1.0, 2.0), 200.0, 0.5, 200.0,
                                                 99.0, 99.0))
    outs = outputs(tmp_path, "gains.json")
    r = run("tune", str(model), "--method", "rules", "-o", str(outs[0]), option, value)
    one_line_error(r, option.lstrip("-"))
    unchanged(outs)


# -- ports --------------------------------------------------------------------------------

# command -> (extra arguments, output files it writes)
PORT_COMMANDS = {
    "capture": (["--seconds", "0.5", "-o", "{out0}"], ["run.csv"]),
    "status": ([], []),
    "monitor": (["--seconds", "0.5"], []),
    "excite": (["--step", "--amplitude", "0.1", "--seconds", "1", "-o", "{out0}"], ["run.csv"]),
    "autotune": (["--csv", "{out0}", "-o", "{out1}"], ["relay.csv", "gains.json"]),
    "push": (["{gains}"], []),
    "step": (["--rpm", "100", "--seconds", "1", "-o", "{out0}", "--plot", "{out1}"],
             ["step.csv", "step.png"]),
    "flash": (["--yes"], []),
}


def error(r, command: str, *words: str) -> None:
    """one_line_error; `host flash` first warns on stderr that flashing stops the motor (and
    may say that mpremote connects directly): one `host:` line, the last."""
    if command == "flash":
        lines = r.stderr.strip().splitlines()
        assert lines[0].startswith("Flashing ") and len(lines) <= 3, r.stderr
        assert [x for x in lines if x.startswith("host:")] == lines[-1:], r.stderr
        r.stderr = lines[-1]
    one_line_error(r, *words)


def port_args(tmp_path, command: str, port: str) -> tuple[list[str], list]:
    extra, names = PORT_COMMANDS[command]
    outs = outputs(tmp_path, *names)
    gains_path = tmp_path / "in-gains.json"
    write_gains_json(gains_path)
    fill = {f"out{i}": str(p) for i, p in enumerate(outs)} | {"gains": str(gains_path)}
    return [command, port] + [a.format(**fill) for a in extra], outs


@pytest.mark.parametrize("command", PORT_COMMANDS)
def test_missing_port(tmp_path, command):
    args, outs = port_args(tmp_path, command, MISSING_PORT)
    error(run(*args), command, MISSING_PORT)
    unchanged(outs)


@pytest.mark.parametrize("command", PORT_COMMANDS)
def test_busy_port(tmp_path, peer, command):
    args, outs = port_args(tmp_path, command, peer.path)
    with serial.Serial(peer.path, exclusive=True):
        r = run(*args)
    error(r, command, "busy")
    unchanged(outs)


@pytest.fixture(scope="module")
def mute_peer():
    with Peer(mute=True) as board:
        yield board


@pytest.mark.parametrize("command", sorted(PORT_COMMANDS))
def test_board_that_does_not_answer(tmp_path, mute_peer, command, monkeypatch):
    # host flash then asks mpremote for a REPL, which the silent peer never gives
    monkeypatch.setattr("host.board.flash.PROBE_TIMEOUT_S", 2.0)
    args, outs = port_args(tmp_path, command, mute_peer.path)
    error(run(*args), command, "no MicroPython REPL" if command == "flash" else "does not answer")
    unchanged(outs)


# -- each command once as a real subprocess -----------------------------------------------


@pytest.mark.parametrize("command", sorted(PORT_COMMANDS) + ["identify", "tune", "sim"])
def test_as_a_subprocess(tmp_path, command):
    if command in PORT_COMMANDS:
        args, outs = port_args(tmp_path, command, MISSING_PORT)
    elif command == "sim":
        (tmp_path / "fw").mkdir()
        args, outs = ["sim", "--fresh", "--firmware", str(tmp_path / "fw")], []
    else:
        kind = "csv" if command == "identify" else "model"
        path = bad_file(tmp_path, kind, "binary junk", "in.file")
        outs = outputs(tmp_path, "out.json")
        args = [command, str(path), "-o", str(outs[0])]
    error(host(*args, timeout=60), command)
    unchanged(outs)


def _run_log(path, rpm_of_duty) -> None:
    rng = np.random.default_rng(0)
    duty = 0.4 + 0.1 * np.sign(rng.standard_normal(100)).repeat(40)
    rpm = rpm_of_duty(duty)
    with RunLogWriter(path, {"rate_hz": 200}) as log:
        for k in range(len(duty)):
            log.write_row((k / 200, k & 0xFF, 0.0, rpm[k], duty[k], 0, 0))


@pytest.mark.parametrize("rpm_of_duty", [
    lambda d: np.round(400 * d / 16) * 16,  # a static, quantised response
    lambda d: np.linspace(0.0, 2000.0, len(d)),  # drifts, whatever the duty
    lambda d: 1e6 * d,
], ids=["quantised", "drift", "huge"])
def test_identify_numerical_failure_is_one_line(tmp_path, rpm_of_duty):
    """These valid logs made scipy raise "array must not contain infs or NaNs" from the fit."""
    _run_log(tmp_path / "run.csv", rpm_of_duty)
    outs = outputs(tmp_path, "model.json")
    for extra in ([], ["--auto"]):
        r = run("identify", str(tmp_path / "run.csv"), "-o", str(outs[0]), *extra)
        if r.returncode == 0:  # the fit may learn to cope: then its model must be readable
            modelfile.read_model(outs[0])
            outs[0].write_text(KEEP)
        else:
            one_line_error(r, "run.csv")
            unchanged(outs)


# -- the port lost during a capture (python -m bench safety runs >= 50) -----------------------

REASONS = {"link cut": "no telemetry", "power cut": "reset", "emulator gone": "vanished"}


@pytest.mark.parametrize("loss", LOSSES)
def test_partial_capture_parses_and_says_why(tmp_path, loss):
    import random

    after_s = random.Random(loss).uniform(0.3, 1.0)
    got = capture_with_loss(tmp_path / "run.csv", loss, after_s)
    assert got["returncode"] == 1 and "Traceback" not in got["stderr"]
    assert got["stderr"].strip().splitlines()[-1].startswith("host: capture ended early")
    assert REASONS[loss] in got["stop_reason"]
    assert got["rows"] == got["frames"] > 50
    assert got["lost_before"] == got["lost"]


# -- every output path into a read-only folder and onto a full disk -------------------------

# (command, option) -> (file name, the command line that makes the command write it).  {out}
# is the path under test, {ok} a writable folder for the command's other outputs, {port},
# {csv} and {model} its inputs.  A new path option of any command fails
# test_every_path_option_is_an_output_with_a_recipe until it is listed here or in INPUT_OPTIONS.
OUTPUT_RECIPES = {
    ("identify", "--output"): ("model.json", ["{csv}", "-o", "{out}"]),
    ("identify", "--plot"): ("fit.png", ["{csv}", "-o", "{ok}/model.json", "--plot", "{out}"]),
    ("tune", "--output"): ("gains.json", ["{model}", "--method", "rules", "-o", "{out}"]),
    ("tune", "--plot"): ("step.png", ["{model}", "--method", "rules", "--plot", "{out}"]),
    ("capture", "--output"): ("run.csv", ["{port}", "--seconds", "0.3", "-o", "{out}"]),
    ("excite", "--output"): ("run.csv", ["{port}", "--step", "--amplitude", "0.1", "--seconds",
                                         "0.5", "-o", "{out}"]),
    ("step", "--output"): ("step.csv", ["{port}", "--rpm", "100", "--seconds", "0.5", "-o",
                                        "{out}"]),
    ("step", "--plot"): ("step.png", ["{port}", "--rpm", "100", "--seconds", "0.5", "-o",
                                      "{ok}/step.csv", "--plot", "{out}"]),
    ("autotune", "--csv"): ("relay.csv", ["{port}", "--csv", "{out}"]),
    ("autotune", "--output"): ("gains.json", ["{port}", "--csv", "{ok}/relay.csv", "-o",
                                              "{out}"]),
    ("sim", "--board-dir"): ("board", ["--board-dir", "{out}", "--duration", "0.1"]),
    ("backup", "--output"): ("board.json", ["{port}", "-o", "{out}"]),
    ("survey", "--out-dir"): ("survey", ["{port}", "--speeds", "100", "-o", "{out}"]),
    ("trial", "--output"): ("trial.csv", ["{port}", "{gains}", "--force", "--from-rpm", "100",
                                          "--seconds", "0.5", "-o", "{out}"]),
}
# path or text options that name no file the command writes
INPUT_OPTIONS = {("push", "--method"), ("sim", "--set"), ("sim", "--firmware"),
                 ("tune", "--bounds"), ("tune", "--relay"), ("tune", "--schedule"),
                 ("trial", "--method"),
                 ("trial", "--model"), ("dashboard", "--model"), ("dashboard", "--gains"),
                 ("push", "--model"), ("step", "--model"), ("survey", "--speeds")}
# outputs written only from a running page (the dashboard's record button:
# tests/board/test_dashboard.py records a run log through it), not by a command that ends
INTERACTIVE_OUTPUTS = {("dashboard", "--out-dir")}


def path_options() -> set[tuple[str, str]]:
    """(command, longest option name) of every option that takes a path or free text, from
    click's own command table."""
    import click

    from host.cli import COMMANDS, cli

    found = set()
    for name in COMMANDS:
        for param in cli.get_command(click.Context(cli), name).params:
            if (isinstance(param, click.Option) and not param.is_flag
                    and isinstance(param.type, (click.types.StringParamType, click.Path))):
                found.add((name, max(param.opts, key=len)))
    return found


def test_every_path_option_is_an_output_with_a_recipe():
    assert path_options() - INPUT_OPTIONS - INTERACTIVE_OUTPUTS == set(OUTPUT_RECIPES)


@contextlib.contextmanager
def unwritable(folder, condition: str):
    """``folder`` read-only (immutable for root, whom modes do not stop), or every regular
    file's size limited to 0 bytes (a full disk: writes fail with EFBIG)."""
    if condition == "full disk":
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        previous = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (0, hard))
        try:
            yield
        finally:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
            signal.signal(signal.SIGXFSZ, previous)
    elif os.geteuid() == 0:
        if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode:
            pytest.skip("root, and chattr +i is not available to make a folder read-only")
        try:
            yield
        finally:
            subprocess.run(["chattr", "-i", str(folder)], check=True)
    else:
        folder.chmod(0o555)
        try:
            yield
        finally:
            folder.chmod(0o755)


def _tree(folder) -> dict:
    return {str(p.relative_to(folder)): p.read_bytes() if p.is_file() else None
            for p in sorted(folder.rglob("*"))}


@pytest.mark.parametrize("condition", ["read-only folder", "full disk"])
@pytest.mark.parametrize("command, option", sorted(OUTPUT_RECIPES))
def test_output_that_cannot_be_written_is_one_line_and_leaves_nothing(tmp_path, peer, command,
                                                                      option, condition):
    name, recipe = OUTPUT_RECIPES[command, option]
    ok, bad = tmp_path / "ok", tmp_path / "bad"
    ok.mkdir()
    bad.mkdir()
    out = bad / name
    if option != "--board-dir":
        out.write_text(KEEP)  # an earlier file of that name: it must survive
    inputs = tmp_path / "in"
    inputs.mkdir()
    write_run_csv(inputs / "run.csv")
    write_model_json(inputs / "model.json")
    gainsfile.write(inputs / "gains.json", gains())
    fill = {"out": out, "ok": ok, "port": peer.path, "csv": inputs / "run.csv",
            "model": inputs / "model.json", "gains": inputs / "gains.json"}
    before = _tree(bad)
    with unwritable(bad, condition):
        r = run(command, *[a.format(**fill) for a in recipe])
    lines = r.stderr.strip().splitlines()  # a capture's summary may come first
    assert r.returncode != 0 and "Traceback" not in r.stderr, r.stderr
    assert [x for x in lines if x.startswith("host:")] == lines[-1:], r.stderr
    assert ("cannot" if condition == "full disk" else str(out)) in lines[-1]
    after = _tree(bad)
    if option == "--board-dir":  # the emulator took the folder (its empty lock) and wrote none
        after = {k: v for k, v in after.items() if (k, v) not in (("board", None),
                                                                  ("board/.sil-lock", b""))}
    assert after == before  # nothing written, nothing half, the earlier file intact
    for path in ok.iterdir():  # another output the command finished is whole
        assert not path.name.startswith("."), path  # no temporary file left
        read_run(path) if path.suffix == ".csv" else modelfile.read_model(path)


FORGED_INPUTS = {"csv": ("identify", "run log"), "model": ("tune", "model file"),
                 "gains": ("push", "gains file")}


def _forged(tmp_path, kind: str, forgery: str):
    path = tmp_path / {"csv": "run.csv", "model": "model.json", "gains": "gains.json"}[kind]
    if forgery == "symlink to /dev/zero":
        path.symlink_to("/dev/zero")
    elif forgery == "FIFO":
        os.mkfifo(path)
    elif forgery == "folder":
        path.mkdir()
    elif forgery == "too large":
        VALID[kind](path)
        with open(path, "r+b") as f:
            f.truncate(1 << 30)  # sparse
    elif forgery == "nested 100 000 deep":
        path.write_text("[" * 100_000 + "]" * 100_000)
    return path


@pytest.mark.parametrize("forgery, reason", [
    ("symlink to /dev/zero", "is a character device, not a regular file"),
    ("FIFO", "is a FIFO (named pipe), not a regular file"),
    ("folder", "is a "),  # a folder, or click's "is a directory" for identify's RUN_CSV
    ("too large", "larger than"),
    ("nested 100 000 deep", "nested too deeply to parse"),
])
@pytest.mark.parametrize("kind", FORGED_INPUTS)
def test_special_and_forged_input_files_are_one_line_at_once(tmp_path, peer, kind, forgery,
                                                             reason):
    """A /dev/zero symlink read without bound (MemoryError), a FIFO blocked for ever, deep
    JSON raised RecursionError, a folder was click's usage error."""
    if forgery == "nested 100 000 deep" and kind == "csv":
        pytest.skip("a run log is not JSON")
    path = _forged(tmp_path, kind, forgery)
    command, what = FORGED_INPUTS[kind]
    outs = outputs(tmp_path, "out.json")
    args = {"identify": [str(path), "-o", str(outs[0])], "tune": [str(path), "-o", str(outs[0])],
            "push": [peer.path, str(path)]}[command]
    before = peer.gains
    r = run(command, *args)
    one_line_error(r, str(path), reason)
    if not forgery.startswith("nested") and (kind, forgery) != ("csv", "folder"):
        assert r.stderr.startswith(f"host: cannot read {what} {path}: {reason}")
    unchanged(outs)
    assert peer.gains == before


def test_the_fit_refuses_non_finite_equations_instead_of_spinning():
    """prepare() takes any finite log (read_run refuses absurd values before it): an rpm of
    1e308 made LAPACK's least squares in SRIVC spin for minutes inside identify_auto."""
    script = """
import numpy as np
from host import identify as idf
rng = np.random.default_rng(1)
duty = 0.4 + 0.1 * np.sign(rng.standard_normal(100)).repeat(40)
rpm = np.zeros(len(duty))
for k in range(1, len(duty)):
    rpm[k] = rpm[k - 1] + (400 * duty[k - 1] - rpm[k - 1]) * 0.05
rpm[5] = 1e308
record = idf.prepare(np.arange(len(duty)) / 200, duty, rpm)
try:
    with np.errstate(all="ignore"):
        idf.identify_auto(record)
except np.linalg.LinAlgError as exc:
    print("refused:", exc)
"""
    r = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True,
                       timeout=120)
    assert "refused: the instrumental-variable equations are not finite" in r.stdout, r.stderr
