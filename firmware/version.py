"""The firmware version: the one definition (the ping, status and boot replies carry it)."""

from firmware.fixedpoint import const

MAJOR = const(0)
MINOR = const(1)
PATCH = const(0)
