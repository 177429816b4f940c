"""model.json: the one definition of the identified model's file format.

::

    {"format": "ebike-tune-model", "version": 2,
     "num": [8.86, 0.9537], "den": [1.0, 1.069, 5.199, 0.5215],   # powers of s, highest first
     "dead_time_s": 0.02,                  # rpm(t) = rpm0 + G(s) (duty(t - dead_time) - duty0)
     "sample_rate_hz": 200.0,
     "input": {"name": "duty", "unit": "1"}, "output": {"name": "rpm", "unit": "rpm"},
     "operating_point": {"duty": 0.5, "rpm": 0.91},   # rpm = rpm0 + G(s) (duty - duty0)
     "fit_percent": {"estimation": 99.0, "validation": 98.9},
     "dc_gain": 1.83, "poles": [[re, im], ...], "zeros": [[re, im], ...],
     "uncertainty": {"num_std": [...], "den_std": [...], "dc_gain_std": ...} or null,
     "gate": {"passed": false, "failures": [{"check": "fit", "reason": "..."}]} or null,
     "source": {...}}

Poles, zeros and the DC gain are derived from num/den and stored for readers; reading checks
that they agree.  Version 1 files (no ``dead_time_s``, no ``gate``) read as dead time 0 and a
gate not checked; a version 2 file is refused by a version-1 host, which would ignore its dead
time.  Every number is checked against the plausible ranges below, on reading and on writing.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

from host.errors import HostError
from host.files.atomic import atomic_write_text
from host.files.readfile import JSON_MAX_BYTES, loads_json, read_bytes
from host.transfer import PolesZeros

FORMAT = "ebike-tune-model"
VERSION = 2
READS = (1, 2)

# the plausible range of each number (inclusive); outside it a file is refused, not clipped
SAMPLE_RATE_HZ = (0.1, 100_000.0)  # a log's frame rate
DUTY_RANGE = (0.0, 1.0)  # the operating point's duty, a fraction
RPM_ABS_MAX = 100_000.0  # the operating point's rpm
DEAD_TIME_MAX_S = 10.0
COEFF_ABS_MAX = 1e30  # each coefficient of num and den
ROOT_ABS_MAX = 1e8  # each pole and zero, rad/s
FIT_MAX_PERCENT = 100.0


@dataclass(frozen=True)
class Model(PolesZeros):
    """An identified duty -> rpm transfer function and how well it fits.

    ``num``/``den`` are coefficients of s, highest power first, ``den[0] == 1``; time in s.
    """

    num: tuple[float, ...]
    den: tuple[float, ...]
    sample_rate_hz: float
    operating_point_duty: float
    operating_point_rpm: float
    fit_estimation_percent: float
    fit_validation_percent: float
    num_std: tuple[float, ...] | None = None
    den_std: tuple[float, ...] | None = None
    dc_gain_std: float | None = None
    source: dict = field(default_factory=dict)
    dead_time_s: float = 0.0  #: the input's delay, s: rpm(t) responds to duty(t - dead_time_s)
    #: the fit gate's failed checks, (check, reason) pairs; () when it passed
    gate_failures: tuple[tuple[str, str], ...] = ()
    gate_checked: bool = True  #: False for a version-1 file, which has no gate

    @property
    def dc_gain(self) -> float | None:
        """rpm per unit duty; None for a pole at the origin."""
        return self.num[-1] / self.den[-1] if self.den[-1] != 0 else None


def gate_refusal(model: Model, path: str | os.PathLike[str]) -> str | None:
    """Why `host tune` should not tune ``model`` read from ``path`` (its fit gate failed),
    in one line; None when it passed or was never checked (a version-1 file)."""
    if not model.gate_failures:
        return None
    reasons = "; ".join(f"{check}: {reason}" for check, reason in model.gate_failures)
    return f"{path}: the model failed host identify's fit gate ({reasons})"


def to_dict(model: Model) -> dict:
    uncertainty = None
    if model.num_std is not None:
        uncertainty = {"num_std": list(model.num_std), "den_std": list(model.den_std or ()),
                       "dc_gain_std": model.dc_gain_std}
    return {
        "format": FORMAT, "version": VERSION,
        "num": list(model.num), "den": list(model.den),
        "sample_rate_hz": model.sample_rate_hz,
        "input": {"name": "duty", "unit": "1"}, "output": {"name": "rpm", "unit": "rpm"},
        "operating_point": {"duty": model.operating_point_duty, "rpm": model.operating_point_rpm},
        "fit_percent": {"estimation": model.fit_estimation_percent,
                        "validation": model.fit_validation_percent},
        "dc_gain": model.dc_gain,
        "poles": _pairs(model.poles), "zeros": _pairs(model.zeros),
        "uncertainty": uncertainty,
        "dead_time_s": model.dead_time_s,
        "gate": None if not model.gate_checked else {
            "passed": not model.gate_failures,
            "failures": [{"check": c, "reason": r} for c, r in model.gate_failures]},
        "source": model.source,
    }


def check(model: Model) -> None:
    """ValueError naming the field if ``model`` is one `read_model` would refuse."""
    from_dict(to_dict(model))
    json.dumps(to_dict(model), allow_nan=False)


def write_model(path: str | os.PathLike[str], model: Model) -> None:
    """Write model.json atomically (a reader sees the old file or the new, never half); a model
    this module would refuse to read is refused here, with the same one line."""
    try:
        check(model)
    except ValueError as exc:
        raise HostError(f"{path}: not written: {exc}") from None
    text = json.dumps(to_dict(model), indent=2, allow_nan=False) + "\n"
    try:
        atomic_write_text(path, text)
    except OSError as exc:
        raise HostError(f"cannot write model {path}: {exc.strerror}") from exc


def read_model(path: str | os.PathLike[str]) -> Model:
    """Read and validate model.json; anything malformed raises HostError with one line."""
    data = read_bytes(path, "model", JSON_MAX_BYTES)
    if not data.strip():
        raise HostError(f"{path}: empty file, not a model")
    try:
        doc = loads_json(data.decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError:
        raise HostError(f"{path}: binary data, not a model.json") from None
    except json.JSONDecodeError as exc:
        raise HostError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except ValueError as exc:
        raise HostError(f"{path}: {exc}") from None
    try:
        return from_dict(doc)
    except _Invalid as exc:
        raise HostError(f"{path}: {exc}") from None


class _Invalid(ValueError):
    pass


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a finite number")


def from_dict(doc: object) -> Model:
    """Validate a parsed model.json; raises ``_Invalid`` (a ValueError) naming the problem."""
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise _Invalid(f"not an {FORMAT} file")
    version = doc.get("version")
    if type(version) is not int or version not in READS:
        raise _Invalid(f"model version {version!r}, this host reads "
                       f"{' and '.join(map(str, READS))}")
    num = _numbers(doc, "num", (-COEFF_ABS_MAX, COEFF_ABS_MAX))
    den = _numbers(doc, "den", (-COEFF_ABS_MAX, COEFF_ABS_MAX))
    if len(den) < 2 or len(num) < 1 or len(num) >= len(den):
        raise _Invalid(f"need 1 <= len(num) < len(den), got {len(num)} and {len(den)}")
    if den[0] != 1.0:
        raise _Invalid(f"den is not monic (den[0] = {den[0]})")
    rate = _number(doc, "sample_rate_hz", limits=SAMPLE_RATE_HZ, unit=" Hz")
    _check_signal(doc, "input", "duty", "1")
    _check_signal(doc, "output", "rpm", "rpm")
    op, fit = _object(doc, "operating_point"), _object(doc, "fit_percent")
    fit_limits = (-math.inf, FIT_MAX_PERCENT)
    model = Model(num=num, den=den, sample_rate_hz=rate,
                  operating_point_duty=_number(op, "duty", "operating_point.", DUTY_RANGE),
                  operating_point_rpm=_number(op, "rpm", "operating_point.",
                                              (-RPM_ABS_MAX, RPM_ABS_MAX), " rpm"),
                  fit_estimation_percent=_number(fit, "estimation", "fit_percent.", fit_limits),
                  fit_validation_percent=_number(fit, "validation", "fit_percent.", fit_limits),
                  source=_source(doc),
                  dead_time_s=(0.0 if version == 1 and "dead_time_s" not in doc else
                               _number(doc, "dead_time_s", limits=(0.0, DEAD_TIME_MAX_S),
                                       unit=" s")),
                  gate_failures=_gate(doc) if version >= 2 else (),
                  gate_checked=version >= 2 and doc.get("gate") is not None)
    _check_roots(model)
    _check_derived(doc, model)
    return _with_uncertainty(doc, model)


def _number(obj: dict, key: str, where: str = "",
            limits: tuple[float, float] = (-math.inf, math.inf), unit: str = "") -> float:
    value = obj.get(key)
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise _Invalid(f"{where}{key} is {value!r}, not a finite number")
    low, high = limits
    if not low <= value <= high:
        raise _Invalid(f"{where}{key} {value:g}{unit} is outside {low:g}..{high:g}{unit}")
    return float(value)


def _gate(doc: dict) -> tuple[tuple[str, str], ...]:
    """The gate's failures; null (a model converted from version 1) has none and is marked
    not checked by the caller."""
    if doc.get("gate") is None:
        return ()
    gate = _object(doc, "gate")
    failures = gate.get("failures")
    if not isinstance(failures, list) or not all(
            isinstance(f, dict) and isinstance(f.get("check"), str)
            and isinstance(f.get("reason"), str) for f in failures):
        raise _Invalid("gate.failures is not a list of {check, reason} strings")
    if gate.get("passed") is not (not failures):
        raise _Invalid(f"gate.passed is {gate.get('passed')!r} with {len(failures)} failures")
    return tuple((f["check"], f["reason"]) for f in failures)


def _check_roots(model: Model) -> None:
    for key, roots in (("poles", model.poles), ("zeros", model.zeros)):
        if not np.all(np.abs(roots) <= ROOT_ABS_MAX):
            raise _Invalid(f"{key}: a root beyond {ROOT_ABS_MAX:g} rad/s (or not finite): "
                           f"{'den' if key == 'poles' else 'num'} is absurd")


def _source(doc: dict) -> dict:
    source = doc.get("source")
    return source if isinstance(source, dict) else {}


def _numbers(obj: dict, key: str, limits: tuple[float, float] = (-math.inf, math.inf),
             where: str = "") -> tuple[float, ...]:
    values = obj.get(key)
    if not isinstance(values, list) or not values:
        raise _Invalid(f"{where}{key} is not a list of numbers")
    return tuple(_number({f"{key}[{i}]": v}, f"{key}[{i}]", where, limits)
                 for i, v in enumerate(values))


def _object(doc: dict, key: str) -> dict:
    value = doc.get(key)
    if not isinstance(value, dict):
        raise _Invalid(f"{key} is missing or not an object")
    return value


def _check_signal(doc: dict, key: str, name: str, unit: str) -> None:
    sig = _object(doc, key)
    if sig.get("name") != name or sig.get("unit") != unit:
        raise _Invalid(f"{key} is {sig!r}, expected name {name!r}, unit {unit!r}")


def _check_derived(doc: dict, model: Model) -> None:
    """Poles, zeros and DC gain are copies for readers: they must agree with num/den."""
    for key, roots in (("poles", model.poles), ("zeros", model.zeros)):
        stored = doc.get(key)
        if (not isinstance(stored, list) or len(stored) != len(roots)
                or not all(isinstance(p, list) and len(p) == 2 for p in stored)):
            raise _Invalid(f"{key} must be {len(roots)} [re, im] pairs")
        values = np.array([complex(_number({key: p[0]}, key), _number({key: p[1]}, key))
                           for p in stored])
        scale = max(1.0, float(np.max(np.abs(roots), initial=0.0)))
        if any(np.min(np.abs(roots - v)) > 1e-6 * scale for v in values):
            raise _Invalid(f"{key} do not match the roots of {'den' if key == 'poles' else 'num'}")
    gain = doc.get("dc_gain")
    if model.dc_gain is None:
        if gain is not None:
            raise _Invalid("dc_gain must be null for a pole at the origin")
    elif not math.isclose(_number(doc, "dc_gain"), model.dc_gain, rel_tol=1e-9, abs_tol=1e-12):
        raise _Invalid("dc_gain does not match num[-1]/den[-1]")


def _with_uncertainty(doc: dict, model: Model) -> Model:
    unc = doc.get("uncertainty")
    if unc is None:
        return model
    if not isinstance(unc, dict):
        raise _Invalid("uncertainty must be an object or null")
    num_std = _numbers(unc, "num_std", where="uncertainty.")
    den_std = _numbers(unc, "den_std", where="uncertainty.")
    if len(num_std) != len(model.num) or len(den_std) != len(model.den):
        raise _Invalid("uncertainty: num_std/den_std lengths differ from num/den")
    dc_std = _number(unc, "dc_gain_std", "uncertainty.")
    if min(num_std + den_std + (dc_std,)) < 0:
        raise _Invalid("uncertainty: a negative standard deviation")
    return Model(**{**model.__dict__, "num_std": num_std, "den_std": den_std,
                    "dc_gain_std": dc_std})


def _pairs(roots: np.ndarray) -> list[list[float]]:
    return [[float(r.real), float(r.imag)] for r in roots]
