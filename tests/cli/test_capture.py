"""``host capture``, ``status`` and ``monitor`` end-to-end: a real process on a real pty.

The other end is tests/peer.py, a fake board speaking the protocol.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import serial

from host.board.telemetry import Discontinuity, Tracker
from host.files.runlog import read_run
from tests.peer import Peer

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def host(*args: str, timeout: float = 15) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "host", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout)


def _capture(peer: Peer, tmp_path, *extra: str) -> tuple[subprocess.CompletedProcess, str]:
    out = str(tmp_path / "run.csv")
    return host("capture", peer.path, "-o", out, "--json", *extra), out


def test_capture_records_every_frame(tmp_path):
    with Peer(rate_hz=800) as peer:
        r, out = _capture(peer, tmp_path, "--seconds", "1")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    run = read_run(out)
    assert summary["lost"] == 0 and summary["damaged"] == 0
    assert 700 <= len(run) == summary["frames"]
    assert run.meta["rate_hz"] == "800" and run.meta["firmware_version"] == "0.1.0"
    assert run.meta["stop_reason"] == "completed"
    period = (run.t_s[1:] - run.t_s[:-1])
    assert abs(period.mean() - 1 / 800) < 1e-6 and period.max() < 1.5 / 800
    assert 0 < run.duty.max() <= 1 and abs(run.setpoint_rpm[0] - 100) < 1e-9


def test_lost_and_damaged_frames_are_counted_and_marked(tmp_path):
    with Peer(rate_hz=800, drop_every=50, corrupt_every=70) as peer:
        r, out = _capture(peer, tmp_path, "--seconds", "0.8")
        sent = peer.frames_tx
    assert r.returncode == 1 and "frames lost" in r.stderr
    summary = json.loads(r.stdout)
    run = read_run(out)
    assert summary["damaged"] >= 5 and summary["lost"] >= 15
    assert run.lost_frames == summary["lost"]
    assert summary["frames"] + summary["lost"] <= sent  # the tail may still be in flight
    # every gap is where the peer dropped or corrupted a frame
    gap_seqs = (run.seq[run.lost_before > 0] - 1) % 256
    assert len(gap_seqs) == (run.lost_before > 0).sum() and run.lost_before.max() == 1


def test_extended_telemetry_and_decimation(tmp_path):
    with Peer(rate_hz=400) as peer:
        r, out = _capture(peer, tmp_path, "--seconds", "0.6", "--extended", "--decimation", "4")
    assert r.returncode == 0, r.stderr
    run = read_run(out)
    assert abs((run.t_s[1] - run.t_s[0]) - 4 / 400) < 1e-9
    assert run.meta["telemetry"] == "extended"
    assert (abs(run.p_duty - run.duty / 2) < 2e-3).all() and (run.d_duty < 0).all()


@pytest.mark.parametrize("fault, reason, rows", [
    # frames 1..300 sent, then the pty closes (discarding what the host had not read yet)
    ({"vanish_after": 300}, "vanished", 300),
    ({"reset_after": 300}, "reset", 299),  # frame 300 is the boot frame
])
def test_disconnect_or_reset_keeps_the_file_and_fails(tmp_path, fault, reason, rows):
    with Peer(rate_hz=800, **fault) as peer:
        r, out = _capture(peer, tmp_path, "--seconds", "5")
    assert r.returncode == 1
    message = r.stderr.strip().splitlines()
    assert len(message) == 1 and message[0].startswith("host: ") and reason in message[0]
    assert "Traceback" not in r.stderr
    run = read_run(out)
    assert rows - 50 < len(run) <= rows and reason in run.meta["stop_reason"]
    assert run.lost_frames == 0 and ((run.seq[1:] - run.seq[:-1]) % 256 == 1).all()


def test_ctrl_c_keeps_a_complete_file(tmp_path):
    out = str(tmp_path / "run.csv")
    with Peer(rate_hz=800) as peer:
        proc = subprocess.Popen([sys.executable, "-m", "host", "capture", peer.path, "-o", out],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 30  # its start-up: seconds on a loaded machine
        while time.monotonic() < deadline and peer.stream_mode == 0:
            time.sleep(0.02)
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
        assert peer.stream_mode == 0  # the host turned the stream off on the way out
    assert proc.returncode == 0, err  # no --seconds: Ctrl-C is the normal end
    run = read_run(out)
    assert len(run) > 100 and run.meta["stop_reason"] == "interrupted (Ctrl-C)"


def test_nonexistent_port_is_one_line(tmp_path):
    r = host("capture", "/dev/does-not-exist-42", "-o", str(tmp_path / "x.csv"))
    assert r.returncode == 1
    assert r.stderr.startswith("host: port /dev/does-not-exist-42 does not exist (")
    assert r.stderr.endswith("`host ports` lists them)\n") and r.stderr.count("\n") == 1
    assert not (tmp_path / "x.csv").exists()


def test_busy_port_is_one_line(tmp_path):
    with Peer() as peer, serial.Serial(peer.path, exclusive=True):
        r = host("status", peer.path)
    assert r.returncode == 1 and r.stderr.startswith("host: port ") and "busy" in r.stderr
    assert len(r.stderr.splitlines()) == 1


def test_silent_device_is_one_line():
    master, slave = os.openpty()  # a tty nobody answers on
    try:
        r = host("status", os.ttyname(slave))
    finally:
        os.close(master)
        os.close(slave)
    assert r.returncode == 1 and "does not answer ping" in r.stderr
    assert len(r.stderr.splitlines()) == 1


def test_unknown_url_scheme():
    r = host("status", "nosuch://x")
    assert r.returncode == 1 and r.stderr.startswith("host: cannot open port nosuch://x")


def test_status_and_monitor(tmp_path):
    with Peer() as peer:
        r = host("status", peer.path, "--json")
        m = host("monitor", peer.path, "--seconds", "0.5")
    assert r.returncode == 0, r.stderr
    s = json.loads(r.stdout)
    assert s["firmware_version"] == "0.1.0" and s["gains"]["kp"] == 1.0
    assert s["faults"] == [] and s["counters"]["bad_crc"] == 0
    assert m.returncode == 0, m.stderr
    assert "rpm" in m.stderr and "lost 0" in m.stderr


def test_tracker_unwraps_16_bit_stamps_and_seq():
    tr = Tracker(1250.0)
    t_us, seq, rx = 60000, 250, 0.0
    assert tr.update(seq, t_us & 0xFFFF, rx) == (0.0, 0)
    for step in (1, 1, 3, 1, 300):  # the last loses 299 frames, more than one seq wrap
        t_us += 1250 * step + 7
        seq += step
        rx += 1250e-6 * step
        t_s, lost = tr.update(seq & 0xFF, t_us & 0xFFFF, rx)
        assert lost == step - 1
        assert abs(t_s - (t_us - 60000) / 1e6) < 1e-9
    with pytest.raises(Discontinuity):
        tr.update((seq + 1) & 0xFF, (t_us + 20000) & 0xFFFF, rx + 0.001)


def test_tracker_is_not_fooled_by_a_host_stall():
    tr = Tracker(1250.0)
    tr.update(1, 0, 0.0)
    t_s, lost = tr.update(2, 1250, 0.3)  # arrived late: the host was busy, nothing was lost
    assert lost == 0 and t_s == pytest.approx(0.00125)
