"""A gain table's trial whose host vanishes, on the emulated board (the real firmware on a pty):
`host trial` as a user types it, killed (SIGKILL: no goodbye to the board) just after its
trial frame or in the middle of the trial's step, over a single set or a table pushed before.
The board's supervisor reverts on the host's silence (reason "the host went silent"), before
the comm timeout ramps the wheel to rest, to exactly what ran before, whole.  The dead host's
own frames, recorded off the wire, then arrive again: the trial frame twice (its retry while
the trial runs), and its table and trial frames late (a USB buffer delivering them during the
comm timeout's ramp, and at rest): none starts a trial.  And a kept trial's keep, delivered
again during the next `host trial`, does not keep that one: a keep is for its own trial."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest
from hosttools import ROOT, gains, host, paper_model, table_file

from firmware import protocol_host as p
from firmware.config import Config
from host.board import link as linkmod
from host.board import table as tablemod
from host.files import gainsfile, modelfile

SPEED = 4.0
KP, KI, KD = 244409, 114790, 41133  # the paper demo's firefly set (test_paper_step)
RPMS = (150.0, 200.0, 250.0)
FROM_RPM, STEP_RPM = 200.0, 10.0
PREVIOUS_SET = (200_000, 100_000, 30_000)


def _table(path, scale: tuple[float, float, float]) -> tuple:
    return table_file(path, (KP, KI, KD), RPMS, scale)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    out = tmp_path_factory.mktemp("tabletrial")
    modelfile.write_model(out / "model.json", paper_model())
    gainsfile.write(out / "set.json", gains(*PREVIOUS_SET))
    gainsfile.write(out / "good.json", gains(KP, KI, KD))
    gainsfile.write(out / "wild.json", gains(10 * KP, 4 * KI, KD))  # the board reverts these
    return out, {"before": _table(out / "before.json", (0.8, 1.0, 1.15)),
                 "tried": _table(out / "tried.json", (0.9, 1.05, 1.1))}


class Wire:
    """The emulator with every byte the host sends recorded, stamped with the board's time."""

    def __init__(self):
        from hil_sim.emulator import Emulator

        self.sim = Emulator(plant="paper", seed=5, speed=SPEED, record=True)
        self.sent: list[tuple[float, bytes]] = []
        read = self.sim._host_bytes

        def recording() -> bytes:
            data = read()
            if data:
                self.sent.append((self.sim.t_s, data))
            return data

        self.sim._host_bytes = recording  # type: ignore[method-assign]

    def frames(self, since: int = 0) -> list[tuple[int, bytes]]:
        """The host's frames (type, the COBS chunk with its delimiter) from ``sent[since:]``."""
        out = []
        for chunk in b"".join(d for _, d in self.sent[since:]).split(b"\x00"):
            try:
                raw = p.cobs_decode(chunk)
            except ValueError:
                continue
            if len(raw) >= 4:
                out.append((raw[0] & 0x1F, chunk + b"\x00"))
        return out

    def replies(self, since: int) -> list[tuple[int, int, int]]:
        """The board's replies to table, trial and keep frames in its bytes from ``since``
        (tx_log's total) on: (ACK or NAK, the command, the NAK's error or 0)."""
        out: list[tuple[int, int, int]] = []

        def got(ftype, seq, payload):
            if ftype in (p.T_ACK, p.T_NAK) and payload[0] in (p.T_TABLE, p.T_TRIAL, p.T_KEEP):
                out.append((ftype, payload[0], payload[1] if ftype == p.T_NAK else 0))

        p.Decoder(got).feed(self.sim.tx_log.since(since)[0])
        return out


@pytest.fixture(scope="module")
def wire():
    w = Wire()
    with w.sim:
        yield w


def _kill_when(wire: Wire, proc: subprocess.Popen, seen, timeout_s: float = 120.0) -> None:
    """SIGKILL the host once ``seen(frames)`` holds for the frames it sent."""
    start = len(wire.sent)
    deadline = time.monotonic() + timeout_s
    while not seen(wire.frames(start)):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the trial never got there"
        time.sleep(0.005)
    proc.kill()
    proc.communicate()


def _sent_setpoint(frames, rpm: float) -> bool:
    want = round(rpm * 16)
    for ftype, chunk in frames:
        if ftype == p.T_SET_SETPOINT:
            raw = p.cobs_decode(chunk[:-1])
            if p.unpack_request(p.T_SET_SETPOINT, raw[2:-2])[0] == want:
                return True
    return False


WHEN = {"just after the trial frame": lambda fr: any(t == p.T_TRIAL for t, _ in fr),
        "mid-trial, in its step": lambda fr: _sent_setpoint(fr, FROM_RPM + STEP_RPM)}
# each kill time once, each state before once (the rig's tests/firmware/test_app_table.py
# covers the rest of the matrix in the control step itself)
CASES = [("set", "just after the trial frame"), ("table", "mid-trial, in its step")]


