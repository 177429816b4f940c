"""Put the firmware on a board: stage its files, compile them (optional), copy, reset, check.

Layout on the board (docs/architecture.md): ``/main.py`` (firmware/main.py) and ``/firmware/``
with the control core and, of ``firmware/boards/``, only ``__init__.py``, ``<board>.py`` and
the modules it imports.  Every module but main.py is compiled to ``.mpy`` with mpy-cross when
the board's MicroPython reads the format mpy-cross writes (its ``sys.implementation._mpy``,
asked through the REPL, or of the emulator's interpreter): compiling the sources on the board
needs a heap the firmware would not fit in (docs/firmware.md, "RAM").  ``--mpy`` and ``--py``
force either.

A running firmware disables Ctrl-C on its serial line (binary frames must not interrupt it),
so mpremote cannot break in: the host first sends ``repl`` (the firmware stops the motor,
turns Ctrl-C back on and leaves its loop); a board that does not answer a ping is taken to run
something else, and mpremote connects directly.  An emulated board is known by its entry in
`host.board.registry` (its board folder, its interpreter): it is flashed by writing the staged
tree into the folder and power-cycling it.
"""

from __future__ import annotations

import ast
import pathlib
import queue
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass

import firmware
from firmware import protocol_host as protocol
from host.board import link as linkmod
from host.errors import HostError

FIRMWARE_SRC = pathlib.Path(firmware.__file__).resolve().parent
# not in /firmware (docs/firmware.md, "RAM")
HOST_ONLY = ("main.py", "manifest.py", "protocol_host.py", "fixedpoint_host.py")
MARCH = {"rp2": "armv6m", "esp32": "xtensawin"}
MPY_QUERY = "getattr(__import__('sys').implementation, '_mpy', 0)"  # 0: older than 1.19
BOOT_TIMEOUT_S = 20.0  # USB re-enumeration and MicroPython's boot
# Free heap after boot below this: warn. The main loop's replies, a gain save and the
# collector's fragmentation need a few KB; the rest is room for what a user adds.
HEAP_MARGIN = 16 * 1024
RETRY_S = 0.5
# remove the old firmware (a stale .py would shadow a new .mpy); the saved gains stay at /
RM_FIRMWARE = """import os
def rm(p):
    try:
        names = os.listdir(p)
    except OSError:
        return
    for n in names:
        q = p + '/' + n
        try:
            os.remove(q)
        except OSError:
            rm(q)
    os.rmdir(p)
rm('/firmware')
"""


@dataclass(frozen=True)
class Staged:
    """The staged tree in ``root``; ``files`` are board paths relative to /."""

    root: pathlib.Path
    files: tuple[str, ...]


def board_sources(board: str, src: pathlib.Path = FIRMWARE_SRC) -> dict[str, pathlib.Path]:
    """Board path (relative to /) -> source file, for ``board``; HostError if one is missing."""
    files = {"main.py": src / "main.py"}
    for path in sorted(src.glob("*.py")):
        if path.name not in HOST_ONLY:
            files[f"firmware/{path.name}"] = path
    boards = src / "boards"
    files["firmware/boards/__init__.py"] = boards / "__init__.py"
    files[f"firmware/boards/{board}.py"] = boards / f"{board}.py"
    for name in _board_imports(boards / f"{board}.py"):  # its pins file, shared board modules
        files[f"firmware/boards/{name}.py"] = boards / f"{name}.py"
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        raise HostError(f"cannot flash {board}: {', '.join(missing)} missing from this "
                        "installation")
    return files


def _board_imports(board_py: pathlib.Path) -> list[str]:
    """The modules of firmware/boards/ that a board module imports (the import is the list)."""
    try:
        tree = ast.parse(board_py.read_text(), str(board_py))
    except (OSError, SyntaxError):
        return []  # board_sources reports the missing file
    names = []
    for node in ast.walk(tree):
        module = node.module or "" if isinstance(node, ast.ImportFrom) else ""
        if module == "firmware.boards":  # from firmware.boards import rp2_pins as pins
            names += [alias.name for alias in node.names]  # type: ignore[attr-defined]
        elif module.startswith("firmware.boards."):  # from firmware.boards.x import Y
            names.append(module.rsplit(".", 1)[1])
    return sorted(set(names))


def stage(board: str, dest: pathlib.Path, mpy: bool, src: pathlib.Path = FIRMWARE_SRC) -> Staged:
    """Copy (or with ``mpy`` compile) the board's files into ``dest``."""
    compiler = _mpy_cross() if mpy else None
    out = []
    for rel, source in board_sources(board, src).items():
        target = dest / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        if compiler is None or rel == "main.py":  # main.py runs as source: it must stay .py
            shutil.copyfile(source, target)
            out.append(rel)
        else:
            target = target.with_suffix(".mpy")
            _compile(compiler, source, target, rel, board)
            out.append(str(pathlib.PurePosixPath(rel).with_suffix(".mpy")))
    return Staged(dest, tuple(out))


