"""Operating a board: ``host setpoint``, ``stop``, ``clear-faults``, ``ports`` and ``status``
as a user types them, against the real firmware on the emulator's pty."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from types import SimpleNamespace

import pytest

from host import faults
from host.board import ports
from host.cli.monitor import format_line
from tests.hosttools import host, one_line_error, run
from tests.hosttools import sim as host_sim

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def sim(*args: str):
    return host_sim("--fresh", *args)


def last_line_error(r, *words: str) -> None:
    """Progress lines may come first (a line a second off a terminal); the error is last."""
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("host: "), r.stderr
    for word in words:
        assert word in last, last


def test_setpoint_holds_the_speed_then_stops(tmp_path):
    with sim("--speed", "3") as port:  # the default gains are slow: ~15 s of board time
        r = host("setpoint", port, "120", "--seconds", "5", timeout=60)
        assert r.returncode == 0, r.stderr
        assert "held 120 rpm, then stopped" in r.stdout
        progress = r.stderr.splitlines()  # a line a second off a terminal
        assert len(progress) >= 3 and all(" s  setpoint  120.0 rpm  speed" in x for x in progress)
        speed = float(progress[-1].split("speed")[1].split("rpm")[0])
        assert abs(speed - 120) < 3, progress[-1]  # held by the board's own loop
        st = host("status", port)
    assert st.returncode == 0, st.stderr
    assert "mode      idle" in st.stdout
    assert "defaults (nothing saved yet)" in st.stdout and "faults    none" in st.stdout
    assert "hall      last state" in st.stdout and "forward" in st.stdout
    assert "setpoint <= 450 rpm" in st.stdout


def test_a_setpoint_above_the_boards_limit_is_refused_in_rpm():
    with sim() as port:
        r = host("setpoint", port, "1000", "--seconds", "1")
        one_line_error(r, "setpoint 1000 rpm is above the board's limit of 450 rpm")
        r = host("setpoint", "--seconds", "1", port, "--", "-5")
        one_line_error(r, "forward only")


def test_unplugged_halls_name_the_fault_stop_works_and_clear_faults_clears_it():
    """docs/wiring.md's checklist step 6: the hall connector unplugged while driving."""
    with sim("--hall-dropout", "1") as port:
        r = host("setpoint", port, "60", "--seconds", "10", timeout=60)
        last_line_error(r, "cut the duty", "hall (hall sensor fault", "host clear-faults " + port)
        st = host("status", port)
        assert "hall (hall sensor fault" in st.stdout and "mode      idle" in st.stdout
        again = host("setpoint", port, "60", "--seconds", "1")
        one_line_error(again, "will not drive", "hall", "clear-faults")
        stop = host("stop", port)
        assert stop.returncode == 0, stop.stderr  # a stop is never refused
        assert "stopped: idle, duty 0" in stop.stdout
        cleared = host("clear-faults", port)
        assert cleared.returncode == 0, cleared.stderr
        assert "cleared: hall" in cleared.stdout
        assert "faults    none" in host("status", port).stdout


def test_stop_ramps_a_speed_a_crashed_host_left_held():
    with sim() as port:
        holder = subprocess.Popen([sys.executable, "-m", "host", "setpoint", port, "150"],
                                  cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        time.sleep(4.0)
        holder.kill()  # the laptop's host process dies: no stop was sent
        holder.communicate()
        t0 = time.monotonic()
        r = host("stop", port, "--ramp-rpm-per-s", "300", timeout=30)
        took = time.monotonic() - t0
    assert r.returncode == 0, r.stderr
    assert "ramping: setpoint" in r.stderr  # it ramped from the held setpoint ...
    assert "stopped: idle, duty 0" in r.stdout  # ... to rest
    assert took > 0.3


def test_clear_faults_refuses_while_the_cause_persists():
    with sim("--brake-at", "0.1") as port:
        time.sleep(0.5)
        r = host("clear-faults", port)
        one_line_error(r, "still has brake", "release the brake lever")


def _comports(*infos):
    return [SimpleNamespace(device=d, vid=v, pid=p, product=prod, description="")
            for d, v, p, prod in infos]


def test_ports_lists_and_marks_the_likely_boards(monkeypatch):
    found = _comports(("/dev/ttyS0", None, None, None),
                      ("/dev/ttyACM0", 0x2E8A, 0x0005, "Board in FS mode"),
                      ("/dev/ttyUSB0", 0x10C4, 0xEA60, "CP2102 USB to UART"))
    monkeypatch.setattr(ports.list_ports, "comports", lambda: found)
    r = run("ports")
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].startswith("* /dev/ttyACM0") and "2E8A:0005" in lines[0]
    assert "Raspberry Pi" in lines[0] and "CP210x" in lines[1] and lines[2].startswith("  ")
    r = run("status", "auto")  # two likely boards: auto refuses to guess
    one_line_error(r, "port auto: 2 likely boards", "name one")


