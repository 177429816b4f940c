"""board.json: what ``host backup`` keeps of a board, so ``host restore`` can put it back.

    {"format": "ebike-tune board backup", "format_version": 1,
     "firmware_version": "0.1.0", "protocol_version": 1, "rate_hz": 200,
     "gains": {"kp_q23": ..., "ki_q23": ..., "kd_q23": ...}, "gains_from": "saved gains",
     "schedule": null or {"by": "setpoint", "points": [{"rpm", "kp_q23", "ki_q23", "kd_q23"}]},
     "config": {<T_CONFIG's fields, in their units>}, "port": ..., "taken": ISO-8601 time}

``host status --json`` prints the same keys (without "format"), so its output restores too.
``schedule`` is the gain table by speed the board ran (gains.json's object; absent or null:
one gain set, as in backups taken before tables), restored in place of the gains.
Only the gains (or the table) can be set over the wire; the limits and failsafe settings are
the firmware's compiled-in Config, recorded so a restore can say when the board's differ.
"""

from __future__ import annotations

import json
import os

from firmware import protocol_host as p
from firmware.config import Config
from firmware.fixedpoint import GAIN_Q, KD_MAX, KI_MAX, KP_MAX
from host.errors import HostError
from host.files import gainsfile
from host.files.atomic import atomic_write_text

FORMAT = "ebike-tune board backup"
FORMAT_VERSION = 1
_GAIN_LIMITS = {"kp_q23": KP_MAX << GAIN_Q, "ki_q23": KI_MAX << GAIN_Q,
                "kd_q23": KD_MAX << GAIN_Q}
MAX_BYTES = 1 << 20


def write(path: str | os.PathLike[str], doc: dict) -> None:
    doc = {"format": FORMAT, "format_version": FORMAT_VERSION, **doc}
    validate(doc, str(path))
    atomic_write_text(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")


def read(path: str) -> dict:
    """A backup (or ``host status --json`` output), validated; HostError naming what is wrong."""
    try:
        with open(path, "rb") as f:
            raw = f.read(MAX_BYTES + 1)
    except OSError as exc:
        raise HostError(f"cannot read board backup {path}: {exc.strerror}") from exc
    if len(raw) > MAX_BYTES:
        raise HostError(f"board backup {path} is larger than {MAX_BYTES} bytes: not a backup")
    try:
        doc = json.loads(raw)
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise HostError(f"board backup {path} is not valid JSON: {exc}") from exc
    validate(doc, path)
    return doc


def validate(doc, path: str) -> None:
    def bad(what: str) -> HostError:
        return HostError(f"board backup {path}: {what}")

    if not isinstance(doc, dict):
        raise bad("not a JSON object")
    if "format" in doc and (doc["format"] != FORMAT or doc.get("format_version") != FORMAT_VERSION):
        raise bad(f"format {doc.get('format')!r} version {doc.get('format_version')!r}, "
                  f"expected {FORMAT!r} version {FORMAT_VERSION}")
    if not isinstance(doc.get("firmware_version"), str):
        raise bad("no firmware_version")
    rate = doc.get("rate_hz")
    if not (isinstance(rate, int) and not isinstance(rate, bool) and 1 <= rate <= 10_000):
        raise bad(f"rate_hz {rate!r} is not a control rate in 1..10000 Hz")
    gains = doc.get("gains")
    if not isinstance(gains, dict):
        raise bad("no gains")
    for key, limit in _GAIN_LIMITS.items():
        v = gains.get(key)
        if not (isinstance(v, int) and not isinstance(v, bool) and 0 <= v < limit):
            raise bad(f"gains.{key} {v!r} is not an integer in 0..{limit - 1}")
    config = doc.get("config")
    if config is not None:
        if not isinstance(config, dict) or set(config) != set(p.CONFIG_FIELDS):
            raise bad("config does not hold the board's settings (" + ", ".join(p.CONFIG_FIELDS)
                      + ")")
        for key, v in config.items():
            if not (isinstance(v, int) and not isinstance(v, bool) and 0 <= v < 1 << 32):
                raise bad(f"config.{key} {v!r} is not a whole number")
    if doc.get("schedule") is not None:
        d_filter_hz = (config or {}).get("d_filter_hz", Config.d_filter_hz)
        try:
            gainsfile.validate_schedule(doc["schedule"], rate, d_filter_hz)
        except HostError as exc:
            raise bad(str(exc)) from exc


def gains_q23(doc: dict) -> tuple[int, int, int]:
    g = doc["gains"]
    return g["kp_q23"], g["ki_q23"], g["kd_q23"]


def table(doc: dict) -> tuple[tuple[int, int, int, int], ...] | None:
    """The backup's gain table as the board takes it (None: it ran one gain set)."""
    return gainsfile.schedule_points(doc.get("schedule"))
