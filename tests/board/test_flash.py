"""``host flash``: staging per board, mpy-cross, confirmation, mpremote (faked), the emulator."""

from __future__ import annotations

import io
import os
import pathlib
import signal
import subprocess
import sys

import pytest

from firmware import protocol as p
from hil_sim.firmware_proc import find_micropython
from host.board import flash, registry
from host.errors import HostError
from tests.hosttools import host, run
from tests.peer import Peer

CORE = sorted(f"firmware/{f.name}" for f in flash.FIRMWARE_SRC.glob("*.py")
              if f.name not in flash.HOST_ONLY)


@pytest.fixture(autouse=True)
def runtime_dir(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "run"))


@pytest.mark.parametrize("board, other", [("rp2", "esp32"), ("esp32", "rp2")])
def test_staging_holds_that_boards_files_only(tmp_path, board, other):
    staged = flash.stage(board, tmp_path, mpy=False)
    assert sorted(staged.files) == sorted(["main.py", *CORE, "firmware/boards/__init__.py",
                                           f"firmware/boards/{board}.py",
                                           f"firmware/boards/{board}_pins.py",
                                           "firmware/boards/power_stage.py",
                                           "firmware/boards/serial_port.py"])
    assert (tmp_path / "main.py").read_bytes() == (flash.FIRMWARE_SRC / "main.py").read_bytes()
    assert not list(tmp_path.rglob(f"{other}*")) and not list(tmp_path.rglob("sil*"))
    assert not (tmp_path / "firmware" / "main.py").exists()
    assert not (tmp_path / "firmware" / "manifest.py").exists()  # for an image build


