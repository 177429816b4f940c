"""``host push`` against the fake board on a pty: validate, set, verify exactly, save."""

from __future__ import annotations

import json
import math
import os

import pytest

from host.files import gainsfile
from tests.hosttools import gains, host, method_row, one_line_error, run
from tests.peer import Peer


def _file(tmp_path, g=None, name="gains.json") -> str:
    path = str(tmp_path / name)
    gainsfile.write(path, g or gains())
    return path


def test_push_sets_and_verifies_the_files_q23_values(tmp_path):
    path = _file(tmp_path)
    with Peer(rate_hz=200) as peer:
        r = host("push", peer.path, path)  # the real CLI, as a user types it
        assert peer.gains == (20_000, 90_000, 300) and peer.saved_gains is None
    assert r.returncode == 0, r.stderr
    assert "verified" in r.stdout and "not saved" in r.stdout and "kp_q23 20000" in r.stdout


def test_save_while_stopped_and_another_method(tmp_path):
    zn = method_row(0.004, 0.01, 0.0001)
    path = _file(tmp_path, gains(methods={"zn-pid": zn}))
    peer = Peer(rate_hz=200)
    peer.setpoint_q4 = 0  # the motor stands still from the start
    with peer:
        r = run("push", peer.path, path, "--method", "zn-pid", "--save")
        expected = tuple(round(g * 2**23) for g in (0.004, 0.01, 0.0001))
        assert peer.gains == expected and peer.saved_gains == expected
    assert r.returncode == 0, r.stderr
    assert "saved" in r.stdout


def test_save_while_the_motor_runs_is_refused_clearly(tmp_path):
    path = _file(tmp_path)
    with Peer(rate_hz=200) as peer:  # the peer starts at 100 rpm setpoint
        r = run("push", peer.path, path, "--save")
        assert peer.gains == (20_000, 90_000, 300) and peer.saved_gains is None
    one_line_error(r, "refused save_gains", "motor is running", "not saved")


def test_readback_mismatch_fails(tmp_path):
    with Peer(rate_hz=200, gains_readback=(1, 2, 3)) as peer:
        r = run("push", peer.path, _file(tmp_path))
    one_line_error(r, "reads back gains (1, 2, 3)")


@pytest.mark.parametrize("row, words", [
    ({"gm_db": 3.0}, ("gain margin 3.0 dB < 6 dB", "--force")),
    ({"pm_deg": 12.0}, ("phase margin 12.0 deg < 30 deg",)),
    ({"gm_db": -2.0}, ("unstable",)),
    ({"gm_db": -math.inf, "pm_deg": -math.inf}, ("unstable", "-inf dB")),
    ({"pm_deg": None}, ("no phase margin recorded",)),
])
def test_poor_margins_are_refused_unless_forced(tmp_path, row, words):
    path = _file(tmp_path, gains(**row))
    with Peer(rate_hz=200) as peer:
        r = run("push", peer.path, path)
        refused_gains = peer.gains
        f = run("push", peer.path, path, "--force")
        forced_gains = peer.gains
    one_line_error(r, "refusing", *words)
    assert refused_gains == (1 << 23, 1 << 22, 0)  # nothing was sent
    assert f.returncode == 0 and "warning" in f.stderr and forced_gains == (20_000, 90_000, 300)


def test_infinite_margins_pass(tmp_path):
    path = _file(tmp_path, gains(gm_db=math.inf, pm_deg=math.inf))
    with Peer(rate_hz=200) as peer:
        r = run("push", peer.path, path)
    assert r.returncode == 0, r.stderr
    assert "inf dB" in r.stdout


def test_margins_are_stored_unambiguously(tmp_path):
    for gm, stored in ((math.inf, "inf"), (-math.inf, "-inf"), (None, None), (7.5, 7.5)):
        path = _file(tmp_path, gains(gm_db=gm))
        assert json.loads(open(path).read())["methods"]["firefly"]["gain_margin_db"] == stored
        assert gainsfile.read(path).methods["firefly"]["gain_margin_db"] == gm


def test_legacy_null_margins_are_refused_unless_forced(tmp_path):
    doc = _doc(tmp_path)
    doc["methods"]["firefly"].update(gain_margin_db=None, phase_margin_deg=None)
    path = tmp_path / "old.json"
    path.write_text(json.dumps(doc))
    with Peer(rate_hz=200) as peer:
        r = run("push", peer.path, str(path))
        f = run("push", peer.path, str(path), "--force")
    one_line_error(r, "refusing", "no gain or phase margin recorded")
    assert f.returncode == 0 and "gain_margin_db = not recorded" in f.stdout


