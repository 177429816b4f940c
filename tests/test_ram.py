"""The firmware boots and runs on a board-sized heap (issue 17).

The unix port enforces ``-X heapsize`` (the WebAssembly port grows its heap on demand, see
bench/bench_ram.py), so the sil board runs there with HEAP, no more than an ESP32's free heap,
fed through its lockstep link (docs/architecture.md): import, ``App(board)``, a few hundred
control periods with a turning wheel, streamed telemetry, commands, a PRBS, a gain save; then
``gc.mem_free()`` must still be at least MARGIN. The port's objects are bigger than a 32-bit
board's (8-byte words), and the sil board holds 7 KB of lockstep buffers a real board does not,
so fitting here leaves room there. The firmware is what `host flash` installs: ``.mpy`` files
(the ``.py`` sources, compiled at boot, need about 150K in this port: bench/bench_ram.py's
``smallest_heap_bytes``).
"""

from __future__ import annotations

import os
import pathlib
import struct
import subprocess

import pytest

from firmware import protocol_host as p
from firmware.fixedpoint_host import gain_to_q23, rpm_to_q4
from firmware.hall import FORWARD_SEQUENCE
from hil_sim.firmware_proc import find_micropython
from host.board import flash

HEAP = "100K"
MARGIN = flash.HEAP_MARGIN  # the free heap `host flash` wants to see after boot
RATE_HZ = 200
PERIOD_US = 1_000_000 // RATE_HZ
PERIODS = 400
POLE_PAIRS = 23
WHEEL_RPM = 200  # until the stop; then the wheel is still
STOP_AT = 200
# What main.py does, keeping the App alive to report the heap once run() returns.
BOOT = """import gc, sys
from firmware.boards.sil import Board
board = Board()
try:
    from firmware.app import App
    app = App(board)
    app.conn_id = CONN_ID  # what the host would read from ping (the input is scripted ahead)
    board.run(app)
    gc.collect()
    sys.stderr.write("mem_free %d\\n" % gc.mem_free())
finally:
    board.stop()
"""
CONN_ID = 7
GAINS = (gain_to_q23(0.002), gain_to_q23(0.01), 0)
COMMANDS = {  # period -> (type, values): what a host sends during a tuning session
    1: (p.T_STREAM, (p.STREAM_EXT, 1)),
    2: (p.T_SET_GAINS, GAINS),
    3: (p.T_SET_SETPOINT, (rpm_to_q4(WHEEL_RPM), CONN_ID)),
    20: (p.T_STATUS, ()),
    40: (p.T_PRBS, (p.TARGET_SETPOINT, rpm_to_q4(10), 5, 1, 2, CONN_ID)),
    150: (p.T_GET_GAINS, ()),
    STOP_AT: (p.T_SET_SETPOINT, (0, 0)),
    300: (p.T_SAVE_GAINS, GAINS),
    320: (p.T_STATUS, ()),
    390: (p.T_PING, ()),
}
# The same session with a gain table (three points) in place of the gains: the table's code
# (firmware/schedule.py, firmware/table.py) and its grid load only then.
TABLE = ((rpm_to_q4(150), *GAINS), (rpm_to_q4(200), GAINS[0] * 2, GAINS[1], 0),
         (rpm_to_q4(250), GAINS[0] * 3, GAINS[1] * 2, 0))
TABLE_COMMANDS = {k: v for k, v in COMMANDS.items() if k != 2}
TABLE_COMMANDS.update({2: (p.T_TABLE, (1, 0, 3, *TABLE[0])), 4: (p.T_TABLE, (1, 1, 3, *TABLE[1])),
                       5: (p.T_TABLE, (1, 2, 3, *TABLE[2])), 300: (p.T_SAVE_GAINS, GAINS)})
TABLE_RAM = 4 * 1024  # what a table in use may add on a 32-bit board (code and grid)


def _lockstep_input(commands: dict) -> tuple[bytes, dict[int, int]]:
    """The T messages of PERIODS periods (edges of the wheel, the commands), then Q."""
    edge_us = 10_000_000 // (WHEEL_RPM * POLE_PAIRS)  # 6 edges per electrical turn
    out = bytearray()
    seqs = {}
    next_edge, sector = edge_us, 0
    for k in range(1, PERIODS + 1):
        now = k * PERIOD_US
        edges = []
        while k <= STOP_AT and next_edge <= now:
            sector = (sector + 1) % 6
            edges.append((next_edge, FORWARD_SEQUENCE[sector]))
            next_edge += edge_us
        rx = b""
        if k in commands:
            ftype, values = commands[k]
            seqs[k] = k & 0xFF
            rx = p.pack_command(ftype, seqs[k], values)
        out += struct.pack("<cIBB", b"T", now, 0, len(edges))
        for t_us, state in edges:
            out += struct.pack("<IB", t_us, state)
        out += struct.pack("<H", len(rx)) + rx
    return bytes(out + b"Q"), seqs


def _board_frames(stdout: bytes) -> list[tuple[int, int, bytes]]:
    frames: list[tuple[int, int, bytes]] = []
    dec = p.Decoder(lambda t, s, payload: frames.append((t, s, bytes(payload))))
    i = 0
    while i < len(stdout):
        kind, _duty, _live, n_tx = struct.unpack_from("<cHIH", stdout, i)
        assert kind == b"D", stdout[i:i + 200]
        dec.feed(stdout[i + 9:i + 9 + n_tx])
        i += 9 + n_tx
    assert dec.bad_frames() == 0
    return frames


@pytest.fixture
def board_dir(tmp_path):
    """The sil board's folder as `host flash` fills it for the emulator's interpreter."""
    mpy, why_not = flash.choose_mpy(None, flash.emulator_mpy(find_micropython()),
                                   flash.mpy_cross_version())
    assert mpy, why_not  # the .py sources need ~150K here: compiled at boot (bench ram)
    flash.stage("sil", tmp_path, mpy)
    return tmp_path