def _mpy_cross():
    try:
        import mpy_cross
    except (ImportError, SystemExit) as exc:  # SystemExit: the package lacks its binary
        raise HostError("--mpy needs mpy-cross: pip install mpy-cross") from exc
    return mpy_cross


def mpy_cross_version() -> int | None:
    """The .mpy format version mpy-cross writes (6 since MicroPython 1.19), None without it."""
    try:
        compiler = _mpy_cross()
    except HostError:
        return None
    out, _ = compiler.run("--version", stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE).communicate()
    found = re.search(rb"mpy v(\d+)", out)
    return int(found.group(1)) if found else None


def choose_mpy(requested: bool | None, board_mpy: int | None,
               cross_version: int | None) -> tuple[bool, str]:
    """(compile to .mpy?, why not, for the user) from --mpy/--py (None: neither) and the
    board's ``sys.implementation._mpy`` (None: unknown).

    Bytecode-only .mpy files need only the format version to match (the low byte of
    ``_mpy``); the sub-version and architecture bits concern native code, which we do not emit.
    """
    board_version = board_mpy & 0xFF if board_mpy else None
    if requested is False:
        return False, ""
    if requested and board_version is not None and board_version != cross_version:
        raise HostError(f"--mpy: the board reads .mpy version {board_version}, mpy-cross "
                        f"writes {cross_version}: flash with --py, or install the mpy-cross "
                        "of the board's MicroPython")
    if requested:
        return True, ""
    if cross_version is None:
        return False, "mpy-cross is not installed (pip install mpy-cross)"
    if board_version is None:
        return False, "the board's MicroPython does not say which .mpy version it reads"
    if board_version != cross_version:
        return False, (f"the board reads .mpy version {board_version}, mpy-cross writes "
                       f"{cross_version}")
    return True, ""


def emulator_mpy(micropython: str) -> int | None:
    """``sys.implementation._mpy`` of ``micropython``, the interpreter an emulator runs the
    firmware in (`host.board.registry.Entry.micropython`); None if it does not say."""
    if not micropython:
        return None
    try:
        proc = subprocess.run([micropython, "-c", f"print({MPY_QUERY})"],
                              capture_output=True, text=True, timeout=PROBE_TIMEOUT_S)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return _int_line(proc.stdout) if proc.returncode == 0 else None


def _int_line(out: str) -> int | None:
    lines = out.strip().splitlines()
    try:
        return int(lines[-1]) if lines else None
    except ValueError:
        return None


def _compile(compiler, source: pathlib.Path, target: pathlib.Path, rel: str, board: str) -> None:
    # the source name tracebacks show is the file on the board: the board interns that path
    # for __file__ anyway, so one name, not two, per module in its heap
    mpy_rel = str(pathlib.PurePosixPath(rel).with_suffix(".mpy"))
    args = ["-o", str(target), "-s", mpy_rel, str(source)]
    if board in MARCH:
        args.insert(0, f"-march={MARCH[board]}")
    proc = compiler.run(*args, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _, err = proc.communicate()
    if proc.returncode != 0 or not target.is_file():
        last = err.decode(errors="replace").strip().splitlines()[-1:] or ["no output"]
        raise HostError(f"mpy-cross failed on {rel}: {last[0]}")


# ---- a real board, through mpremote ----

def mpremote_command(port: str, staged: Staged) -> list[str]:
    """One mpremote run: remove /firmware, copy main.py and firmware/, hard reset."""
    return [sys.executable, "-m", "mpremote", "connect", port, "exec", RM_FIRMWARE,
            "+", "fs", "cp", "-r", "main.py", "firmware", ":", "+", "reset"]


def release(port: str, baud: int) -> bool:
    """Ask our firmware on ``port`` for the REPL; False if nothing answered a ping."""
    with linkmod.Link(port, baud, retries=2) as lnk:
        try:
            linkmod.hello(lnk)
        except HostError:
            if lnk.gone:
                raise
            return False
        lnk.request(protocol.T_REPL)
    return True


_run = subprocess.run  # the tests put a fake mpremote here


PROBE_TIMEOUT_S = 15.0  # a MicroPython REPL answers an `eval` within a second or two
COPY_TIMEOUT_S = 120.0  # ~100 kB over USB CDC, and a slow UART


def probe_repl(port: str) -> int | None:
    """The board's ``sys.implementation._mpy`` (None if it does not say); HostError unless a
    MicroPython REPL answers on ``port`` (before a long copy hangs)."""
    cmd = [sys.executable, "-m", "mpremote", "connect", port, "eval", MPY_QUERY]
    try:
        proc = _run(cmd, capture_output=True, text=True, timeout=PROBE_TIMEOUT_S)
    except subprocess.TimeoutExpired as exc:
        raise HostError(f"no MicroPython REPL answers on {port} within {PROBE_TIMEOUT_S:g} s "
                        "(not a MicroPython board, or another program holds it?)") from exc
    except OSError as exc:
        raise HostError(f"mpremote did not run: {exc}") from exc
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout or "").strip().splitlines()
        raise HostError(f"no MicroPython REPL on {port}: {lines[-1] if lines else 'no output'}")
    return _int_line(proc.stdout or "") or None


