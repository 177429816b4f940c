"""The lockstep engine (hil_sim.emulator) with the real unix MicroPython and the test App of
tests/sil_fixture: determinism, the pty, faults, power cuts, hangs, and ``host sim``."""

from __future__ import annotations

import math
import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial
from sil_safety import conn_id
from silhelp import FIXTURE, flash_test_app, records

from firmware import protocol_host as protocol
from firmware.fixedpoint import RPM_ONE
from hil_sim.board_folder import FolderLock
from hil_sim.emulator import Emulator
from host.files.runlog import read_run

REPO = Path(__file__).resolve().parents[2]


def duty_cmd(duty_u16: int) -> bytes:
    return b"d" + struct.pack("<H", duty_u16)


def make_sim(tmp_path, **kw) -> Emulator:
    """An Emulator running the test App (flashed into a fresh folder under tmp_path)."""
    board = flash_test_app(tmp_path / f"board{len(list(tmp_path.iterdir()))}")
    return Emulator(board_dir=board, main_py=FIXTURE / "main.py", **kw)


def scripted_run(tmp_path, seed: int) -> tuple[bytes, list]:
    sim = make_sim(tmp_path, plant="bench", seed=seed, record=True).open()
    try:
        sim.host_send(duty_cmd(30000) + b"g")
        sim.run_for(1.0)
        sim.host_send(duty_cmd(12000))
        sim.run_for(0.5)
        return bytes(sim.tx_log), sim.trace
    finally:
        sim.close()


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path):
    log_a, trace_a = scripted_run(tmp_path, seed=3)
    log_b, trace_b = scripted_run(tmp_path, seed=3)
    log_c, _ = scripted_run(tmp_path, seed=4)
    assert log_a == log_b and trace_a == trace_b
    assert len(records(log_a)) == 300  # one status record per period, from the first
    assert log_c != log_a  # the seed draws the rotor's start angle: other edge times


def test_duty_acts_one_period_after_the_control_step(tmp_path):
    sim = make_sim(tmp_path, record=True).open()
    try:
        sim.host_send(duty_cmd(20000))
        sim.run_for(0.02)
    finally:
        sim.close()
    # trace: (t_s, true rpm, duty held from t_s on).  The T at 5 ms carries the command, whose
    # service runs after that period's control step: the step at 10 ms applies it ...
    assert [(round(t, 3), d) for t, _, d in sim.trace[:3]] == [(0.005, 0), (0.01, 20000),
                                                               (0.015, 20000)]
    # ... so the motor has had 5 ms of it at 15 ms, and none at 10 ms
    assert sim.trace[1][1] == 0.0 < sim.trace[2][1]


def test_pty_passthrough_with_pyserial(tmp_path):
    with make_sim(tmp_path, speed=1.0) as sim, \
            serial.Serial(sim.port, 115200, timeout=2) as port:
        port.write(b"HELLO")
        assert port.read_until(b"HELLO") in (b"HELLO", b"B\xffHELLO")  # boot message, if early
        port.write(duty_cmd(40000))
        sim.wait_until(sim.t_s + 0.5)
        assert sim.true_rpm > 50


def test_bytes_for_an_absent_host_are_dropped_and_unread_ones_flushed(tmp_path):
    with make_sim(tmp_path, speed=2.0) as sim:
        sim.wait_until(0.05)  # the boot message went out with nobody listening
        with serial.Serial(sim.port, 115200, timeout=0.5) as port:
            port.write(b"a")
            assert port.read(1) == b"a"
            sim.host_send(b"STALE")  # echoed, never read: flushed once the port closes
            sim.wait_until(sim.t_s + 0.05)
        sim.wait_until(sim.t_s + 0.05)
        with serial.Serial(sim.port, 115200, timeout=0.3) as port:
            port.write(b"z")
            assert port.read(10) == b"z"
        assert sim.stats()["pty_dropped"] >= 2


def test_line_rate_limits_throughput(tmp_path):
    sim = make_sim(tmp_path, baud=9600).open()  # 960 bytes/s
    try:
        sim.host_send(b"g")  # 11 bytes a period: 2200 bytes/s
        sim.run_for(1.0)
        delivered = sim.tx_line.delivered
    finally:
        sim.close()
    assert 900 <= delivered <= 965
    assert 900 < sim.tx_line.backlog <= 960 and sim.tx_line.overflow > 0  # 1 s of line kept