def test_rate_mismatch_is_refused(tmp_path):
    with Peer(rate_hz=400) as peer:
        r = run("push", peer.path, _file(tmp_path))
        assert peer.gains == (1 << 23, 1 << 22, 0)
    one_line_error(r, "tuned for 200 Hz, the board runs 400 Hz")


def test_unknown_method(tmp_path):
    r = run("push", "/dev/does-not-exist-42", _file(tmp_path), "--method", "nope")
    one_line_error(r, "no method 'nope'", "firefly")


def _doc(tmp_path) -> dict:
    return json.loads(open(_file(tmp_path, name="ok.json")).read())


@pytest.mark.parametrize("content, words", [
    (b"", ("not valid JSON",)),
    (b'{"format": "ebike-tune-gains", "version": 1, "kp": 0.', ("not valid JSON",)),
    (b"\x00\xff\xfe junk \x89PNG", ("gains",)),
    ("version", ("format version 2",)),
    ("nan", ("NaN",)),
    ("range", ("firmware would refuse",)),
])
def test_bad_gains_files_are_one_line_errors(tmp_path, content, words):
    path = tmp_path / "bad.json"
    if isinstance(content, bytes):
        path.write_bytes(content)
    else:
        doc = _doc(tmp_path)
        if content == "version":
            doc["version"] = 2
        elif content == "nan":
            doc["kp"] = float("nan")
        else:
            doc["kp_q23"] = 64 << 23
            doc["kp"] = 64.0
        path.write_text(json.dumps(doc))
    with Peer(rate_hz=200) as peer:
        r = run("push", peer.path, str(path))
        assert peer.commands == []  # nothing reached the board
    one_line_error(r, *words)


def test_missing_file_missing_port_busy_port_and_silent_board(tmp_path):
    path = _file(tmp_path)
    one_line_error(run("push", "/dev/nope", str(tmp_path / "none.json")), "cannot read")
    one_line_error(run("push", "/dev/does-not-exist-42", path), "does not exist")
    import serial
    with Peer() as peer, serial.Serial(peer.path, exclusive=True):
        one_line_error(run("push", peer.path, path), "busy")
    with Peer(mute=True) as peer:
        one_line_error(run("push", peer.path, path), "does not answer ping")
    assert sorted(os.listdir(tmp_path)) == ["gains.json"]


def test_junk_file_through_the_real_cli(tmp_path):
    path = tmp_path / "junk.json"
    path.write_bytes(b"\x00\x01\x02\xff" * 100)
    one_line_error(host("push", "/dev/does-not-exist-42", str(path)), "not valid JSON")


# ---- issue 11 item 2: a reset anywhere in the push is reported (the real firmware, emulated) ----

Q23 = (20_000, 90_000, 300)


class ResetOn:
    """Power-cycles the emulated board when the host's ``nth`` distinct ``ftype`` command
    reaches the line (the command is lost in the reset: the host retries it on the new boot);
    ``boot_frame=False`` loses the boot frame on its way to the host."""

    def __init__(self, sim, ftype: int | None, nth: int = 1, boot_frame: bool = True):
        from firmware import protocol as p
        from firmware.version import MAJOR, MINOR, PATCH

        self.sim, self.ftype, self.nth, self.seen, self.done = sim, ftype, nth, set(), False
        self._decoder = p.Decoder(self._on_frame)
        self._fire = False
        self._host_bytes = sim._host_bytes
        sim._host_bytes = self.host_bytes
        if not boot_frame:
            boot = p.encode(p.T_BOOT, 0, bytes([MAJOR, MINOR, PATCH, 200, 0, 0]))
            push = sim.tx_line.push
            sim.tx_line.push = lambda data: push(data.replace(boot, b""))

    def _on_frame(self, ftype, seq, payload) -> None:
        if ftype == self.ftype and not self.done:
            self.seen.add(seq)
            if len(self.seen) == self.nth:
                self._fire = self.done = True

    def host_bytes(self) -> bytes:
        data = self._host_bytes()
        self._decoder.feed(data)
        if not self._fire:
            return data
        self._fire = False
        self.sim.power_cut(off_s=0.02)
        return b""


