"""Heap the firmware needs, in the 64-bit unix port and the 32-bit WebAssembly port (issue 17).

For the ``.py`` sources and for the ``.mpy`` files `host flash` installs (mpy-cross, bytecode
only), bench/mp/ram_boot.py reports inside each interpreter: what each module keeps once
imported, a bound on the import's peak, what ``App(board)`` adds, the heap resident after a boot
with control steps, a telemetry frame, a command round and a gain save, and how much of it is
interned names (qstrs; the interpreter's own count from before the import included). The pool
of names grows in steps, so a module that opens a new one is charged for it: the per-module
figures carry a few hundred bytes of that noise; the totals do not.

Only the unix port enforces its heap size (the WebAssembly port grows its heap on demand: its
``mem_info`` reports a "max new split" of 128 MiB whatever heapsize it is given, and
``gc.mem_free()`` counts that room), so the smallest heap that boots is found there by
bisection: ``micropython -X heapsize=N`` runs the same boot, collector on, until it fits.
"""

from __future__ import annotations

import os
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile

from firmware import protocol_host as p
from firmware.fixedpoint_host import gain_to_q23

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "bench" / "mp" / "ram_boot.py"
WASM_MJS = (ROOT / ".tools/node_modules/@micropython/micropython-webassembly-pyscript"
            / "micropython.mjs")
RUN_WASM = ROOT / "tests" / "mp" / "run_wasm.mjs"
STEPS = 40  # control periods: every command gets its reply, telemetry streams
BISECT_STEP = 1024  # bytes: the resolution of the smallest heap
MODULES = ("firmware", "firmware.fixedpoint", "firmware.ticks", "firmware.version",
           "firmware.protocol", "firmware.hall", "firmware.pid", "firmware.config",
           "firmware.failsafe", "firmware.excite", "firmware.store", "firmware.trial",
           "firmware.app", "firmware.service")  # leaves first


def frames() -> list[bytes]:
    """The host's side of the boot: stream on, new gains, save them, status, ping."""
    gains = (gain_to_q23(0.002), gain_to_q23(0.01), 0)
    cmds = [(p.T_STREAM, (p.STREAM_EXT, 1)), (p.T_SET_GAINS, gains), (p.T_SAVE_GAINS, gains),
            (p.T_STATUS, ()), (p.T_PING, ())]
    return [p.pack_command(t, seq + 1, v) for seq, (t, v) in enumerate(cmds)]


def board_modules(board: str | None) -> tuple[str, ...]:
    """The firmware's modules, leaves first, with a real board's modules after them."""
    if board is None:
        return MODULES
    return MODULES + ("firmware.boards", "firmware.boards.power_stage",
                      "firmware.boards.serial_port", f"firmware.boards.{board}_pins",
                      f"firmware.boards.{board}")


def _code(fs_root: str, board: str | None = None) -> str:
    """ram_boot.py with its inputs, then its phases, each in a top-level run of its own."""
    head = f"_ROOT = {fs_root!r}\n_FRAMES = {frames()!r}\n_STEPS = {STEPS}\n"
    if board is not None:  # the names the board modules import from machine, and no more
        head = "import sys\nsys.path.insert(0, '/stub')\nimport machine\n" + head
    calls = ["begin()"]
    for name in board_modules(board):
        calls += [f"import_module({name!r})", f"kept('module {name}')"]
    calls += ["build_app()", "kept('app')\nrun_steps()", "resident()"]
    return head + SCRIPT.read_text() + "\n#@@toplevel\n".join([""] + calls) + "\n"


def _parse(out: str, board: str | None = None) -> dict:
    found = {}
    for line in out.splitlines():
        if line.startswith("@@ram "):
            key, value = line[6:].rsplit(" ", 1)
            found[key] = int(value)
    if "resident" not in found:
        raise RuntimeError("ram_boot printed no result:\n" + out)
    modules = {name: found["module " + name] for name in board_modules(board)}
    kept = peak = 0
    for name in modules:  # an import needs the modules before it plus all it allocates
        peak = max(peak, kept + found["gross " + name])
        kept += modules[name]
    qstr = dict(re.findall(r"(n_qstr|n_total_bytes)=(\d+)", out))
    return {"resident_bytes": found["resident"], "import_bytes": kept,
            "import_peak_bytes_bound": peak, "app_bytes": found["app"],
            "module_bytes": modules, "qstr_count": int(qstr.get("n_qstr", 0)),
            "qstr_bytes": int(qstr.get("n_total_bytes", 0))}


def staged(dest: pathlib.Path, board: str = "sil", mpy: bool = True) -> pathlib.Path:
    """The firmware package as `host flash` installs it (.mpy: bytecode, the same on any port)."""
    from host.board import flash

    flash.stage(board, dest, mpy=mpy)
    return dest


def _micropython() -> str:
    exe = shutil.which("micropython", path=str(pathlib.Path(sys.executable).parent))
    if exe is None:
        raise RuntimeError("no micropython executable next to " + sys.executable)
    return exe


