# Frozen-module manifest: the firmware built into your own MicroPython image.
#
# Frozen bytecode runs from flash: the modules cost the heap only their objects, not their
# code or strings (docs/firmware.md, "RAM", has the numbers). In the manifest your build uses
# (FROZEN_MANIFEST=..., or MICROPY_FROZEN_MANIFEST in a CMake board such as rp2 and esp32):
#
#     include("$(PORT_DIR)/boards/manifest.py")
#     include("/path/to/ebike-tune/firmware/manifest.py", board="rp2")  # or board="esp32"
#
# then put only firmware/main.py on the board, as /main.py, and no /firmware folder: modules on
# the file system come first on sys.path and would shadow the frozen ones (`host flash`
# installs them, so do not use it on a frozen image). The pins (boards/<board>_pins.py) are
# frozen too: edit them before building. The files are those `host flash` copies
# (host/board/flash.py board_sources; tests/test_ram.py checks the two agree).
#
# Executed by MicroPython's tools/manifestfile.py, which defines options and package.

options.defaults(board="rp2")  # type: ignore[name-defined]  # noqa: F821
_board = options.board  # type: ignore[name-defined]  # noqa: F821

_CORE = ("__init__.py", "app.py", "config.py", "excite.py", "failsafe.py", "fixedpoint.py",
         "hall.py", "pid.py", "protocol.py", "schedule.py", "service.py", "store.py", "table.py",
         "ticks.py", "trial.py", "version.py")
_BOARD = {
    "rp2": ("rp2.py", "rp2_pins.py", "power_stage.py", "serial_port.py"),
    "esp32": ("esp32.py", "esp32_pins.py", "power_stage.py", "serial_port.py"),
}

_files = [*_CORE, "boards/__init__.py", *("boards/" + name for name in _BOARD[_board])]
package("firmware", files=_files, base_path="..")  # type: ignore[name-defined]  # noqa: F821