def _sim_push(tmp_path, ftype, nth=1, boot_frame=True, save=True):
    from hil_sim.emulator import Emulator
    from host.board.link import Link
    from host.board.state import read_status

    path = _file(tmp_path)
    with Emulator(seed=2, speed=4.0) as sim:
        sim.wait_until(4.0)  # an uptime to go back from (longer than a reset and a retry)
        trap = ResetOn(sim, ftype, nth, boot_frame)
        r = run("push", sim.port, path, *(["--save"] if save else []))
        with Link(sim.port) as lnk:
            after = read_status(lnk)
        stored = (sim.board_dir / "gains.bin").exists()
    assert ftype is None or trap.done  # the reset did happen
    return r, after, stored


def test_push_on_the_emulator_without_a_reset_verifies_and_saves(tmp_path):
    r, after, stored = _sim_push(tmp_path, None)
    assert r.returncode == 0, r.stderr
    assert "verified, saved" in r.stdout and stored
    assert tuple(after["gains"][k] for k in ("kp_q23", "ki_q23", "kd_q23")) == Q23


@pytest.mark.parametrize("point, nth, boot_frame, save, words", [
    ("set_gains", 1, True, True, ("boot frame came before the reply to set_gains",
                                  "runs the pushed gains", "not saved", "push again")),
    ("get_gains", 1, True, False, ("boot frame came before the reply to get_gains",
                                   "runs other gains", "push again")),
    ("save_gains", 1, True, True, ("boot frame came before the reply to save_gains",
                                   "runs other gains", "the pushed gains are not saved")),
    ("save_gains", 1, False, True, ("save_gains was refused: the board runs other gains",
                                    "the pushed gains are not saved")),
    ("status", 2, True, True, ("boot frame came before the reply to status",
                               "runs the pushed gains, and they are saved")),
    ("status", 2, False, True, ("uptime went back from", "runs the pushed gains, and they are "
                                                         "saved")),
])
def test_a_reset_anywhere_in_the_push_is_reported(tmp_path, point, nth, boot_frame, save, words):
    from firmware import protocol as p

    ftype = {"set_gains": p.T_SET_GAINS, "get_gains": p.T_GET_GAINS,
             "save_gains": p.T_SAVE_GAINS, "status": p.T_STATUS}[point]
    r, after, stored = _sim_push(tmp_path, ftype, nth, boot_frame, save)
    one_line_error(r, "reset during the push", *words)
    runs = tuple(after["gains"][k] for k in ("kp_q23", "ki_q23", "kd_q23"))
    assert stored == (point == "status")  # saved only when the save came before the reset
    assert (runs == Q23) == ("runs the pushed gains" in r.stderr)


def test_a_save_without_an_answer_is_reported_as_unknown(tmp_path):
    from firmware import protocol as p

    peer = Peer(rate_hz=200, deaf_to=(p.T_SAVE_GAINS,))  # it saves; the ACK is lost
    peer.setpoint_q4 = 0
    with peer:
        r = run("push", peer.path, _file(tmp_path), "--save")
        assert peer.saved_gains == Q23  # so "not saved" would be a lie
    one_line_error(r, "does not answer save_gains", "whether they are saved is unknown",
                   "push again with --save", "host status")
    assert "are not saved" not in r.stderr


def _paper_model(path) -> str:
    from hil_sim import plants
    from host.files import modelfile

    scale = plants.PAPER_U_FS * plants.PAPER_Y_FS_RPM
    modelfile.write_model(path, modelfile.Model(
        num=tuple(c * scale for c in plants.PAPER_NUM), den=plants.PAPER_DEN,
        sample_rate_hz=200.0, operating_point_duty=0.27, operating_point_rpm=200.0,
        fit_estimation_percent=100.0, fit_validation_percent=100.0))
    return str(path)


def test_hand_edited_gains_are_not_pushed_with_the_files_old_margins(tmp_path):
    g = gains()  # the tuner scored kp_q23 20000 (its margins are for those)
    edited = gainsfile.Gains(10 * g.kp_q23, g.ki_q23, g.kd_q23, g.method, g.rate_hz,
                             g.d_filter_hz, g.objective, g.model_sha256, g.methods)
    path = _file(tmp_path, edited)
    with Peer(rate_hz=200) as peer:
        r = run("push", peer.path, path)
        assert peer.gains != (200_000, 90_000, 300)
    one_line_error(r, "are not the ones the tuner scored", "--model MODEL.json")