def test_serial_faults_corrupt_drop_and_cut(tmp_path):
    sim = make_sim(tmp_path, seed=5).open()
    try:
        sim.run_for(0.01)
        sim.serial_faults(corrupt_rate=1.0, direction="to_host")
        sim.host_send(b"ABCD")
        sim.run_for(0.01)
        corrupted = bytes(sim.tx_log[-4:])
        sim.serial_faults(corrupt_rate=0.0, direction="to_host")
        sim.serial_faults(drop_rate=1.0, direction="to_board")
        sim.host_send(b"EFGH")
        sim.run_for(0.01)
        n_after_drop = len(sim.tx_log)
        sim.serial_faults(drop_rate=0.0, direction="to_board")
        sim.link_cut(True)
        sim.host_send(b"IJKL")
        sim.run_for(0.01)
        n_after_cut = len(sim.tx_log)
        sim.link_cut(False)
        sim.host_send(b"MN")
        sim.run_for(0.01)
    finally:
        sim.close()
    assert len(corrupted) == 4
    assert all(bin(a ^ b).count("1") == 1 for a, b in zip(corrupted, b"ABCD", strict=True))
    assert n_after_drop == n_after_cut == 6  # boot message + the corrupted echo only
    assert sim.tx_log.endswith(b"MN")
    assert sim.rx_line.dropped == 4 and sim.rx_line.cut_lost == 4


def test_brake_and_hall_faults(tmp_path):
    sim = make_sim(tmp_path, seed=2).open()
    try:
        sim.host_send(duty_cmd(40000) + b"g")
        sim.run_for(1.0)
        edges_before = records(bytes(sim.tx_log))[-1][1]
        sim.hall_dropout(0.5)
        sim.tx_log.clear()
        sim.run_for(1.0)
        recs = records(bytes(sim.tx_log))
        edges_dropout = recs[-1][1] - recs[0][1]
        sim.set_brake(True, at_s=2.5)
        sim.run_for(1.0)
        last = records(bytes(sim.tx_log))[-1]
    finally:
        sim.close()
    assert 0.35 < edges_dropout / edges_before < 0.65  # about half the edges at the same speed
    assert last[3:] == (40000, 1)  # the App still asks 40000, sees the brake ...
    assert sim.trace is None and sim.duty_u16 == 0  # ... and sets duty 0


def test_power_cut_reboots_from_the_folder_and_keeps_files(tmp_path):
    sim = make_sim(tmp_path).open()
    try:
        sim.host_send(b"s\x11" + duty_cmd(30000))
        sim.power_cut(at_s=0.5, off_s=0.2)
        sim.run_for(0.5)
        assert sim.duty_u16 == 30000 and sim.powered
        sim.run_for(0.1)
        assert not sim.powered and sim.duty_u16 == 0
        sim.run_for(0.2)
    finally:
        sim.close()
    kinds = [(round(t, 3), kind) for t, kind, _ in sim.events]
    assert kinds == [(0.0, "boot"), (0.5, "power_off"), (0.7, "boot")]
    assert sim.tx_log.count(b"B\xff") == 1 and sim.tx_log.endswith(b"B\x11")


def test_hung_control_loop_is_detected_and_the_watchdog_resets(tmp_path):
    sim = make_sim(tmp_path, hang_after_s=0.05, watchdog_s=0.2).open()
    try:
        sim.run_for(0.1)
        sim.host_send(b"h")  # liveness stops; service still answers
        sim.run_for(0.5)
    finally:
        sim.close()
    assert len(sim.hangs) == 1 and 0.14 <= sim.hangs[0] <= 0.16
    kinds = [kind for _, kind, _ in sim.events]
    assert kinds == ["boot", "hang", "watchdog", "boot"]


def test_host_step_on_a_port_opened_before_the_first_period(tmp_path, monkeypatch):
    """The host has the pty before the emulator's first period (in-process `host` right after
    `start()` on a busy machine): the firmware's one boot frame reaches it, and host step's
    settle and capture must take it for the start-up it is, not "the board reset"."""
    from hosttools import run

    from host.board import link as linkmod

    sim = Emulator(seed=3, speed=4.0).open()
    opened = linkmod.open_port

    def open_then_start(*args, **kw):
        ser = opened(*args, **kw)
        sim.start()  # the first period comes after the host opened the port
        return ser

    monkeypatch.setattr(linkmod, "open_port", open_then_start)
    try:
        r = run("step", sim.port, "--rpm", "200", "--seconds", "0.5", "--settle-s", "0.1",
                "-o", str(tmp_path / "step.csv"))
    finally:
        sim.close()
    assert r.returncode == 0, r.stderr
    assert [kind for _, kind, _ in sim.events] == ["boot"]


