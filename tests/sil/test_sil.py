"""The sil board (firmware/boards/sil.py) in the real MicroPython unix port, driven over its
lockstep link by hil_sim.firmware_proc, with the minimal App of tests/sil_fixture."""

from __future__ import annotations

import struct
import subprocess

import pytest
from silhelp import PERIOD_US, flash_test_app, records

from hil_sim.firmware_proc import FirmwareError, FirmwareProcess, find_micropython


@pytest.fixture
def fw(tmp_path):
    proc = FirmwareProcess(flash_test_app(tmp_path / "board"), reply_timeout_s=5.0)
    proc.start()
    try:
        yield proc
    finally:
        proc.close()


def test_boot_message_liveness_and_duty(fw):
    duty, live1, tx = fw.exchange(PERIOD_US, 0, [], b"")
    assert tx == b"B\xff"  # booted, nothing saved yet
    assert duty == 0
    duty, live2, tx = fw.exchange(2 * PERIOD_US, 0, [], b"d" + struct.pack("<H", 40000))
    assert live2 == live1 + 1
    duty, _, _ = fw.exchange(3 * PERIOD_US, 0, [], b"")
    assert duty == 40000  # set in service, applied at the next control step
    duty, _, _ = fw.exchange(4 * PERIOD_US, 1, [], b"")
    assert duty == 0  # brake_pressed() reads the T's brake byte


def test_edges_and_time_reach_the_app(fw):
    fw.exchange(PERIOD_US, 0, [], b"g")  # stream status records from now on
    edges = [(PERIOD_US + 100 * k, (1, 3, 2, 6, 4, 5)[k % 6]) for k in range(1, 40)]
    _, _, tx = fw.exchange(2 * PERIOD_US, 0, edges, b"")
    now_us, n_edges, state, _, _ = records(tx)[0]
    assert (now_us, n_edges, state) == (2 * PERIOD_US, 39, edges[-1][1])
    # the board clock wraps at 2**30, as on the 32-bit ports
    _, _, tx = fw.exchange((1 << 30) + 7, 0, [((1 << 30) + 3, 1)], b"")
    assert records(tx)[0][:3] == (7, 40, 1)


def test_host_bytes_pass_both_ways_and_carry_over(fw):
    fw.exchange(PERIOD_US, 0, [], b"")
    message = bytes(range(0x80, 0x80 + 100))  # the App reads 64 per service call
    _, _, tx1 = fw.exchange(2 * PERIOD_US, 0, [], message)
    _, _, tx2 = fw.exchange(3 * PERIOD_US, 0, [], b"")
    assert (tx1, tx2) == (message[:64], message[64:])


def test_a_finer_lockstep_runs_the_control_step_once_per_app_period(fw):
    lives = [fw.exchange(1000 * k, 0, [], b"")[1] for k in range(1, 22)]
    assert lives[-1] - lives[0] == 4  # 20 ms of 1 ms steps: 4 periods of 5 ms


def test_quit_leaves_run_cleanly(fw):
    fw.exchange(PERIOD_US, 0, [], b"")
    assert fw.quit() == 0  # main.py's finally ran and the interpreter exited normally


def test_end_of_input_leaves_run_cleanly(tmp_path):
    board = flash_test_app(tmp_path / "board")
    one_t = struct.pack("<cIBBH", b"T", PERIOD_US, 0, 0, 0)
    done = subprocess.run([find_micropython(), "main.py"], cwd=board, input=one_t,
                          capture_output=True, timeout=10)
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout[:1] == b"D" and done.stdout.endswith(b"B\xff")


def test_power_cut_and_reboot_from_the_folder(fw):
    fw.exchange(PERIOD_US, 0, [], b"s\x2a")  # saves 0x2a in the board folder
    fw.kill()
    fw.start()
    _, live, tx = fw.exchange(PERIOD_US, 0, [], b"")
    assert tx == b"B\x2a" and live == 1 and fw.boots == 2


def test_a_crash_is_reported_with_its_traceback(fw):
    fw.exchange(PERIOD_US, 0, [], b"")
    with pytest.raises(FirmwareError, match="testapp: crash on request"):
        fw.exchange(2 * PERIOD_US, 0, [], b"x")


def test_a_hung_firmware_times_out(tmp_path):
    with FirmwareProcess(flash_test_app(tmp_path / "b")) as proc:
        proc.exchange(PERIOD_US, 0, [], b"")  # the boot compiles: under load, past 0.3 s
        proc.reply_timeout_s = 0.3
        with pytest.raises(FirmwareError, match="no D reply"):
            proc.exchange(2 * PERIOD_US, 0, [], b"l")  # loops forever in service


def test_host_sim_exits_nonzero_when_the_firmware_crashed(tmp_path):
    import pathlib
    import shutil
    import sys

    fw = tmp_path / "firmware"
    repo_firmware = pathlib.Path(__file__).resolve().parents[2] / "firmware"
    shutil.copytree(repo_firmware, fw, ignore=shutil.ignore_patterns("__pycache__"))
    (fw / "main.py").write_text('raise RuntimeError("boom at boot")\n')
    proc = subprocess.run([sys.executable, "-m", "host", "sim", "--fresh", "--firmware", str(fw),
                           "--duration", "0.5"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("host: the firmware crashed 1 time(s)") and "boom at boot" in last
    assert "Traceback (most recent call last):\n" not in proc.stderr  # folded into one line