@pytest.mark.parametrize("board", ["rp2", "esp32", "sil"])
def test_staged_tree_holds_every_module_it_imports(tmp_path, board):
    import ast

    staged = set(flash.stage(board, tmp_path, mpy=False).files)
    for rel in staged:
        for node in ast.walk(ast.parse((tmp_path / rel).read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("firmware"):
                names = [node.module] if node.module != "firmware.boards" and (
                    node.module != "firmware") else [f"{node.module}.{a.name}" for a in node.names]
                for name in names:
                    if rel == "main.py" and name.startswith("firmware.boards."):
                        continue  # main.py picks the board by sys.platform: only this one runs
                    path = name.replace(".", "/")
                    assert f"{path}.py" in staged or f"{path}/__init__.py" in staged, (rel, name)


def test_a_missing_board_file_is_named(tmp_path):
    src = tmp_path / "src"
    (src / "boards").mkdir(parents=True)
    (src / "main.py").write_text("")
    (src / "boards" / "__init__.py").write_text("")
    with pytest.raises(HostError, match="rp2.py"):
        flash.stage("rp2", tmp_path / "out", mpy=False, src=src)


def test_mpy_compiles_all_but_main_for_the_boards_architecture(tmp_path, monkeypatch):
    mpy_cross = pytest.importorskip("mpy_cross",
                                    reason="mpy-cross is not installed (pip install mpy-cross)")
    marchs = {}
    real_run = mpy_cross.run

    def spy(*args, **kw):  # bytecode-only .mpy files carry no architecture: check the flag
        marchs.setdefault(board, set()).update(a for a in args if a.startswith("-march="))
        return real_run(*args, **kw)

    monkeypatch.setattr(mpy_cross, "run", spy)
    for board in ("rp2", "esp32"):
        staged = flash.stage(board, tmp_path / board, mpy=True)
        assert "main.py" in staged.files
        mpys = [f for f in staged.files if f != "main.py"]
        assert all(f.endswith(".mpy") for f in mpys) and len(mpys) == len(CORE) + 5
        assert not list((tmp_path / board / "firmware").rglob("*.py"))
        head = (tmp_path / board / "firmware" / "pid.mpy").read_bytes()[:2]
        assert head == b"M\x06"  # .mpy format 6 (MicroPython >= 1.19)
    assert marchs == {"rp2": {"-march=armv6m"}, "esp32": {"-march=xtensawin"}}


def test_without_mpy_cross_the_error_says_how_to_get_it(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "mpy_cross", None)  # import fails
    with pytest.raises(HostError, match="pip install mpy-cross"):
        flash.stage("rp2", tmp_path, mpy=True)


MPY_6_3 = 6 | 3 << 8  # sys.implementation._mpy of MicroPython >= 1.23 (bytecode only)


class FakeMpremote:
    """Records the command and the staged tree; 'resets' the peer to its protocol; its REPL
    says ``mpy`` is its sys.implementation._mpy."""

    def __init__(self, peer: Peer, returncode: int = 0, mpy: int = MPY_6_3):
        self.peer, self.returncode, self.mpy = peer, returncode, mpy
        self.calls: list[tuple[list[str], list[str]]] = []
        self.probes = 0

    def __call__(self, cmd, cwd=None, **kw):
        if "eval" in cmd:  # probe_repl: a REPL answers
            assert cmd[-1] == flash.MPY_QUERY
            self.probes += 1
            return subprocess.CompletedProcess(cmd, 0, f"{self.mpy}\n", "")
        files = sorted(str(f.relative_to(cwd)) for f in pathlib.Path(cwd).rglob("*")
                       if f.is_file())
        self.calls.append((cmd, files))
        if self.returncode == 0:
            self.peer.mode, self.peer.mute = "closed", False  # the new firmware boots
        return subprocess.CompletedProcess(cmd, self.returncode, "", "mpremote: no device\n")


def test_flash_releases_the_firmware_then_runs_mpremote(monkeypatch):
    with Peer() as peer:
        fake = FakeMpremote(peer)
        monkeypatch.setattr(flash, "_run", fake)
        r = run("flash", peer.path, "--yes")
        assert p.T_REPL in peer.commands
    assert r.returncode == 0, r.stderr
    assert r.stderr.startswith(f"Flashing {peer.path} stops the motor")
    (cmd, files), = fake.calls
    assert cmd[:5] == [sys.executable, "-m", "mpremote", "connect", peer.path]
    assert cmd[-9:] == ["+", "fs", "cp", "-r", "main.py", "firmware", ":", "+", "reset"]
    assert "firmware/boards/rp2.mpy" in files and "firmware/boards/esp32.mpy" not in files
    assert not [f for f in files if f.endswith(".py") and f != "main.py"]  # .mpy by default
    assert "firmware 0.1.0 answers" in r.stdout and "(mpy)" in r.stdout
    assert f"{peer.heap_free} bytes of heap free" in r.stdout and "warning" not in r.stderr
    assert fake.probes == 1  # the REPL after the release says which .mpy it reads


def test_a_board_left_with_little_heap_after_boot_gets_a_warning(monkeypatch):
    with Peer() as peer:
        peer.heap_free = flash.HEAP_MARGIN - 1
        monkeypatch.setattr(flash, "_run", FakeMpremote(peer))
        r = run("flash", peer.path, "--yes")
    assert r.returncode == 0, r.stderr
    assert (f"host: warning: {peer.path} has {flash.HEAP_MARGIN - 1} bytes of heap free after "
            f"boot, less than {flash.HEAP_MARGIN}: the firmware may stop") in r.stderr
    assert flash.heap_warning("p", flash.HEAP_MARGIN) == "" == flash.heap_warning("p", 0)


@pytest.mark.parametrize("mpy, why", [(0, "'s MicroPython does not say"),
                                      (5, " reads .mpy version 5")])
def test_a_board_that_cannot_load_our_mpy_gets_the_sources_and_a_note(monkeypatch, mpy, why):
    with Peer() as peer:
        fake = FakeMpremote(peer, mpy=mpy)
        monkeypatch.setattr(flash, "_run", fake)
        r = run("flash", peer.path, "--yes")
    assert r.returncode == 0, r.stderr
    (_, files), = fake.calls
    assert "firmware/pid.py" in files and not [f for f in files if f.endswith(".mpy")]
    assert f"host: note: copying the .py sources, not .mpy files: the board{why}" in r.stderr


def test_py_copies_the_sources_and_mpy_on_a_board_that_cannot_load_it_is_an_error(monkeypatch):
    with Peer() as peer:
        fake = FakeMpremote(peer)
        monkeypatch.setattr(flash, "_run", fake)
        r = run("flash", peer.path, "--yes", "--py")
    assert r.returncode == 0 and "note" not in r.stderr and "(mpy)" not in r.stdout
    assert "firmware/pid.py" in fake.calls[0][1]
    with Peer() as peer:
        fake = FakeMpremote(peer, mpy=5)
        monkeypatch.setattr(flash, "_run", fake)
        r = run("flash", peer.path, "--yes", "--mpy")
    assert r.returncode == 1 and fake.calls == []
    assert r.stderr.splitlines()[-1] == ("host: --mpy: the board reads .mpy version 5, mpy-cross "
                                         "writes 6: flash with --py, or install the mpy-cross "
                                         "of the board's MicroPython")


def test_choose_mpy():
    assert flash.choose_mpy(None, MPY_6_3, 6) == (True, "")
    assert flash.choose_mpy(None, 6 | 2 << 8 | 9 << 10, 6) == (True, "")  # other sub/arch bits
    assert flash.choose_mpy(None, MPY_6_3, None) == (
        False, "mpy-cross is not installed (pip install mpy-cross)")
    assert flash.choose_mpy(None, None, 6)[0] is False
    assert flash.choose_mpy(False, MPY_6_3, 6) == (False, "")
    assert flash.choose_mpy(True, None, 6) == (True, "")  # the user knows the board


def test_a_board_without_our_firmware_gets_mpremote_directly(monkeypatch):
    with Peer(mute=True) as peer:
        fake = FakeMpremote(peer)
        monkeypatch.setattr(flash, "_run", fake)
        r = run("flash", peer.path, "--board", "esp32")  # stdin is not a tty: no question
        assert p.T_REPL not in peer.commands
    assert r.returncode == 0, r.stderr
    assert "connects directly" in r.stderr
    assert fake.probes == 1  # the REPL was checked before the copy
    assert "firmware/boards/esp32_pins.mpy" in fake.calls[0][1]


def test_a_port_without_a_repl_fails_fast_in_one_line(monkeypatch):
    def silent(cmd, **kw):
        raise subprocess.TimeoutExpired(cmd, kw.get("timeout"))

    with Peer(mute=True) as peer:
        monkeypatch.setattr(flash, "_run", silent)
        r = run("flash", peer.path, "--board", "rp2")
    assert r.returncode == 1
    assert "no MicroPython REPL answers" in r.stderr.splitlines()[-1]
    assert "Traceback" not in r.stderr


def test_confirmation_no_means_nothing_happens(monkeypatch):
    monkeypatch.setattr("host.cli.flash._interactive", lambda: True)
    monkeypatch.setattr(sys, "stdin", io.StringIO("n\n"))
    with Peer() as peer:
        fake = FakeMpremote(peer)
        monkeypatch.setattr(flash, "_run", fake)
        r = run("flash", peer.path)
        assert peer.commands == []
    assert fake.calls == [] and r.returncode == 1 and "cancelled" in r.stderr
    assert r.stderr.index("stops the motor") < r.stderr.index("Flash now?")


def test_mpremote_failure_and_a_board_that_never_comes_back(monkeypatch):
    monkeypatch.setattr(flash, "BOOT_TIMEOUT_S", 0.5)
    with Peer() as peer:
        monkeypatch.setattr(flash, "_run", FakeMpremote(peer, returncode=1))
        failed = run("flash", peer.path, "--yes")
    assert failed.returncode == 1 and "mpremote failed (exit 1): mpremote: no device" in (
        failed.stderr.splitlines()[-1])
    with Peer() as peer:
        monkeypatch.setattr(flash, "_run", lambda cmd, cwd=None, **kw: subprocess.CompletedProcess(
            cmd, 0, "", ""))  # copied, but the board stays in the REPL
        silent = run("flash", peer.path, "--yes")
    assert "did not come back with our firmware" in silent.stderr.splitlines()[-1]


def test_missing_port_is_one_line(tmp_path):
    r = host("flash", "/dev/does-not-exist-42", "--yes")
    assert r.returncode == 1 and r.stderr.splitlines()[-1].startswith(
        "host: port /dev/does-not-exist-42 does not exist (")
    assert "Traceback" not in r.stderr


def test_flashing_the_emulator_writes_its_folder_and_power_cycles_it(tmp_path):
    board_dir = tmp_path / "board"
    (board_dir / "firmware" / "boards").mkdir(parents=True)
    (board_dir / "firmware" / "stale.py").write_text("old")
    (board_dir / "gains.bin").write_bytes(b"saved")
    with Peer() as peer:
        reboots = []

        def power_cycle(signum, frame):
            reboots.append(signum)
            peer.power_cycle()

        previous = signal.signal(signal.SIGUSR1, power_cycle)
        try:
            registry.publish(peer.path, board_dir, micropython=find_micropython())  # `host sim`
            r = run("flash", peer.path, "--yes")
        finally:
            signal.signal(signal.SIGUSR1, previous)
            registry.unpublish(peer.path)
        assert p.T_REPL not in peer.commands  # no mpremote: nothing to release
    assert r.returncode == 0, r.stderr
    assert reboots == [signal.SIGUSR1] and "emulator folder" in r.stdout
    assert (board_dir / "firmware" / "boards" / "sil.mpy").is_file()  # its interpreter reads it
    assert not (board_dir / "firmware" / "boards" / "rp2.mpy").exists()
    assert not (board_dir / "firmware" / "stale.py").exists()
    assert (board_dir / "gains.bin").read_bytes() == b"saved"  # the saved gains survive


def test_flashing_the_emulator_waits_for_the_reboot(tmp_path, monkeypatch):
    # Until the emulator reboots, the old firmware answers pings: only its boot frame says the
    # new one runs, so that a `host push` right after `host flash` reaches the new firmware.
    board_dir = tmp_path / "board"
    board_dir.mkdir()
    staged = flash.stage("sil", tmp_path / "staged", mpy=False)
    with Peer() as peer:
        late = registry.Entry(peer.path, board_dir, os.getpid())
        monkeypatch.setattr(registry.Entry, "reboot", lambda self: None)  # signal never acted on
        with pytest.raises(HostError, match="did not reboot within 0.5 s"):
            flash.flash_emulator(late, staged, peer.path, 115200, timeout_s=0.5)
        monkeypatch.setattr(registry.Entry, "reboot", lambda self: peer.power_cycle())
        flash.flash_emulator(late, staged, peer.path, 115200, timeout_s=5)
    assert (board_dir / "firmware" / "boards" / "sil.py").is_file()


def test_registry_publish_lookup_and_stale_entries(tmp_path):
    port = os.ttyname(os.openpty()[1])
    path = registry.publish(port, tmp_path)
    assert path.parent == tmp_path / "run" / "ebike-tune"
    assert oct(path.parent.stat().st_mode & 0o777) == "0o700"
    entry = registry.lookup(port)
    assert entry == registry.Entry(os.path.realpath(port), tmp_path.resolve(), os.getpid())
    registry.publish(port, tmp_path, micropython="/opt/mp/micropython")
    assert registry.lookup(port).micropython == "/opt/mp/micropython"
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    registry.publish(port, tmp_path, pid=dead.pid)
    assert registry.lookup(port) is None and not path.exists()  # stale: removed
    assert registry.lookup("/dev/not-an-emulator") is None
    path.write_text("{junk")
    assert registry.lookup(port) is None