def test_two_threads_closing_at_once_both_return_and_free_the_folder(tmp_path):
    """`tests/sil_safety.capture_with_loss` pulls the emulator away from a timer thread while
    its `finally` closes it too: the two closes must not both close one pty, process or lock
    (a Bad file descriptor, or a pipe closed under the other's wait)."""
    import threading

    for _ in range(3):
        sim = make_sim(tmp_path).start()
        sim.wait_until(0.02)
        both = threading.Barrier(2)
        errors = []

        def close(sim=sim, both=both, errors=errors) -> None:
            both.wait()
            try:
                sim.close()
            except BaseException as exc:  # whatever a close lets escape is the bug
                errors.append(repr(exc))

        closers = [threading.Thread(target=close) for _ in range(2)]
        for t in closers:
            t.start()
        for t in closers:
            t.join()
        assert errors == [] and sim.pty.master == -1 and not sim.fw.alive
        lock = FolderLock(sim.board_dir)
        lock.acquire()  # the board folder is free for the next emulator
        lock.release()


def test_a_crash_leaves_the_board_dead_with_duty_zero(tmp_path):
    sim = make_sim(tmp_path).open()
    try:
        sim.host_send(duty_cmd(30000))
        sim.run_for(0.1)
        sim.host_send(b"x")
        sim.run_for(0.1)
    finally:
        sim.close()
    assert sim.duty_u16 == 0 and not sim.fw.alive
    crash = [detail for _, kind, detail in sim.events if kind == "crash"]
    assert len(crash) == 1 and "testapp: crash on request" in crash[0]


def test_real_plant_speed_follows_duty(tmp_path):
    sim = make_sim(tmp_path, plant="road", seed=1).open()
    try:
        sim.host_send(duty_cmd(65535))
        sim.run_for(2.0)
        rpm_2s = sim.true_rpm
    finally:
        sim.close()
    assert 20 < rpm_2s < 400  # the road's rider mass: accelerating, not there yet


# -- host sim ------------------------------------------------------------------------------


def make_firmware(tmp_path) -> Path:
    """A firmware folder whose main.py runs the test App: what `host sim --firmware` flashes."""
    fw = tmp_path / "fw"
    shutil.copytree(REPO / "firmware", fw, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(FIXTURE / "testapp.py", fw)
    main = (FIXTURE / "main.py").read_text().replace("from testapp", "from firmware.testapp")
    (fw / "main.py").write_text(main)
    return fw


def test_host_sim_names_its_port_once_the_firmware_runs(tmp_path):
    """A board answers once it has booted; `host sim` prints its port only then, so a command
    typed at once is answered however long the interpreter takes to start (here a firmware
    that sleeps 3 s first; a loaded machine's start-up made `host serve`'s hello fail)."""
    from hosttools import sim

    fw = make_firmware(tmp_path)
    (fw / "main.py").write_text("import time\ntime.sleep(3)\n" + (fw / "main.py").read_text())
    with sim("--fresh", "--firmware", str(fw)) as port:
        with serial.Serial(port, 115200, timeout=0.5) as line:
            line.write(b"Q")  # the test App echoes it at once
            echoed = line.read_until(b"Q")
    assert echoed.endswith(b"Q"), echoed


def test_host_sim_prints_the_port_first_and_stops_on_sigint(tmp_path):
    cmd = [sys.executable, "-m", "host", "sim", "--fresh", "--firmware",
           str(make_firmware(tmp_path))]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        port_path = proc.stdout.readline().strip()
        assert port_path.startswith("/dev/pts/"), proc.stderr.read()
        with serial.Serial(port_path, 115200, timeout=2) as port:
            port.write(b"ABC1")
            # the boot message, only if the port opened before the firmware's first period
            assert port.read_until(b"ABC1") in (b"ABC1", b"B\xffABC1")
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)  # a guard: a loaded machine takes seconds
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert out == ""  # the port was the only line on stdout
    summary = err.strip().splitlines()[-1]
    assert summary.startswith("sim: ") and "simulated s" in summary and "1 boots" in summary


