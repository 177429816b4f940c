"""Finding the board: the serial ports here, the likely boards among them, and PORT ``auto``.

A Raspberry Pi Pico running MicroPython is a USB CDC device with vendor id 2E8A
(``/dev/ttyACM0`` on Linux, ``/dev/cu.usbmodem*`` on macOS, ``COMn`` on Windows); an ESP32
dev board talks through a USB-UART bridge (Silicon Labs CP210x, WCH CH340/CH9102, FTDI) or,
on the S2/S3/C3, its own USB (Espressif, 303A), usually ``/dev/ttyUSB0``.
"""

from __future__ import annotations

from typing import NamedTuple

from serial.tools import list_ports

from host.errors import HostError

# USB vendor id -> what a board behind it is; (vendor, product) where the vendor makes others
LIKELY_VIDS = {0x2E8A: "Raspberry Pi (RP2040)", 0x303A: "Espressif (native USB)"}
LIKELY_VID_PIDS = {
    (0x10C4, 0xEA60): "CP210x bridge (ESP32 dev board)",
    (0x1A86, 0x7523): "CH340 bridge (ESP32 dev board)",
    (0x1A86, 0x55D4): "CH9102 bridge (ESP32 dev board)",
    (0x0403, 0x6001): "FTDI FT232 bridge",
    (0x0403, 0x6015): "FTDI FT231X bridge",
}


class Port(NamedTuple):
    device: str
    vid_pid: str  # "2E8A:0005", or "" without USB ids
    product: str
    board: str  # what a likely board is, "" if not one


def ports() -> list[Port]:
    """Every serial port the system lists, likely boards first."""
    found = []
    for info in list_ports.comports():
        vid, pid = info.vid, info.pid
        board = ""
        if vid is not None:
            board = LIKELY_VIDS.get(vid) or LIKELY_VID_PIDS.get((vid, pid or 0), "")
        ids = f"{vid:04X}:{pid or 0:04X}" if vid is not None else ""
        product = info.product or info.description or ""
        found.append(Port(info.device, ids, "" if product == "n/a" else product, board))
    return sorted(found, key=lambda p: (not p.board, p.device))


def describe(found: list[Port]) -> str:
    return ", ".join(f"{p.device}" + (f" ({p.board})" if p.board else "") for p in found)


def resolve(port: str) -> str:
    """``auto`` -> the one likely board's device; any other name is returned as it is."""
    if port != "auto":
        return port
    found = ports()
    boards = [p for p in found if p.board]
    if len(boards) == 1:
        return boards[0].device
    if not boards:
        seen = f" (serial ports here: {describe(found)})" if found else " (no serial port at all)"
        raise HostError(f"port auto: no likely board is attached{seen}: plug it in, or name "
                        "the port; `host ports` lists them")
    raise HostError(f"port auto: {len(boards)} likely boards ({describe(boards)}): name one")
