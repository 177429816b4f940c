"""The Board contract as code: what `main.py` and `firmware.app.App` use of a board
(docs/architecture.md, "The firmware application and the board layer").

A `typing.Protocol` for the type check only (tools/typecheck.py checks the sil, rp2 and esp32
boards against it, as hil_sim checks its plants against `Plant`): no board imports this module,
so `host flash` never copies it and it costs a board nothing.
"""

from typing import Protocol


class Board(Protocol):
    """A board: PWM at duty 0 from construction; every method but `run` returns at once."""

    fs_root: str  #: the folder holding the saved gains

    def set_duty_u16(self, duty_u16: int) -> None:
        """The power stage's duty, 0..65535; IRQ-safe, allocation-free."""

    def brake_pressed(self) -> int:
        """1 while the brake lever is pulled, else 0; IRQ-safe, allocation-free."""

    def read_serial(self, buf: bytearray) -> int:
        """Bytes the host sent, into ``buf`` without blocking; how many."""

    def write_serial(self, data: bytes) -> None:
        """Send ``data`` to the host."""

    def run(self, app: object) -> None:
        """Wire the hall edges to ``app.hall_edge``, run ``app.control_step`` every
        ``app.period_us`` and ``app.service`` in the main loop until ``app.quit``."""

    def stop(self) -> None:
        """Duty 0, IRQs and timers off."""