def test_push_with_the_model_checks_the_margins_of_what_it_pushes(tmp_path):
    model = _paper_model(tmp_path / "model.json")
    good = _file(tmp_path, gains(244409, 114790, 41133), "good.json")  # the paper demo's set
    wild = _file(tmp_path, gains(10 * 244409, 4 * 114790, 41133), "wild.json")  # file: 12 dB
    with Peer(rate_hz=200) as peer:
        r = run("push", peer.path, wild, "--model", model)
        one_line_error(r, "refusing", "margin")
        assert peer.gains != (10 * 244409, 4 * 114790, 41133)
        r = run("push", peer.path, good, "--model", model)
        assert r.returncode == 0, r.stderr
        assert peer.gains == (244409, 114790, 41133) and f"dB (on {model})" in r.stdout


# ---- issue 15 item 4: a file with a gain table pushes the table (the real firmware, emulated) ----

TABLE = [{"rpm": 150.0, "kp_q23": 16_000, "ki_q23": 80_000, "kd_q23": 0},
         {"rpm": 200.0, "kp_q23": 20_000, "ki_q23": 90_000, "kd_q23": 300},
         {"rpm": 250.0, "kp_q23": 26_000, "ki_q23": 95_000, "kd_q23": 300}]


def _table_file(tmp_path) -> str:
    import dataclasses

    zn = method_row(0.004, 0.01, 0.0001)
    return _file(tmp_path, dataclasses.replace(gains(methods={"zn-pid": zn}),
                                               schedule={"by": "setpoint", "points": TABLE}),
                 "table.json")


def test_a_table_is_pushed_verified_saved_and_replaced_by_another_method(tmp_path):
    from hil_sim.emulator import Emulator
    from host.board.link import Link
    from host.board.state import read_status
    from host.files import gainsfile as gf

    path = _table_file(tmp_path)
    points = gf.table(gf.read(path))
    with Emulator(seed=2, speed=4.0) as sim:
        r = run("push", sim.port, path, "--save")
        assert r.returncode == 0, r.stderr
        assert "a table of 3 points by setpoint, verified, saved" in r.stdout
        assert r.stderr.startswith("host: warning: the table's entries are not checked on a "
                                   "model"), r.stderr  # the file's margins are its single set's
        assert "at 200 rpm: kp 0.00238418579" in r.stdout
        from firmware.table import pack

        assert (sim.board_dir / "gains.bin").read_bytes() == pack(points)
        with Link(sim.port) as lnk:
            st = read_status(lnk)
        assert [pt["kp_q23"] for pt in st["schedule"]["points"]] == [16_000, 20_000, 26_000]
        r = run("push", sim.port, path, "--method", "zn-pid")  # another method: one set
        assert r.returncode == 0, r.stderr
        assert "table" not in r.stdout
        with Link(sim.port) as lnk:
            st = read_status(lnk)
        assert st["schedule"] is None and st["gains"]["kp_q23"] == round(0.004 * 2**23)


def test_a_backup_keeps_the_table_and_restore_puts_it_back_over_a_single_set(tmp_path):
    from hil_sim.emulator import Emulator

    path = _table_file(tmp_path)
    backup = tmp_path / "board.json"
    with Emulator(seed=2, speed=4.0) as sim:
        assert run("push", sim.port, path).returncode == 0
        r = run("backup", sim.port, "-o", str(backup))
        assert r.returncode == 0, r.stderr
        assert "a gain table of 3 points" in r.stdout
        doc = json.loads(backup.read_text())
        assert doc["schedule"] == {"by": "setpoint", "points": TABLE}
        assert run("push", sim.port, path, "--method", "zn-pid").returncode == 0  # one set now
        r = run("restore", sim.port, str(backup))
        assert r.returncode == 0, r.stderr
        assert "restored a gain table of 3 points at 150, 200, 250 rpm" in r.stdout
        st = json.loads(run("status", sim.port, "--json").stdout)
        assert [pt["kp_q23"] for pt in st["schedule"]["points"]] == [16_000, 20_000, 26_000]
        bad = dict(doc, schedule={"by": "setpoint", "points": [TABLE[1], TABLE[0]]})
        (tmp_path / "bad.json").write_text(json.dumps(bad))
        one_line_error(run("restore", sim.port, str(tmp_path / "bad.json")),
                       "board backup", "schedule point 1", "not above the point before")


