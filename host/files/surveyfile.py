"""survey.json: what `host survey` found at each speed, and the model files beside it.

::

    {"format": "ebike-tune-survey", "version": 1, "excitation": "...",
     "speeds": [{"setpoint_rpm": 100.0, "operating_rpm": 101.1, "dc_gain": 353.6,
                 "model": "model_100rpm.json", "run": "run_100rpm.csv", ...}, ...]}

`host survey` writes it (its other per-speed fields: operating duty, the DC gain's σ, poles,
zeros, dead time, fits, gate, method); `host tune --schedule` reads the speeds and their
models (file names relative to survey.json's folder) through `read`.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from host.errors import HostError
from host.files.readfile import JSON_MAX_BYTES, loads_json, read_bytes

FORMAT = "ebike-tune-survey"
VERSION = 1


@dataclass(frozen=True)
class Speed:
    """One surveyed speed: the setpoint held (rpm) and its model file's path."""

    setpoint_rpm: float
    model_path: Path


def read(path: str | os.PathLike[str]) -> list[Speed]:
    """The survey's speeds, increasing, each with its model's path (not yet read); HostError
    with one line for a file that is not a survey or names a speed twice or none."""
    data = read_bytes(path, "survey file", JSON_MAX_BYTES)
    try:
        doc = loads_json(data.decode("utf-8"))
    except (ValueError, UnicodeDecodeError) as exc:
        raise HostError(f"survey file {path} is not valid JSON: {exc}") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise HostError(f"survey file {path}: not an {FORMAT} file")
    if doc.get("version") != VERSION:
        raise HostError(f"survey file {path}: format version {doc.get('version')!r} is not "
                        f"supported (want {VERSION})")
    entries = doc.get("speeds")
    if not isinstance(entries, list) or not entries:
        raise HostError(f"survey file {path}: speeds must be a non-empty list")
    folder = Path(path).parent
    speeds = []
    for i, e in enumerate(entries):
        rpm = e.get("setpoint_rpm") if isinstance(e, dict) else None
        model = e.get("model") if isinstance(e, dict) else None
        if (not isinstance(rpm, (int, float)) or isinstance(rpm, bool)
                or not math.isfinite(rpm) or rpm <= 0):
            raise HostError(f"survey file {path}: speeds[{i}].setpoint_rpm must be a number "
                            "> 0")
        if not isinstance(model, str) or not model:
            raise HostError(f"survey file {path}: speeds[{i}].model must name a model file")
        speeds.append(Speed(float(rpm), folder / model))
    speeds.sort(key=lambda s: s.setpoint_rpm)
    rpms = [s.setpoint_rpm for s in speeds]
    if len(set(rpms)) != len(rpms):
        raise HostError(f"survey file {path}: names a speed twice")
    return speeds