@pytest.mark.parametrize("before,when", CASES, ids=[f"{b}, {w}" for b, w in CASES])
def test_a_table_trial_whose_host_vanishes_reverts_to_what_ran_before_whole(wire, files, before,
                                                                           when):
    out, tables = files
    sim = wire.sim
    r = host("push", sim.port, str(out / ("set.json" if before == "set" else "before.json")))
    assert r.returncode == 0, r.stderr
    start = len(wire.sent)
    proc = subprocess.Popen([sys.executable, "-m", "host", "trial", sim.port,
                             str(out / "tried.json"), "--model", str(out / "model.json"),
                             "--from-rpm", f"{FROM_RPM:g}", "--step-rpm", f"{STEP_RPM:g}",
                             "-o", str(out / "trial.csv")],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _kill_when(wire, proc, WHEN[when])
    last_heard_s = wire.sent[-1][0]
    frames = wire.frames(start)
    trial_frame = next(c for t, c in frames if t == p.T_TRIAL)
    table_frames = b"".join(c for t, c in frames if t == p.T_TABLE)
    assert table_frames.count(b"\x00") == 3  # the tried table, point by point, held for it
    timeout_s = sim.comm_timeout_ms / 1000
    ramp_s = FROM_RPM / Config.comm_ramp_rpm_per_s
    # twice: the trial frame again at once (the dead host's retry, still on the wire)
    seen = sim.tx_log.total
    sim.host_send(trial_frame)
    sim.wait_until(sim.t_s + 0.2)
    twice = wire.replies(seen)
    assert [r[1] for r in twice] == [p.T_TRIAL], twice
    assert twice[0][0] == p.T_ACK or twice[0][2] == p.E_BUSY, twice  # answered again, or busy
    heard_s = sim.t_s  # that frame was heard: the silence counts from it
    # late: the host's table and trial frames, delivered while the comm timeout ramps down
    sim.wait_until(heard_s + timeout_s + ramp_s / 2, timeout_s=60)
    seen = sim.tx_log.total
    sim.host_send(table_frames + trial_frame)
    sim.wait_until(sim.t_s + 0.2)
    late = wire.replies(seen)
    rest_s = heard_s + timeout_s + ramp_s  # the ramp from the silence after the retry ends
    sim.wait_until(rest_s + 0.5, timeout_s=60)
    seen = sim.tx_log.total
    sim.host_send(table_frames + trial_frame)  # and at rest
    sim.wait_until(sim.t_s + 0.2)
    at_rest = wire.replies(seen)
    with linkmod.Link(sim.port) as lnk:
        st = linkmod.status(lnk)
        running = tablemod.read(lnk)
        ran = linkmod.gains(lnk)
    print(f"\n[table trial] {before}, host killed {when}: last frame heard at "
          f"{last_heard_s:.2f} s; late trial frame: {late[-1]}; at rest: {at_rest[-1]}")
    # the supervisor reverted on the silence itself (not at the stop that ends the ramp)
    assert (st["trial"], st["trial_reason"]) == (p.TRIAL_REVERTED, p.R_SILENCE), st
    assert st["mode"] == 0 and st["faults"] & p.FAULT_COMM_TIMEOUT
    for replies in (late, at_rest):  # the table frames are taken, the trial frame refused
        assert [r[:2] for r in replies] == [(p.T_ACK, p.T_TABLE)] * 3 + [(p.T_NAK, p.T_TRIAL)]
    if before == "set":
        assert running is None and ran == PREVIOUS_SET
    else:
        assert running is not None and running.points == tables["before"]
    idle = [d for t, _, d in sim.trace if t >= rest_s + 0.5]
    assert idle and max(idle) == 0



def _host_trial(port: str, out, name: str, *extra: str) -> list[str]:
    """`host trial` of gains file ``name`` from FROM_RPM, as a user types it."""
    return [sys.executable, "-m", "host", "trial", port, str(out / name), "--model",
            str(out / "model.json"), "--from-rpm", f"{FROM_RPM:g}", "--step-rpm",
            f"{STEP_RPM:g}", "-o", str(out / f"{name}.csv"), "--json", *extra]


def test_a_kept_trials_keep_delivered_again_does_not_keep_the_next_trial(wire, files):
    """`host trial` keeps good gains; its keep frame, recorded off the wire, arrives again
    (a late copy: a USB buffer, a second program) just after the next `host trial`, of
    unstable gains (--force), started its trial.  The board refuses it (the keep carries the
    connection id of the trial it is for, which the next trial's start changed), so its
    supervisor still reverts the unstable gains itself and `host trial` says so."""
    out, _ = files
    sim = wire.sim
    r = host("push", sim.port, str(out / "set.json"))
    assert r.returncode == 0, r.stderr
    start = len(wire.sent)
    r = subprocess.run(_host_trial(sim.port, out, "good.json"), cwd=ROOT, capture_output=True,
                       text=True, timeout=180)
    assert r.returncode == 0, r.stderr
    keep = next(c for t, c in wire.frames(start) if t == p.T_KEEP)
    start, seen = len(wire.sent), sim.tx_log.total
    proc = subprocess.Popen(_host_trial(sim.port, out, "wild.json", "--force"), cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not any(t == p.T_TRIAL for t, _ in wire.frames(start)):
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the trial never started"
        time.sleep(0.02)
    sim.wait_until(sim.t_s + 0.05)  # the board took the trial frame and runs its trial
    sim.host_send(keep)  # the earlier trial's keep, again
    stdout, stderr = proc.communicate(timeout=180)
    replies = wire.replies(seen)
    print(f"\n[late keep] board's replies to the trial and keeps: {replies}; "
          f"host: {stderr.strip().splitlines()[-1]}")
    assert (p.T_NAK, p.T_KEEP, p.E_STALE) in replies, replies
    assert (p.T_ACK, p.T_KEEP, 0) not in replies, replies
    assert proc.returncode == 3, stderr
    assert stderr.strip().splitlines()[-1].startswith(
        "host: trial reverted: the board reverted the gains: "), stderr
    result = json.loads(stdout)
    assert result["kept"] is False and result["by"] == "board", result
    with linkmod.Link(sim.port) as lnk:
        st = linkmod.status(lnk)
        ran = linkmod.gains(lnk)
    assert st["trial"] == p.TRIAL_REVERTED and ran == (KP, KI, KD)  # the kept ones, still
