"""gains.json: the tuned gains, the firmware's integers for them, and how every method scored.

    {"format": "ebike-tune-gains", "version": 1,
     "kp": duty/rpm, "ki": duty/(rpm s), "kd": duty s/rpm,  "kp_q23", "ki_q23", "kd_q23",
     "method", "rate_hz", "d_filter_hz", "duty_max_pct", "duty_slew_pct_per_s",
     "objective": {"name", "horizon_s", "setpoint_rpm", "units"},
     "model_sha256",
     "methods": {name: {"kp", "ki", "kd", "rise_time_s", "settling_time_s",
                        "overshoot_percent", "steady_state_error", "itae", "iae",
                        "peak_duty", "gain_margin_db", "phase_margin_deg",
                        "ms", "hill_iae_rpm_s", "hill_max_dev_rpm", "hill_recovery_s",
                        "duty_noise"}},
     "schedule": {"by": "setpoint", "points": [{"rpm", "kp_q23", "ki_q23", "kd_q23"}, ...]}}

The q23 integers are what the board runs; ``kp``/``ki``/``kd`` are exactly ``q23 / 2**23``.
``rate_hz`` ... ``duty_slew_pct_per_s`` are the loop they were tuned on, in the units of
`firmware.config.Config` (the duty limit and slew are absent, None, in files written before the
tuner modelled them).  Times never reached are null.  Margins are numbers, or the strings
"inf" (no crossover) and "-inf" (the closed loop is unstable: no margin means anything);
null is a margin not recorded (files written before this distinction, where null stood for
both infinities), which `host push` refuses unless forced.  The ride's figures (`RIDE_FIELDS`:
peak sensitivity, the hill's IAE in rpm s, peak deviation in rpm and recovery time, the duty
noise std) are in every method's row of a file written by `host tune` since the ride
objective; older files lack them, and they are optional on read.  ``ms`` is "inf" where the
loop is unstable; a hill figure is null where it was not computed (a paper step to a speed
the loop cannot hold on the hill) or never reached (recovery), a duty noise where unbounded.
``objective`` holds, beside the required fields, what `host tune` scored by: the step's start,
the hill, the noise, the delays and the hard limits it chose under (``max_ms``,
``min_gain_margin_db``, ``min_phase_margin_deg``, ``max_duty_noise``: numbers > 0 when present).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

from firmware.config import Config as FirmwareConfig
from firmware.config import duty_limits_q27
from firmware.failsafe import Failsafe
from firmware.fixedpoint import DUTY_ONE, GAIN_Q, RPM_MAX_Q4
from firmware.fixedpoint_host import gain_to_q23, rpm_to_q4
from firmware.pid import coefficients, filter_tf_us, period_us
from firmware.schedule import check as check_table
from host.errors import HostError
from host.files.atomic import atomic_write_text
from host.files.readfile import JSON_MAX_BYTES, loads_json, read_bytes

FORMAT = "ebike-tune-gains"
VERSION = 1
METHOD_FIELDS = ("kp", "ki", "kd", "rise_time_s", "settling_time_s", "overshoot_percent",
                 "steady_state_error", "itae", "iae", "peak_duty", "gain_margin_db",
                 "phase_margin_deg")
RIDE_FIELDS = ("ms", "hill_iae_rpm_s", "hill_max_dev_rpm", "hill_recovery_s", "duty_noise")
_NULLABLE = ("rise_time_s", "settling_time_s") + RIDE_FIELDS[1:]
MARGIN_FIELDS = ("gain_margin_db", "phase_margin_deg")
_INFINITE_OK = MARGIN_FIELDS + ("ms",)
_INFINITIES = {"inf": math.inf, "-inf": -math.inf}
_DUTY_FIELDS = ("duty_max_pct", "duty_slew_pct_per_s")
_OBJECTIVE_FIELDS = ("name", "horizon_s", "setpoint_rpm", "units")
_LIMIT_FIELDS = ("max_ms", "min_gain_margin_db", "min_phase_margin_deg", "max_duty_noise")
SCHEDULE_BY = ("setpoint",)
_POINT_FIELDS = ("rpm", "kp_q23", "ki_q23", "kd_q23")
POINTS_MIN, POINTS_MAX = 2, 8


@dataclass(frozen=True)
class Gains:
    """The contents of gains.json (see the module docstring)."""

    kp_q23: int
    ki_q23: int
    kd_q23: int
    method: str
    rate_hz: int
    d_filter_hz: int
    objective: dict
    model_sha256: str
    methods: dict = field(default_factory=dict)
    duty_max_pct: int | None = FirmwareConfig.duty_max_pct
    duty_slew_pct_per_s: int | None = FirmwareConfig.duty_slew_pct_per_s
    schedule: dict | None = None

    @property
    def kp(self) -> float:
        return self.kp_q23 / (1 << GAIN_Q)

    @property
    def ki(self) -> float:
        return self.ki_q23 / (1 << GAIN_Q)

    @property
    def kd(self) -> float:
        return self.kd_q23 / (1 << GAIN_Q)

    def to_json(self) -> dict:
        """The document; the duty limit and slew, and the schedule, are left out where not
        recorded (None)."""
        doc = self._doc()
        if self.schedule is not None:
            doc["schedule"] = self.schedule
        return {k: v for k, v in doc.items() if v is not None or k not in _DUTY_FIELDS}

    def _doc(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "kp": self.kp, "ki": self.ki,
                "kd": self.kd, "kp_q23": self.kp_q23, "ki_q23": self.ki_q23,
                "kd_q23": self.kd_q23, "method": self.method, "rate_hz": self.rate_hz,
                "d_filter_hz": self.d_filter_hz, "duty_max_pct": self.duty_max_pct,
                "duty_slew_pct_per_s": self.duty_slew_pct_per_s, "objective": self.objective,
                "model_sha256": self.model_sha256,
                "methods": {k: {f: _to_json(f, v[f]) for f in METHOD_FIELDS + RIDE_FIELDS
                                if f in v}
                            for k, v in self.methods.items()}}


def _to_json(key: str, x):
    """A method's figure as JSON: a margin's infinities as "inf"/"-inf", NaN or None as
    null (a margin not recorded); other figures null where not finite (never reached)."""
    if x is None or math.isnan(x):
        return None
    if math.isfinite(x):
        return float(x)
    return ("inf" if x > 0 else "-inf") if key in _INFINITE_OK else None


def _margins_from_json(row: dict) -> dict:
    """A validated method row with its margins as floats (+-inf) or None (not recorded)."""
    return {**row, **{k: _INFINITIES.get(row[k], row[k]) for k in _INFINITE_OK if k in row}}


def write(path: str | os.PathLike[str], gains: Gains) -> None:
    """Validate and write ``gains`` atomically."""
    doc = gains.to_json()
    _validate(doc)
    atomic_write_text(path, json.dumps(doc, indent=2, allow_nan=False) + "\n")


def read(path: str | os.PathLike[str]) -> Gains:
    """Read and validate gains.json; HostError with a one-line reason for anything wrong."""
    data = read_bytes(path, "gains file", JSON_MAX_BYTES)
    try:
        doc = loads_json(data.decode("utf-8"), parse_constant=_reject_constant)
    except (ValueError, UnicodeDecodeError) as exc:
        raise HostError(f"gains file {path} is not valid JSON: {exc}") from exc
    try:
        _validate(doc)
    except HostError as exc:
        raise HostError(f"gains file {path}: {exc}") from exc
    methods = {name: _margins_from_json(row) for name, row in doc["methods"].items()}
    return Gains(doc["kp_q23"], doc["ki_q23"], doc["kd_q23"], doc["method"], doc["rate_hz"],
                 doc["d_filter_hz"], doc["objective"], doc["model_sha256"], methods,
                 doc.get("duty_max_pct"), doc.get("duty_slew_pct_per_s"), doc.get("schedule"))


def table(gains: Gains) -> tuple[tuple[int, int, int, int], ...] | None:
    """The schedule's points as the board takes them, ``(rpm_q4, kp_q23, ki_q23, kd_q23)``
    (`firmware.schedule`), or None for a file without one."""
    return schedule_points(gains.schedule)


def schedule_points(schedule: dict | None) -> tuple[tuple[int, int, int, int], ...] | None:
    """A validated ``schedule`` object's points as the board takes them (None: no schedule);
    gains.json's and a board backup's are the same object."""
    if schedule is None:
        return None
    return tuple((rpm_to_q4(pt["rpm"]), pt["kp_q23"], pt["ki_q23"], pt["kd_q23"])
                 for pt in schedule["points"])


def _reject_constant(name: str):
    raise ValueError(f"{name} is not a number JSON allows")


def _validate(doc) -> None:
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise HostError(f"not an {FORMAT} file")
    if doc.get("version") != VERSION:
        raise HostError(f"format version {doc.get('version')!r} is not supported (want 1)")
    for key in ("kp_q23", "ki_q23", "kd_q23", "rate_hz", "d_filter_hz"):
        if not _is_int(doc.get(key)):
            raise HostError(f"{key} must be an integer")
    try:
        filter_tf_us(doc["d_filter_hz"])
        coefficients(doc["kp_q23"], doc["ki_q23"], doc["kd_q23"], doc["rate_hz"],
                     doc["d_filter_hz"])
    except ValueError as exc:
        raise HostError(f"the firmware would refuse these gains: {exc}") from exc
    _validate_duty(doc)
    for key in ("kp", "ki", "kd"):
        if not _is_number(doc.get(key)) or doc[key] != doc[f"{key}_q23"] / (1 << GAIN_Q):
            raise HostError(f"{key} must equal {key}_q23 / 2**23")
    for key in ("method", "model_sha256"):
        if not isinstance(doc.get(key), str) or not doc[key]:
            raise HostError(f"{key} must be a non-empty string")
    _validate_objective(doc.get("objective"))
    methods = doc.get("methods")
    if not isinstance(methods, dict) or doc["method"] not in methods:
        raise HostError("methods must be an object holding the chosen method")
    for name, row in methods.items():
        _validate_method(name, row)
    if "schedule" in doc:
        validate_schedule(doc["schedule"], doc["rate_hz"], doc["d_filter_hz"])


def validate_schedule(sched, rate_hz: int, d_filter_hz: int) -> None:
    """HostError naming what is wrong with a ``schedule`` object (the firmware's checks)."""
    if not isinstance(sched, dict) or sched.get("by") not in SCHEDULE_BY:
        by = " or ".join(f'"{b}"' for b in SCHEDULE_BY)
        raise HostError(f'schedule must be an object with "by": {by}')
    points = sched.get("points")
    if not isinstance(points, list) or not POINTS_MIN <= len(points) <= POINTS_MAX:
        raise HostError(f"schedule points must be a list of {POINTS_MIN} to {POINTS_MAX} points")
    for i, pt in enumerate(points):
        if not isinstance(pt, dict) or any(k not in pt for k in _POINT_FIELDS):
            raise HostError(f"schedule point {i} must hold {', '.join(_POINT_FIELDS)}")
        if not _is_number(pt["rpm"]) or not 0 <= pt["rpm"] < (RPM_MAX_Q4 + 1) / 16:
            raise HostError(f"schedule point {i}: rpm must be a number from 0 to below 2048")
        for key in _POINT_FIELDS[1:]:
            if not _is_int(pt[key]):
                raise HostError(f"schedule point {i}: {key} must be an integer")
    bad = check_table([(rpm_to_q4(pt["rpm"]), pt["kp_q23"], pt["ki_q23"], pt["kd_q23"])
                       for pt in points], rate_hz, d_filter_hz)
    if bad is not None:
        i, f = bad
        if f == 0:
            raise HostError(f"schedule point {i}: rpm {points[i]['rpm']} is not above the "
                            f"point before it (rounded to 1/16 rpm)")
        key = _POINT_FIELDS[f]
        raise HostError(f"schedule point {i}: the firmware would refuse {key} "
                        f"{points[i][key]} at {rate_hz} Hz and a {d_filter_hz} Hz filter")


def _validate_objective(obj) -> None:
    if not isinstance(obj, dict) or any(k not in obj for k in _OBJECTIVE_FIELDS):
        raise HostError(f"objective must hold {', '.join(_OBJECTIVE_FIELDS)}")
    if not isinstance(obj["name"], str) or not isinstance(obj["units"], str):
        raise HostError("objective name and units must be strings")
    for key in ("horizon_s", "setpoint_rpm"):
        if not _is_number(obj[key]) or obj[key] <= 0:
            raise HostError(f"objective {key} must be a finite number > 0")
    for key in _LIMIT_FIELDS:  # optional: files from before a limit was recorded lack it
        if key in obj and (not _is_number(obj[key]) or obj[key] <= 0):
            raise HostError(f"objective {key} (a hard limit) must be a finite number > 0")


def _validate_duty(doc) -> None:
    """The duty limit and slew: both or neither (an older file), as the firmware takes them."""
    present = [key in doc for key in _DUTY_FIELDS]
    if not any(present):
        return
    if not all(present) or not all(_is_int(doc[key]) for key in _DUTY_FIELDS):
        raise HostError(f"{' and '.join(_DUTY_FIELDS)} must both be integers")
    try:
        duty_max, slew = duty_limits_q27(doc["duty_max_pct"], doc["duty_slew_pct_per_s"],
                                         doc["rate_hz"])
        Failsafe(period_us(doc["rate_hz"]), duty_max, slew, overspeed_q4=RPM_MAX_Q4,
                 release_q4=RPM_MAX_Q4, stall_duty_q27=DUTY_ONE, stall_steps=1, comm_steps=1)
    except ValueError as exc:
        raise HostError(f"the firmware would refuse this duty limit or slew: {exc}") from exc


def _validate_method(name: str, row) -> None:
    if not isinstance(row, dict):
        raise HostError(f"method {name!r} must be an object")
    for key in METHOD_FIELDS:
        value = row.get(key)
        if key in row and ((value is None and key in _NULLABLE + MARGIN_FIELDS)
                           or (key in MARGIN_FIELDS and isinstance(value, str)
                               and value in _INFINITIES)):
            continue
        if not _is_number(value):
            what = 'a finite number, "inf" or "-inf"' if key in MARGIN_FIELDS else (
                "a finite number")
            raise HostError(f"method {name!r}: {key} must be {what}")
    for key in RIDE_FIELDS:  # optional: files from before the ride objective lack them
        if key not in row:
            continue
        value = row[key]
        if (value is None and key in _NULLABLE) or (key == "ms" and value == "inf"):
            continue
        if not _is_number(value) or value < 0:
            raise HostError(f"method {name!r}: {key} must be a finite number >= 0"
                            + (' or "inf"' if key == "ms" else ""))


def _is_int(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool)


def _is_number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def choose(gains: Gains, method: str | None) -> tuple[str, tuple[int, int, int]]:
    """(method name, its q23 gains); the file's own q23 values for its chosen method."""
    name = gains.method if method is None else method
    if name not in gains.methods:
        raise HostError(f"gains file has no method {name!r} (have: {', '.join(gains.methods)})")
    if name == gains.method:
        q23 = (gains.kp_q23, gains.ki_q23, gains.kd_q23)
    else:
        row = gains.methods[name]
        q23 = tuple(gain_to_q23(row[k]) for k in ("kp", "ki", "kd"))
    try:
        coefficients(*q23, gains.rate_hz, gains.d_filter_hz)
    except ValueError as exc:
        raise HostError(f"method {name!r}: the firmware would refuse these gains: {exc}") from exc
    return name, q23
