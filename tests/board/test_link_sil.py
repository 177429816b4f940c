"""host.board.link against the real firmware on the emulator: a reply that comes after its request
gave up is dropped, and cannot answer the command that reuses its seq 256 commands later."""

from __future__ import annotations

import pytest

from firmware import protocol as p
from firmware.config import Config
from firmware.fixedpoint import RPM_ONE
from hil_sim.emulator import Emulator
from host.board.link import Link
from host.errors import NoAnswer, Refused


def test_a_late_reply_from_the_firmware_does_not_answer_a_later_command():
    sim = Emulator(seed=6, speed=4.0).open()  # not stepping yet: the board is "slow"
    try:
        with Link(sim.port, retries=1, heartbeat_s=None) as lnk:
            with pytest.raises(NoAnswer):
                lnk.request(p.T_SET_SETPOINT, (0,))  # accepted, but answered too late
            sim.run_for(0.05)  # now the firmware reads it and ACKs; nobody waits
            sim.start()
            sim.wait_until(sim.t_s + 0.5)
            for _ in range(255):  # the seq comes round
                lnk.request(p.T_PING)
            too_fast = (Config().setpoint_max_rpm + 10) * RPM_ONE
            with pytest.raises(Refused, match="refused set_setpoint: value out of range"):
                lnk.request(p.T_SET_SETPOINT, (too_fast,))
            assert lnk.late_replies == 1
    finally:
        sim.close()