def test_port_auto_takes_the_one_board_or_says_none_is_there(monkeypatch):
    monkeypatch.setattr(ports.list_ports, "comports", lambda: _comports(
        ("/dev/ttyS0", None, None, None), ("/dev/ttyACM3", 0x2E8A, 0x0005, "Pico")))
    assert ports.resolve("auto") == "/dev/ttyACM3"
    assert ports.resolve("/dev/ttyUSB7") == "/dev/ttyUSB7"
    monkeypatch.setattr(ports.list_ports, "comports", lambda: _comports(
        ("/dev/ttyS0", None, None, None)))
    one_line_error(run("status", "auto"), "no likely board is attached", "/dev/ttyS0",
                   "host ports")
    one_line_error(run("status", "/dev/ttyACM9"), "does not exist", "/dev/ttyS0", "host ports")


@pytest.mark.parametrize("mask, basic, words", [
    (0x08, True, ["other"]),  # a basic frame's folded bit 3 is not an overrun
    (0x08, False, ["overrun"]),
    (0x82, False, ["hall", "store"]),
    (0x05, True, ["estop", "brake"]),
])
def test_one_fault_table_names_basic_and_extended_masks(mask, basic, words):
    assert faults.names(mask, basic) == words


def test_monitor_line_fits_80_columns_with_the_hall_state():
    row = (0, 449.94, -449.9, 0.95, 0xFF, None)
    text = format_line(row, False, "011 forward", 12345, 678, 200.0)
    assert len(text) < 80 and "hall 011 forward" in text


def test_backup_then_restore_puts_the_gains_back_and_refuses_another_rate(tmp_path):
    backup = tmp_path / "board.json"
    with sim() as port:
        r = host("backup", port, "-o", str(backup))
        assert r.returncode == 0, r.stderr
        doc = json.loads(backup.read_text())
        assert doc["format"] == "ebike-tune board backup" and doc["rate_hz"] == 200
        assert doc["config"]["setpoint_max_rpm"] == 450 and doc["gains_from"].startswith("defaults")
        original = doc["gains"]
        other = dict(doc, gains={"kp_q23": 30_000, "ki_q23": 20_000, "kd_q23": 0})
        (tmp_path / "other.json").write_text(json.dumps(other))
        r = host("restore", port, str(tmp_path / "other.json"), "--save")
        assert r.returncode == 0, r.stderr
        assert "restored kp_q23 30000 ki_q23 20000 kd_q23 0" in r.stdout and "saved" in r.stdout
        status = host("status", port, "--json")
        assert json.loads(status.stdout)["gains"]["kp_q23"] == 30_000
        assert json.loads(status.stdout)["gains_from"] == "saved gains"
        (tmp_path / "status.json").write_text(status.stdout)
        r = host("restore", port, str(backup))  # back to the first backup's gains
        assert r.returncode == 0, r.stderr
        assert json.loads(host("status", port, "--json").stdout)["gains"]["kp_q23"] == (
            original["kp_q23"])
        r = host("restore", port, str(tmp_path / "status.json"))  # status --json restores too
        assert r.returncode == 0, r.stderr
        assert json.loads(host("status", port, "--json").stdout)["gains"]["kp_q23"] == 30_000
        fast = dict(doc, rate_hz=500)
        (tmp_path / "fast.json").write_text(json.dumps(fast))
        one_line_error(host("restore", port, str(tmp_path / "fast.json")),
                       "for 500 Hz, the board runs 200 Hz", "--force")
        bad = dict(doc, gains={"kp_q23": -1, "ki_q23": 0, "kd_q23": 0})
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        one_line_error(host("restore", port, str(tmp_path / "bad.json")), "gains.kp_q23 -1")