@pytest.mark.parametrize("commands", [COMMANDS, TABLE_COMMANDS], ids=["gains", "table"])
def test_the_firmware_as_host_flash_installs_it_runs_on_a_board_sized_heap(board_dir, commands,
                                                                          record_property):
    stdin, seqs = _lockstep_input(commands)
    boot = BOOT.replace("CONN_ID", str(CONN_ID))
    proc = subprocess.run([find_micropython(), "-X", f"heapsize={HEAP}", "-c", boot],
                          cwd=board_dir, env={"MICROPYPATH": str(board_dir)}, input=stdin,
                          capture_output=True, timeout=120)
    err = proc.stderr.decode(errors="replace")
    assert proc.returncode == 0, err + proc.stdout[-400:].decode(errors="replace")
    frames = _board_frames(proc.stdout)
    replies = {(s, t) for t, s, _ in frames if t in (p.T_ACK, p.T_NAK)}
    for k, (ftype, _values) in commands.items():
        assert (seqs[k], p.T_ACK) in replies, (k, ftype, "no ACK", sorted(replies))
    telemetry = [f for f in frames if f[0] == p.T_TELEM_EXT]
    assert len(telemetry) >= PERIODS - 10
    assert (board_dir / "gains.bin").is_file()
    mem_free = int(err.split("mem_free ")[1].split()[0])
    record_property("mem_free", mem_free)
    print(f"gc.mem_free() after the run on a {HEAP} heap: {mem_free} bytes")
    assert mem_free >= MARGIN, f"{mem_free} bytes free on {HEAP}, under host flash's margin"


class _ManifestOptions:
    def __init__(self, **given):
        self.__dict__.update(given)

    def defaults(self, **kw):
        for name, value in kw.items():
            self.__dict__.setdefault(name, value)


@pytest.mark.parametrize("board", ["rp2", "esp32"])
def test_the_frozen_manifest_holds_what_host_flash_copies(board):
    manifest = flash.FIRMWARE_SRC / "manifest.py"
    frozen = []

    def package(package_path, files=None, base_path=".", opt=None):
        root = (manifest.parent / base_path).resolve()
        for name in files:
            path = root / package_path / name
            assert path.is_file(), path
            frozen.append(str(pathlib.PurePosixPath(package_path, name)))

    exec(manifest.read_text(), {"options": _ManifestOptions(board=board), "package": package})
    flashed = set(flash.board_sources(board)) - {"main.py"}  # main.py stays a file on the board
    assert sorted(frozen) == sorted(flashed)


BUDGET = 48 * 1024  # bytes resident on a 32-bit board, firmware and board modules (issue 17)
# What the firmware keeps today and a little: a change that adds more than this is seen here
# even while it stays inside the budget.  Gain tables (issue 15) took the rp2 firmware from
# 47 392 to 48 944 B (the table's own code, firmware/schedule.py and firmware/table.py, loads
# only once a table is used): the ceiling is now the budget, so the next addition cuts first.
CEILING = min(48_944 + 512, BUDGET)


def _resident(board, tmp_path) -> dict:
    from bench import bench_ram

    lib = bench_ram.staged(tmp_path, board, mpy=True)
    got = bench_ram.boot_wasm(lib, board)
    if "skipped" in got:
        if os.environ.get("CI") == "true":
            pytest.fail(got["skipped"])
        pytest.skip(got["skipped"])
    print(f"{board}: {got['resident_bytes']} bytes resident, {got['qstr_count']} names")
    return got


@pytest.mark.parametrize("board", ["rp2", "esp32"])
def test_a_boards_firmware_does_not_grow_past_its_ceiling_on_the_32_bit_port(board, tmp_path):
    """bench ram's boot in the WebAssembly port (the boards' object layout) with the board's
    modules, as `host flash` installs them."""
    got = _resident(board, tmp_path)
    assert got["resident_bytes"] <= CEILING, got


@pytest.mark.parametrize("board", ["rp2", "esp32"])
def test_a_boards_firmware_keeps_within_its_budget_on_the_32_bit_port(board, tmp_path):
    """A new module or message that pushes the names past the pool's next step
    (docs/firmware.md, "RAM") costs ~5 KB at once and fails here."""
    got = _resident(board, tmp_path)
    assert got["resident_bytes"] <= BUDGET, got


def _table_frames() -> list[bytes]:
    """bench ram's session with a running, saved gain table in place of set_gains."""
    cmds = [(p.T_STREAM, (p.STREAM_EXT, 1))]
    cmds += [(p.T_TABLE, (1, i, len(TABLE), *TABLE[i])) for i in range(len(TABLE))]
    cmds += [(p.T_SAVE_GAINS, GAINS), (p.T_STATUS, ()), (p.T_PING, ())]
    return [p.pack_command(t, seq + 1, v) for seq, (t, v) in enumerate(cmds)]


def test_a_gain_table_in_use_costs_at_most_its_allowance_on_the_32_bit_port(tmp_path,
                                                                            monkeypatch):
    """Tables cost a board that never runs one nothing but their frames' handling; once one
    runs, its modules and grid load (docs/firmware.md, "Gain scheduling")."""
    from bench import bench_ram

    without = _resident("rp2", tmp_path / "gains")
    monkeypatch.setattr(bench_ram, "frames", _table_frames)  # bench ram's boot, with a table
    used = _resident("rp2", tmp_path / "table")
    cost = used["resident_bytes"] - without["resident_bytes"]
    print(f"rp2: a gain table in use adds {cost} bytes, {used['qstr_count']} names")
    assert 0 < cost <= TABLE_RAM, (cost, used)
