"""Which running emulator serves which pty: so `host flash PORT` can flash an emulated board.

`host sim` publishes one JSON file per emulator in the runtime folder
(``$XDG_RUNTIME_DIR/ebike-tune/``, else ``/tmp/ebike-tune-<uid>/``, mode 0700)::

    {"port": "/dev/pts/7", "board_dir": "/home/u/.cache/ebike-tune/sil-board", "pid": 4242,
     "reboot_signal": "SIGUSR1", "micropython": "/home/u/venv/bin/micropython"}

and removes it on exit.  The entry is all a host tool knows of an emulated board: its flash
is ``board_dir`` (``main.py`` and ``firmware/``, laid out as on a board), ``micropython`` the
interpreter that runs it (which ``.mpy`` it reads).  On SIGUSR1 the emulator power-cycles its
board: the firmware process is killed and booted again from the board folder, which is what
flashing a real board ends with.  A file whose pid is gone is stale: `lookup` removes it.
"""

from __future__ import annotations

import json
import os
import pathlib
import signal
import tempfile
from dataclasses import dataclass

REBOOT_SIGNAL = signal.SIGUSR1


@dataclass(frozen=True)
class Entry:
    port: str
    board_dir: pathlib.Path
    pid: int
    micropython: str = ""  # "": not published

    def reboot(self) -> None:
        """Ask the emulator to power-cycle its board (ProcessLookupError if it is gone)."""
        os.kill(self.pid, REBOOT_SIGNAL)


def runtime_dir() -> pathlib.Path:
    base = os.environ.get("XDG_RUNTIME_DIR")
    folder = (pathlib.Path(base) / "ebike-tune" if base
              else pathlib.Path(tempfile.gettempdir()) / f"ebike-tune-{os.getuid()}")
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    return folder


def _entry_path(port: str) -> pathlib.Path:
    name = os.path.realpath(port).strip("/").replace("/", "_")
    return runtime_dir() / f"{name}.json"


def publish(port: str, board_dir, pid: int | None = None, micropython: str = "") -> pathlib.Path:
    """Announce that this process (or ``pid``) emulates a board on ``port`` in the
    interpreter ``micropython``; the file written."""
    path = _entry_path(port)
    doc = {"port": os.path.realpath(port), "board_dir": str(pathlib.Path(board_dir).resolve()),
           "pid": os.getpid() if pid is None else pid, "reboot_signal": REBOOT_SIGNAL.name,
           "micropython": micropython}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".", suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        json.dump(doc, f)
    os.replace(tmp, path)
    return path


def unpublish(port: str) -> None:
    try:
        _entry_path(port).unlink()
    except FileNotFoundError:
        pass


def lookup(port: str) -> Entry | None:
    """The emulator serving ``port``, or None (no entry, a stale one, or an unreadable one)."""
    path = _entry_path(port)
    try:
        doc = json.loads(path.read_text())
        entry = Entry(doc["port"], pathlib.Path(doc["board_dir"]), int(doc["pid"]),
                      str(doc.get("micropython", "")))
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if entry.port != os.path.realpath(port) or not _alive(entry.pid):
        unpublish(port)
        return None
    return entry


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process: alive, though not ours to signal
    return True
