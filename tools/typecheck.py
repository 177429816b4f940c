"""Type-check the firmware against the MicroPython stubs of each port (``make lint``).

The rp2 and esp32 stub packages define the same modules (machine, micropython, ...), so each is
installed in its own folder, ``.tools/stubs-<port>`` (the Makefile does it), and mypy runs once
per port: the control core plus that port's board files; ``boards/sil*.py`` (the emulator's
board) go with both. The stub folder is both mypy's path and its typeshed, so the firmware sees
MicroPython's standard library, not CPython's. Settings: ``[tool.mypy]`` in pyproject.toml.

Only diagnostics in our own files count: the stubs' internal errors are theirs. One known false
positive is dropped by name: the CPython fallback ``def const(x)`` after ``try: from micropython
import const`` differs in signature from the stubs' generic ``const``.

    python -m tools.typecheck [port ...]      # default: every port
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FIRMWARE = ROOT / "firmware"
BOARDS = {"rp2": ["rp2*.py", "serial_port.py", "power_stage.py", "sil*.py"],
          "esp32": ["esp32*.py", "serial_port.py", "power_stage.py", "sil*.py"]}
# the boards each port's run checks against firmware/boards/contract.py's Board protocol
CONTRACT = {"rp2": ("rp2", "sil"), "esp32": ("esp32", "sil")}
DIAGNOSTIC = re.compile(r"^(?P<path>[^:]+):(?P<line>\d+): (?P<kind>error|note|warning): ")
CONST_FALLBACK = "All conditional function variants must have identical signatures"


def files_for(port: str) -> list[Path]:
    core = sorted(FIRMWARE.glob("*.py")) + [FIRMWARE / "boards" / "__init__.py",
                                             FIRMWARE / "boards" / "contract.py"]
    boards = sorted({p for pattern in BOARDS[port] for p in (FIRMWARE / "boards").glob(pattern)})
    return core + boards


def contract_check(port: str) -> Path:
    """A module for mypy alone (written under .mypy_cache) that passes each of the port's
    boards where a `firmware.boards.contract.Board` is wanted: a board missing a method or
    ``fs_root``, or one of the wrong type, is an error there."""
    lines = ["from firmware.boards.contract import Board", ""]
    for board in CONTRACT[port]:
        lines += [f"from firmware.boards.{board} import Board as {board.capitalize()}Board", "",
                  "", f"def {board}_is_a_board(board: {board.capitalize()}Board) -> Board:",
                  "    return board", ""]
    path = ROOT / ".mypy_cache" / f"board_contract_{port}.py"
    path.parent.mkdir(exist_ok=True)
    path.write_text("\n".join(lines))
    return path


def _is_const_fallback(path: str, line: int, message: str) -> bool:
    if CONST_FALLBACK not in message:
        return False
    source = (ROOT / path).read_text().splitlines()
    return source[line - 1].lstrip().startswith("def const(")


def ours(output: str) -> list[str]:
    """The diagnostics about our files (the firmware and the board contract's check), without
    the named false positives."""
    kept: list[str] = []
    dropping = False
    for text in output.splitlines():
        m = DIAGNOSTIC.match(text)
        if m is None:
            continue
        path, line = m["path"], int(m["line"])
        if m["kind"] != "note":
            mine = path.startswith("firmware/") or "board_contract_" in path
            dropping = not mine or _is_const_fallback(path, line, text)
        if not dropping:  # a note belongs to the error before it
            kept.append(text)
    return kept


def check(port: str) -> list[str]:
    stubs = ROOT / ".tools" / f"stubs-{port}"
    if not (stubs / "machine.pyi").exists():
        return [f"typecheck: {stubs.relative_to(ROOT)} is missing: `make lint` installs it"]
    cmd = [sys.executable, "-m", "mypy", "--no-site-packages", "--no-error-summary",
           "--custom-typeshed-dir", str(stubs), "--cache-dir", str(ROOT / ".mypy_cache" / port),
           *(str(p.relative_to(ROOT)) for p in files_for(port)),
           str(contract_check(port).relative_to(ROOT))]
    env = dict(os.environ, MYPYPATH=str(stubs))
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    if done.returncode not in (0, 1):  # 2: mypy itself failed (bad config, crash)
        return [f"typecheck: mypy failed for {port}:", done.stdout + done.stderr]
    return ours(done.stdout)


def main(ports: list[str]) -> int:
    status = 0
    for port in ports or list(BOARDS):
        problems = check(port)
        errors = sum(1 for p in problems if ": note: " not in p)
        print(f"typecheck {port}: {len(files_for(port))} files, {errors} errors")
        for p in problems:
            print(f"  {p}")
        status |= bool(problems)
    return status


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