def test_a_reset_during_a_table_push_is_reported(tmp_path):
    from firmware import protocol as p
    from hil_sim.emulator import Emulator

    path = _table_file(tmp_path)
    with Emulator(seed=2, speed=4.0) as sim:
        sim.wait_until(4.0)  # an uptime to go back from
        trap = ResetOn(sim, p.T_TABLE, nth=2)  # the second point is lost in a reset
        r = run("push", sim.port, path, "--save")
        assert trap.done
    # the retry of point 1 reached a new boot, which had no table begun and refused the point
    one_line_error(r, "reset during the push", "boot frame came before the reply to table",
                   "runs other gains", "the pushed table is not saved", "push again")


# ---- a table with --model: every entry of its grid is checked, each runs at its own speed ----

FIREFLY = (244409, 114790, 41133)  # the paper demo's set: margins 22.6 dB / 56.6 deg


def _scaled_table_file(tmp_path, kp_scale: tuple[float, float, float], name: str) -> str:
    """A gains file whose single set is the paper demo's and whose table has it at 150, 200
    and 250 rpm, each point's kp scaled by ``kp_scale``."""
    import dataclasses

    points = [{"rpm": r, "kp_q23": round(FIREFLY[0] * s), "ki_q23": FIREFLY[1],
               "kd_q23": FIREFLY[2]} for r, s in zip((150.0, 200.0, 250.0), kp_scale,
                                                    strict=True)]
    return _file(tmp_path, dataclasses.replace(gains(*FIREFLY),
                                               schedule={"by": "setpoint", "points": points}),
                 name)


def test_push_with_the_model_checks_every_table_entry_not_only_the_single_set(tmp_path):
    """The single set passes on the model, the table's last point (kp x 6) does not, nor the
    entries interpolated towards it (228.6 .. 242.9 rpm): refused before the board hears of
    it, naming each entry's speed and the one model; --force pushes it with that warning."""
    from hil_sim.emulator import Emulator

    model = _paper_model(tmp_path / "model.json")
    wild = _scaled_table_file(tmp_path, (1.0, 1.0, 6.0), "wild.json")
    with Peer(rate_hz=200) as peer:
        r = run("push", peer.path, wild, "--model", model)
        assert peer.gains != FIREFLY  # nothing sent
    one_line_error(r, "refusing the table of", "table entry at 228.6 rpm: phase margin 28.4 deg",
                   "table entry at 242.9 rpm", "table entry at 250 rpm: phase margin 20.0 deg",
                   f"every entry checked on {model}, one model for all speeds", "--force")
    assert "at 221.4 rpm" not in r.stderr and "at 200 rpm" not in r.stderr
    good = _scaled_table_file(tmp_path, (0.8, 1.0, 1.15), "good.json")
    with Emulator(seed=2, speed=4.0) as sim:
        r = run("push", sim.port, good, "--model", model)
        assert r.returncode == 0, r.stderr
        assert f"table on {model}: least gain margin" in r.stdout and "over 15 entries" in r.stdout
        r = run("push", sim.port, wild, "--model", model, "--force")
        assert r.returncode == 0, r.stderr
        assert r.stderr.startswith("host: warning: pushing the table of ")
        assert "table entry at 250 rpm" in r.stderr
        st = json.loads(run("status", sim.port, "--json").stdout)
    assert [pt["kp_q23"] for pt in st["schedule"]["points"]][-1] == round(FIREFLY[0] * 6)


class _LoadsTableCode(Peer):
    """A board that takes 1.2 s over its first table frame (importing its table code from
    source on a loaded machine): longer than the link's three tries of 0.3 s."""

    def _answer(self, ftype, seq, payload):
        import time

        from firmware import protocol_host as p

        if ftype == p.T_TABLE and p.T_TABLE not in self.commands:
            time.sleep(1.2)
        return super()._answer(ftype, seq, payload)


def test_a_tables_first_point_waits_for_the_board_to_load_its_table_code():
    from firmware import protocol_host as p
    from host.board import table
    from host.board.link import Link

    points = ((2400, 16_000, 80_000, 0), (3200, 20_000, 90_000, 300))
    with _LoadsTableCode(rate_hz=200) as peer, Link(peer.path) as lnk:
        table.send(lnk, points, run=False)
        assert lnk.timeout_s == 0.3  # the other commands keep the link's own
        assert peer.commands.count(p.T_TABLE) == 2  # each point once: no retry acted twice