def _on_a_terminal(*args: str, timeout: float = 60) -> tuple[int, str]:
    """`host ARGS` with stderr on a pty, as a user's terminal: (exit status, what it showed)."""
    import pty

    master, slave = pty.openpty()
    proc = subprocess.Popen([sys.executable, "-m", "host", *args], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=slave)
    os.close(slave)
    out = b""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            chunk = os.read(master, 4096)
        except OSError:  # the child closed its end
            break
        if not chunk:
            break
        out += chunk
    os.close(master)
    return proc.wait(timeout=10), out.decode(errors="replace")


def test_a_wait_says_what_it_waits_for_and_a_timeout_says_how_to_wait_longer(tmp_path):
    from tests.peer import Peer

    with Peer(rate_hz=200, coast=True) as peer:  # the speed stays where it is: at rest
        code, shown = _on_a_terminal("step", peer.path, "--from-rpm", "100", "--rpm", "110",
                                     "--settle-timeout-s", "3.5", "-o", str(tmp_path / "s.csv"))
    assert code == 1
    assert "waiting    2 s (at most 3.5 s) for a steady 100 rpm: " in shown
    last = shown.strip().splitlines()[-1]
    assert last.startswith("host: ") and "--settle-timeout-s waits longer" in last


def test_a_recording_shows_its_total_and_the_time_left(tmp_path):
    from tests.peer import Peer

    with Peer(rate_hz=200) as peer:
        code, shown = _on_a_terminal("capture", peer.path, "--seconds", "2", "-o",
                                     str(tmp_path / "c.csv"))
    assert code == 0, shown
    assert "recording" in shown and "of 2.0 s (" in shown and " s left)" in shown


def test_ctrl_c_in_a_timed_run_exits_130_and_marks_the_log(tmp_path):
    from host.files.runlog import read_run
    from tests.peer import Peer

    out = tmp_path / "run.csv"
    with Peer(rate_hz=200) as peer:
        proc = subprocess.Popen([sys.executable, "-m", "host", "capture", peer.path,
                                 "--seconds", "20", "-o", str(out)], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30  # its start-up: seconds on a loaded machine
        while time.monotonic() < deadline and peer.stream_mode == 0:
            time.sleep(0.02)
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err  # it used to exit 0: click returned the status unseen
    run = read_run(out)
    assert run.meta["stop_reason"] == "interrupted (Ctrl-C)" and len(run) > 100


def test_an_output_that_is_a_device_is_refused_not_replaced(tmp_path):
    """As root, renaming a finished log over /dev/null replaced the device with a plain file
    (this suite did it once); a special file is never written over."""
    from tests.peer import Peer

    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    with Peer(rate_hz=200) as peer:
        for target in (fifo, tmp_path):
            one_line_error(run("capture", peer.path, "--seconds", "0.3", "-o", str(target)),
                           "not a regular file")
    assert fifo.is_fifo()


def test_a_step_beyond_the_boards_limit_is_refused_in_rpm(tmp_path):
    from tests.peer import Peer

    with Peer(rate_hz=200) as peer:
        r = run("step", peer.path, "--rpm", "1000", "-o", str(tmp_path / "s.csv"))
    one_line_error(r, "setpoint 1000 rpm is above the board's limit of 450 rpm")
    assert not (tmp_path / "s.csv").exists()


def test_files_written_take_the_users_umask(tmp_path):
    from host.files.atomic import atomic_write_text

    old = os.umask(0o022)
    try:
        atomic_write_text(tmp_path / "a.json", "{}")
        os.umask(0o002)
        atomic_write_text(tmp_path / "b.json", "{}")
    finally:
        os.umask(old)
    assert (tmp_path / "a.json").stat().st_mode & 0o777 == 0o644  # mkstemp alone made 0600
    assert (tmp_path / "b.json").stat().st_mode & 0o777 == 0o664


def test_a_step_that_latches_a_fault_names_it(tmp_path):
    with sim("--hall-dropout", "1") as port:  # no hall edges: the stall check latches `hall`
        r = host("step", port, "--rpm", "60", "--seconds", "3", "-o", str(tmp_path / "s.csv"),
                 timeout=60)
    last_line_error(r, "latched a fault during the step", "hall (hall sensor fault",
                    "clear-faults")
