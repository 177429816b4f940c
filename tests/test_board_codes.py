"""The board's private wire values are the host's (issue 17).

The firmware keeps codes it sends but never names across modules as private constants
(`_T_ACK = const(0x10)`: the MicroPython compiler inlines them, so they cost the board's heap no
name); `firmware/protocol_host.py` names them for the host. In CPython the private constants are
plain module attributes, so each is compared here with the host's name of the same value.
"""

from __future__ import annotations

import importlib

import pytest

from firmware import protocol_host

BOARD_MODULES = ("firmware.protocol", "firmware.app", "firmware.trial", "firmware.excite")
# the names a module must keep private for the board and the host must have: the check below
# cannot pass by finding none
EXPECTED = {
    "firmware.protocol": {"T_ACK", "T_NAK", "T_TELEM", "T_TELEM_EXT", "E_BAD_CRC", "E_BAD_LENGTH",
                          "E_UNKNOWN_TYPE", "E_WRONG_VERSION", "FAULT_OTHER", "MAX_PAYLOAD"},
    "firmware.app": {"MODE_IDLE", "MODE_SPEED", "MODE_EXCITE", "MODE_RELAY", "MODE_ESTOP"},
    "firmware.trial": {"TRIAL_NONE", "TRIAL_RUNNING", "TRIAL_KEPT", "TRIAL_REVERTED", "R_NONE",
                       "R_TIMEOUT", "R_OSCILLATION", "R_GROWING", "R_CHATTER", "R_EXCURSION",
                       "R_FAULT", "R_SILENCE", "R_STOPPED", "R_HOST"},
    "firmware.excite": {"RELAY_IDLE", "RELAY_RUNNING", "RELAY_DONE", "RELAY_ABORT_OVERSPEED",
                        "RELAY_ABORT_TIMEOUT", "RELAY_ABORT_AMPLITUDE"},
}


def _private_codes(module) -> dict[str, int]:
    return {name[1:]: value for name, value in vars(module).items()
            if name.startswith("_") and not name.startswith("__") and isinstance(value, int)
            and hasattr(protocol_host, name[1:])}


@pytest.mark.parametrize("name", BOARD_MODULES)
def test_each_private_board_code_has_the_hosts_value(name):
    codes = _private_codes(importlib.import_module(name))
    assert EXPECTED[name] <= set(codes), EXPECTED[name] - set(codes)
    for code, value in codes.items():
        assert getattr(protocol_host, code) == value, code


@pytest.mark.parametrize("name", BOARD_MODULES)
def test_no_board_module_exports_what_the_host_names(name):
    """A public copy on the board would cost a name in its heap and be a second definition."""
    module = importlib.import_module(name)
    assert not [code for code in EXPECTED[name] if code in vars(module)]


def test_the_float_conversions_and_the_relay_estimate_are_host_only():
    """They run on the host alone; on the board they cost names and code (issue 17)."""
    from firmware import excite, fixedpoint, fixedpoint_host

    floats = ("rpm_to_q4", "q4_to_rpm", "gain_to_q23", "q23_to_gain", "duty_to_q27", "q27_to_duty")
    assert not [name for name in floats if hasattr(fixedpoint, name)]
    assert all(callable(getattr(fixedpoint_host, name)) for name in floats)
    assert not [name for name in ("describing_ku", "relay_ultimate") if hasattr(excite, name)]
    assert fixedpoint_host.gain_to_q23(0.5) == 1 << 22 and fixedpoint_host.rpm_to_q4(1.5) == 24
