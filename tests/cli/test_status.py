"""`host status` says what state the board is in when it cannot answer: the MicroPython REPL,
a noisy line (the real firmware on the emulator)."""

from __future__ import annotations

import time

import pytest

from firmware import protocol as p
from host.board import link as linkmod
from host.errors import HostError
from tests.hosttools import one_line_error, run
from tests.peer import Peer


def test_status_after_a_repl_frame_says_the_board_is_in_the_repl():
    with Peer(rate_hz=200) as peer:
        with linkmod.Link(peer.path, heartbeat_s=None) as lnk:
            lnk.request(p.T_REPL)  # one valid frame: the firmware leaves its loop
        r = run("status", peer.path)
    one_line_error(r, f"board on {peer.path} is in the MicroPython REPL",
                   "reset or power-cycle it", f"host flash {peer.path}")


def test_any_command_after_the_banner_says_the_repl_and_sends_nothing_more():
    with Peer(rate_hz=200) as peer:
        with linkmod.Link(peer.path, heartbeat_s=None) as lnk:
            lnk.request(p.T_REPL)
            time.sleep(0.1)  # the banner follows the ACK
            before = len(peer.repl_bytes)
            with pytest.raises(HostError, match="MicroPython REPL"):
                lnk.request(p.T_SET_SETPOINT, (0,))
            after = len(peer.repl_bytes)
    assert after == before  # no frame was typed into the REPL


def test_status_on_a_noisy_line_at_the_right_baud_does_not_blame_the_baud_rate():
    from hil_sim.emulator import Emulator

    with Emulator(seed=4, speed=4.0) as sim:
        sim.wait_until(0.2)
        sim.serial_faults(corrupt_rate=0.5, direction="to_host")  # bit flips, half the bytes
        r = run("status", sim.port)
    one_line_error(r, "does not answer ping", "noisy line?")
    assert "baud rate?" not in r.stderr