def test_host_sim_default_folder_keeps_saved_files(tmp_path):
    env = dict(os.environ, XDG_CACHE_HOME=str(tmp_path / "cache"))
    fw = str(make_firmware(tmp_path))
    cmd = [sys.executable, "-m", "host", "sim", "--firmware", fw, "--duration", "0.3"]
    first = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=20)
    assert first.returncode == 0, first.stderr
    folder = tmp_path / "cache" / "ebike-tune" / "sil-board"
    assert (folder / "main.py").is_file() and (folder / "firmware" / "testapp.py").is_file()
    (folder / "saved.bin").write_bytes(b"\x05")  # as if the firmware had saved it
    (folder / "firmware" / "stale.py").write_text("")  # flashing replaces firmware/ whole
    again = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=20)
    assert again.returncode == 0, again.stderr
    assert (folder / "saved.bin").read_bytes() == b"\x05"
    assert not (folder / "firmware" / "stale.py").exists()


@pytest.mark.parametrize("args, message", [
    (["--realtime", "--speed", "2"], "--realtime runs at 1x"),
    (["--fresh", "--board-dir", "x"], "exclude each other"),
])
def test_host_sim_rejects_contradictions(args, message):
    done = subprocess.run([sys.executable, "-m", "host", "sim", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=20)
    assert done.returncode == 1 and message in done.stderr


# -- the real firmware (firmware/main.py and firmware/app.py) ----------------------------------


def telemetry(tx: bytes) -> list[tuple]:
    """(t_us16, setpoint_rpm_q4, rpm_q4, duty_faults) of every basic telemetry frame in tx."""
    frames: list[tuple] = []
    decoder = protocol.Decoder(lambda ftype, seq, payload: frames.append((ftype, bytes(payload))),
                               lambda error, ftype, seq: frames.append(("bad", error)))
    decoder.feed(tx)
    assert not [f for f in frames if f[0] == "bad"]
    fmt = protocol.MESSAGE[protocol.T_TELEM][0]
    return [protocol.unpack(fmt, payload) for ftype, payload in frames
            if ftype == protocol.T_TELEM]


def match_trace(frames, trace):
    """(t_s, measured rpm, true rpm, trace index) per frame, matched on the 16-bit stamp."""
    out, j = [], 0
    for t16, _, rpm_q4, _ in frames:
        while round(trace[j][0] * 1e6) & 0xFFFF != t16:
            j += 1
        out.append((trace[j][0], rpm_q4 / RPM_ONE, trace[j][1], j))
        j += 1
    return out


def test_closed_loop_step_with_default_gains_reaches_and_holds(tmp_path):
    sim = Emulator(plant="bench", seed=1, board_dir=tmp_path / "board", record=True).open()
    try:
        sim.host_send(protocol.pack_command(protocol.T_STREAM, 1, (protocol.STREAM_BASIC, 1)))
        sim.host_send(protocol.pack_command(protocol.T_SET_SETPOINT, 2,
                                            (200 * RPM_ONE, conn_id(sim))))
        for seq in range(3, 35):  # 16 s, a ping each 0.5 s: the host is there
            sim.run_for(0.5)
            sim.host_send(protocol.pack_command(protocol.T_PING, seq, ()))
    finally:
        sim.close()
    rows = match_trace(telemetry(bytes(sim.tx_log)), sim.trace)
    assert len(rows) >= 3195 and [k for _, k, _ in sim.events] == ["boot"]
    # the untuned defaults are slow on purpose (stable on every plant): held from 13 s on
    held = [(meas, true) for t_s, meas, true, _ in rows if t_s > 13.0]
    assert all(197 <= meas <= 203 and 197 <= true <= 203 for meas, true in held)
    assert max(true for _, _, true, _ in rows) < 210  # no overshoot worth the name


def test_measured_rpm_matches_true_speed_within_hall_quantization(tmp_path):
    """The estimator averages the last 6 edge intervals (one electrical cycle, 1/23 rev) and
    knows nothing after the last edge: it may differ from the true speed by what the speed
    changed over that window and one more edge interval, plus the 1/16 rpm of rpm_q4."""
    sim = Emulator(plant="bench", seed=2, board_dir=tmp_path / "board", record=True).open()
    try:
        sim.host_send(protocol.pack_command(protocol.T_STREAM, 1, (protocol.STREAM_BASIC, 1)))
        sim.host_send(protocol.pack_command(protocol.T_SET_SETPOINT, 2,
                                            (150 * RPM_ONE, conn_id(sim))))
        sim.run_for(3.0)
    finally:
        sim.close()
    trace, period_s = sim.trace, sim.period_us * 1e-6
    checked = 0
    for _, meas, true, j in match_trace(telemetry(bytes(sim.tx_log)), trace):
        if true < 30 or trace[j][0] < 0.2:  # the first edges from standstill: not yet a speed
            continue
        window_s = 60 / (true * 23) * 7 / 6  # 6 edge intervals and one more
        back = j - math.ceil(window_s / period_s) - 1
        bound = abs(true - trace[back][1]) + 1 / RPM_ONE + 0.05
        assert abs(meas - true) <= bound, (trace[j][0], meas, true, bound)
        checked += 1
    assert checked > 500


def test_host_capture_against_host_sim(tmp_path):
    """The unmodified host on the emulator's pty: capture 1.5 s at 1x and read the CSV back."""
    sim_cmd = [sys.executable, "-m", "host", "sim", "--fresh", "--seed", "3"]
    sim = subprocess.Popen(sim_cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        port_path = sim.stdout.readline().strip()
        run_csv = tmp_path / "run.csv"
        capture = subprocess.run([sys.executable, "-m", "host", "capture", port_path,
                                  "--seconds", "1.5", "-o", str(run_csv), "--json"],
                                 cwd=REPO, capture_output=True, text=True, timeout=30)
        sim.send_signal(signal.SIGINT)
        _, sim_err = sim.communicate(timeout=30)  # a guard: a loaded machine takes seconds
    finally:
        if sim.poll() is None:
            sim.kill()
            sim.wait()
    assert capture.returncode == 0, capture.stderr
    assert sim.returncode == 0, sim_err
    run = read_run(run_csv)
    assert 270 <= len(run.t_s) <= 310  # 200 frames per simulated second, at 1x
    assert run.meta["rate_hz"] == "200" and run.meta["lost"] == "0"


def test_host_sim_fault_options_reach_the_emulator(tmp_path):
    cmd = [sys.executable, "-m", "host", "sim", "--fresh", "--speed", "4", "--duration", "1",
           "--power-cut-at", "0.3", "--power-off", "0.2", "--hall-glitch", "50",
           "--serial-drop", "0.1", "--brake-at", "0.1", "--firmware",
           str(make_firmware(tmp_path))]
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=30)
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith("/dev/pts/") and done.stdout.count("\n") == 1
    events = [line.split()[3] for line in done.stderr.splitlines() if " s  " in line]
    assert events == ["boot:", "power_off:", "boot:"]
    assert "2 boots" in done.stderr.splitlines()[-1]


def test_the_log_of_bytes_sent_to_the_host_stays_bounded():
    """``host sim`` kept every byte it sent the host: ~10 MB an hour of telemetry."""
    from hil_sim.tail import ByteTail

    tail, chunk, sent = ByteTail(64 * 1024), bytes(range(256)) * 4, bytearray()
    offset, followed = 0, bytearray()
    for i in range(10 * 1024):  # 10 MiB in 1 KiB periods
        data = chunk[i % 256:] + chunk[:i % 256]
        tail.append(data)
        sent += data
        if i % 16 == 0:  # a reader in step with it sees every byte
            more, offset = tail.since(offset)
            followed += more
    followed += tail.since(offset)[0]
    assert len(tail) == 64 * 1024 and tail.total == len(sent) == 10 << 20
    assert bytes(tail) == sent[-64 * 1024:] and followed == sent
    with pytest.raises(ValueError, match="dropped"):  # one that fell behind is told so
        tail.since(0)


def test_the_emulators_tx_log_keeps_the_latest_bytes_only(tmp_path):
    logs = []
    for limit in (200, 1 << 20):
        sim = make_sim(tmp_path, seed=3, tx_log_bytes=limit).open()
        try:
            sim.host_send(duty_cmd(30000) + b"g")
            sim.run_for(1.0)
            logs.append((bytes(sim.tx_log), sim.tx_log.total))
        finally:
            sim.close()
    (short, total_short), (full, total_full) = logs
    assert total_short == total_full == len(full) > 1000  # the same run: same bytes sent
    assert len(short) == 200 and short == full[-200:]