def _unix_run(code: str, lib: pathlib.Path, heap: int) -> subprocess.CompletedProcess:
    env = dict(os.environ, MICROPYPATH=str(lib))
    return subprocess.run([_micropython(), "-X", f"heapsize={heap}", "-c", code], env=env,
                          cwd=lib, capture_output=True, text=True, timeout=120)  # cwd: on the path


def _unix(lib: pathlib.Path, tmp: pathlib.Path) -> dict:
    root = tempfile.mkdtemp(dir=tmp)
    proc = _unix_run(_code(root), lib, 8 * 1024 * 1024)
    if proc.returncode != 0:
        raise RuntimeError("ram_boot failed in the unix port:\n" + proc.stdout + proc.stderr)
    out = _parse(proc.stdout)
    out["smallest_heap_bytes"] = smallest_heap(lib, tmp)
    return out


def boot_fits(lib: pathlib.Path, heap: int, tmp: pathlib.Path) -> bool:
    """Whether the boot runs in the unix port with `heap` bytes (MemoryError: it does not)."""
    root = pathlib.Path(tempfile.mkdtemp(dir=tmp))
    code = _code(str(root)).replace("gc.disable()", "pass")  # the collector on, as on a board
    proc = _unix_run(code, lib, heap)
    if proc.returncode == 0 and "@@ram resident" in proc.stdout:
        return True
    if "MemoryError" in proc.stderr + proc.stdout:
        return False
    raise RuntimeError(f"ram_boot failed with heap {heap}:\n{proc.stdout}{proc.stderr}")


def smallest_heap(lib: pathlib.Path, tmp: pathlib.Path) -> int:
    """The smallest heap (to BISECT_STEP) the boot fits in, in the unix port."""
    lo, hi = 8 * 1024, 512 * 1024  # lo fails, hi fits
    if not boot_fits(lib, hi, tmp):
        raise RuntimeError(f"the boot does not fit in {hi} bytes")
    while hi - lo > BISECT_STEP:
        mid = (lo + hi) // 2 // BISECT_STEP * BISECT_STEP
        if boot_fits(lib, mid, tmp):
            hi = mid
        else:
            lo = mid
    return hi


def boot_wasm(lib: pathlib.Path, board: str | None = None) -> dict:
    """ram_boot in the 32-bit port; with ``board``, that board's modules imported too, over a
    stub ``machine`` that only names what they import (their hardware is not built)."""
    node = shutil.which("node")
    if node is None or not WASM_MJS.exists():
        return {"skipped": "node or the WebAssembly port is missing (make setup installs it)"}
    code = "import os\nos.mkdir('/flash')\n" + _code("/flash", board)
    mounts = [f"{lib / 'firmware'}:/firmware"]
    if board is not None:  # lib is a staged folder: the stub goes beside its firmware/
        (lib / "stub").mkdir(exist_ok=True)
        (lib / "stub" / "machine.py").write_text("Pin = PWM = UART = WDT = Timer = None\n")
        mounts.append(f"{lib / 'stub'}:/stub")
    proc = subprocess.run([node, str(RUN_WASM), str(WASM_MJS), str(8 * 1024 * 1024), *mounts],
                          input=code, capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise RuntimeError("ram_boot failed in the WebAssembly port:\n" + proc.stdout
                           + proc.stderr)
    return _parse(proc.stdout, board)


def wasm_heap_limit() -> dict:
    """Whether the WebAssembly port keeps to the heapsize it is given: 64 KiB, then 1 MiB."""
    node = shutil.which("node")
    if node is None or not WASM_MJS.exists():
        return {"skipped": "node or the WebAssembly port is missing"}
    code = ("import gc, micropython\nb = bytearray(1 << 20)\nprint('@@ram alloc', len(b))\n"
            "micropython.mem_info()\n")
    proc = subprocess.run([node, str(RUN_WASM), str(WASM_MJS), str(64 * 1024)], input=code,
                          capture_output=True, text=True, timeout=60)
    split = re.search(r"max new split: (\d+)", proc.stdout)
    return {"heapsize_given_bytes": 64 * 1024,
            "allocated_1mib_beyond_it": "@@ram alloc" in proc.stdout,
            "max_new_split_bytes": int(split.group(1)) if split else None}


def run() -> dict:
    results: dict = {}
    with tempfile.TemporaryDirectory(prefix="ebt-ram-") as tmpdir:
        tmp = pathlib.Path(tmpdir)
        libs = {"py": ROOT, "mpy": staged(tmp / "mpy")}
        for kind, lib in libs.items():
            results[f"mpy64_unix_{kind}"] = _unix(lib, tmp)
            results[f"mpy32_wasm_{kind}"] = boot_wasm(lib)
        for board in ("rp2", "esp32"):  # the budget of a real board: its modules too
            for kind in ("py", "mpy"):
                lib = staged(tmp / f"{board}-{kind}", board, kind == "mpy")
                results[f"mpy32_wasm_{kind}_{board}"] = boot_wasm(lib, board)
    results["wasm_heapsize_enforced"] = wasm_heap_limit()
    return results