def run_mpremote(cmd: list[str], cwd: pathlib.Path) -> None:
    try:
        proc = _run(cmd, cwd=cwd, capture_output=True, text=True, timeout=COPY_TIMEOUT_S)
    except subprocess.TimeoutExpired as exc:
        raise HostError(f"mpremote did not finish within {COPY_TIMEOUT_S:g} s") from exc
    except OSError as exc:
        raise HostError(f"mpremote did not run: {exc}") from exc
    if proc.returncode != 0:
        lines = (proc.stderr or proc.stdout or "").strip().splitlines()
        raise HostError(f"mpremote failed (exit {proc.returncode}): "
                        f"{lines[-1] if lines else 'no output'}")


def wait_for_firmware(port: str, baud: int, timeout_s: float | None = None) -> linkmod.BoardInfo:
    """Ping until the new firmware answers (the port may vanish while USB re-enumerates)."""
    timeout_s = BOOT_TIMEOUT_S if timeout_s is None else timeout_s
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            with linkmod.Link(port, baud) as lnk:
                return linkmod.hello(lnk)
        except HostError as exc:
            if time.monotonic() + RETRY_S > deadline:
                raise HostError(f"the board on {port} did not come back with our firmware "
                                f"within {timeout_s:g} s: {exc}") from exc
            time.sleep(RETRY_S)


def check_version(info: linkmod.BoardInfo, port: str) -> None:
    from firmware.version import MAJOR, MINOR, PATCH

    flashed = f"{MAJOR}.{MINOR}.{PATCH}"  # as BoardInfo formats the board's reply
    if info.firmware_version != flashed or info.protocol_version != protocol.VERSION:
        raise HostError(f"the board on {port} reports firmware {info.firmware_version} "
                        f"(protocol {info.protocol_version}) after flashing {flashed} "
                        f"(protocol {protocol.VERSION})")


def heap_free(port: str, baud: int) -> int:
    """The board's free heap (its status reply: after a collection; 0 if it cannot say)."""
    with linkmod.Link(port, baud) as lnk:
        return linkmod.status(lnk)["heap_free"]


def heap_warning(port: str, free: int) -> str:
    """The warning for a board left with less than HEAP_MARGIN after boot, else ''."""
    if free == 0 or free >= HEAP_MARGIN:
        return ""
    return (f"host: warning: {port} has {free} bytes of heap free after boot, less than "
            f"{HEAP_MARGIN}: the firmware may stop with a MemoryError; flash .mpy files "
            "(--mpy) or freeze the firmware into the image (docs/firmware.md, \"RAM\")")


# ---- an emulated board ----

def flash_emulator(entry, staged: Staged, port: str, baud: int,
                   timeout_s: float | None = None) -> None:
    """Install ``staged`` in the emulated board's folder (`install`), power-cycle the board,
    and wait for its boot frame.

    The emulator reboots between two control periods, after the signal: until then the old
    firmware still answers, so a ping could not tell the reboot has happened, and a command
    sent at once (``host push`` after ``host flash``) would be lost with the old firmware.
    """
    timeout_s = BOOT_TIMEOUT_S if timeout_s is None else timeout_s
    with linkmod.Link(port, baud) as lnk:  # listening before the reboot: its boot frame
        try:
            install(staged, entry.board_dir)
            entry.reboot()
        except (OSError, ProcessLookupError) as exc:
            raise HostError(f"cannot flash the emulator's folder {entry.board_dir}: {exc}") \
                from exc
        _wait_for_boot(lnk, port, timeout_s)


def install(staged: Staged, board_dir: pathlib.Path) -> None:
    """Write ``staged`` into a board folder as `run_mpremote` writes it to a board: firmware/
    replaced whole (copied aside first, so a full disk leaves the old one), main.py
    overwritten, the rest (the saved gains) left alone."""
    board_dir.mkdir(parents=True, exist_ok=True)
    incoming = board_dir / ".firmware.new"
    shutil.rmtree(incoming, ignore_errors=True)
    try:
        shutil.copytree(staged.root / "firmware", incoming)
    except BaseException:
        shutil.rmtree(incoming, ignore_errors=True)
        raise
    shutil.rmtree(board_dir / "firmware", ignore_errors=True)
    incoming.rename(board_dir / "firmware")
    shutil.copyfile(staged.root / "main.py", board_dir / "main.py")


def _wait_for_boot(lnk: linkmod.Link, port: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            frame = lnk.telemetry.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            raise HostError(f"the emulator on {port} did not reboot within {timeout_s:g} s "
                            "(no boot frame)") from None
        if frame.ftype == protocol.T_BOOT:
            return
        if frame.ftype == linkmod.T_PORT_GONE:
            raise HostError(f"the emulator on {port} went away while rebooting: "
                            f"{frame.payload.decode(errors='replace')}")
