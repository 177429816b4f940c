"""The three plants behind one small interface: ``make_plant(name, seed=..., **options)``.

* ``bench``: the hub motor with the wheel lifted (`hil_sim.motor`).
* ``road``: the same motor carrying rider and bike on a road (rolling, drag, grade).
* ``paper``: the paper's identified transfer function (3 poles, 1 zero), scaled to duty in
  and rpm out as docs/emulator.md explains, integrated exactly (ZOH) like the motor.

Every plant has ``advance(duty, dt_us) -> [(t_us, hall_state), ...]`` (the hall edges of the
period, integer-microsecond stamps), ``t_us``, ``rpm`` (true speed), ``theta_rad`` (mechanical
position), ``theta_e_rad``, ``hall_state``, ``pole_pairs`` and ``halls`` (the
`HallSensors`, whose faults can be changed while running).
"""

from __future__ import annotations

import cmath
import dataclasses
import random
from typing import Protocol

import numpy as np

from hil_sim.expsum import ExpSum
from hil_sim.halls import TWO_PI, HallSensors
from hil_sim.motor import Motor, MotorParams, RoadLoad, check_pole_pairs

# The paper's G(s) = (8.86 s + 0.9537) / (s^3 + 1.069 s^2 + 5.199 s + 0.5215).
PAPER_NUM = (8.86, 0.9537)
PAPER_DEN = (1.0, 1.069, 5.199, 0.5215)
PAPER_DC_GAIN = PAPER_NUM[-1] / PAPER_DEN[-1]  # 1.829 output units per input unit
# Input scaling: full duty is the top of the paper's input range (0..5 A) ...
PAPER_U_FS = 5.0
# ... and the output is scaled so that full duty settles at the paper's 400 rpm.
PAPER_Y_FS_RPM = 400.0 / (PAPER_U_FS * PAPER_DC_GAIN)
RPM_PER_RAD_S = 60.0 / TWO_PI
_Y_TOL = 1e-12  # paper output units: "at rest"
_MAX_SEGMENTS = 10_000

HALL_OPTIONS = ("offsets_deg", "dead_sensor", "dead_level", "jitter_us", "glitch_hz",
                "glitch_us")
# the hall options that are one number and a property of every board's sensing, so a run sets
# them like the physics (`parse_options`: ``host sim --set jitter_us=20``, a std in us)
SET_HALL_OPTIONS = {"jitter_us": float}


class Plant(Protocol):
    """What the lockstep runner needs from a plant."""

    t_us: int
    pole_pairs: int
    halls: HallSensors

    @property
    def rpm(self) -> float: ...

    @property
    def hall_state(self) -> int: ...

    def advance(self, duty: float, dt_us: int) -> list[tuple[int, int]]: ...


def paper_gains_to_duty(kp, ki, kd):
    """The paper's PID gains (input units per output unit) -> duty/rpm, duty/(rpm s), duty s/rpm.

    duty = u / U_FS and rpm = Y_FS y, so each gain divides by U_FS * Y_FS (= 400 / G(0)).
    """
    k = 1.0 / (PAPER_U_FS * PAPER_Y_FS_RPM)
    return kp * k, ki * k, kd * k


class PaperPlant:
    """The paper's transfer function as a plant, in modal form (exact for a held input).

    Parameters
    ----------
    halls : HallSensors or None
    pole_pairs : int
        For the hall edges only (the paper does not give it; the motor's 23).
    theta_e0_rad : float
        Initial electrical angle (rad).
    max_substep_us : int
        Longest substep (us); keeps "at most one speed extremum per substep" true.
    """

    def __init__(self, halls=None, pole_pairs=23, theta_e0_rad=0.0, max_substep_us=5000):
        check_pole_pairs(pole_pairs)
        self.halls = halls or HallSensors()
        self.pole_pairs = pole_pairs
        poles = np.roots(PAPER_DEN)
        # residues of G at its (distinct) poles: G(s) = sum r_k / (s - p_k)
        self._poles = tuple(complex(p) for p in poles)
        self._residues = tuple(complex(np.polyval(PAPER_NUM, p) / np.polyval(np.polyder(
            PAPER_DEN), p)) for p in poles)
        self._q = [0j, 0j, 0j]  # modal states: q_k' = p_k q_k + u
        self._max_sub_s = max_substep_us * 1e-6
        self.theta_rad = 0.0
        self.theta_e_rad = theta_e0_rad % TWO_PI
        self.t_us = 0
        self.halls.start(self.theta_e_rad)

    @property
    def y(self):
        """The paper's output (its own units; rpm = y * PAPER_Y_FS_RPM)."""
        return sum(r * q for r, q in zip(self._residues, self._q, strict=True)).real

    @property
    def rpm(self):
        return self.y * PAPER_Y_FS_RPM

    @property
    def hall_state(self):
        return self.halls.state

    def advance(self, duty, dt_us):
        """Hold ``duty`` (u = duty * PAPER_U_FS) for ``dt_us``; return the period's hall edges."""
        if not 0.0 <= duty <= 1.0:
            raise ValueError(f"duty must be in [0, 1], got {duty!r}")
        if not isinstance(dt_us, int) or dt_us <= 0:
            raise ValueError("dt_us must be a positive integer")
        u = duty * PAPER_U_FS
        h_total_s, t_s, edges = dt_us * 1e-6, 0.0, []
        for _ in range(_MAX_SEGMENTS):
            if h_total_s - t_s <= 1e-12:
                break
            t_s += self._segment(u, t_s, min(h_total_s - t_s, self._max_sub_s), edges)
        else:
            raise RuntimeError("paper plant: too many speed reversals in one period")
        t0_us = self.t_us
        self.t_us += dt_us
        return self.halls.observe(edges, t0_us, dt_us)

    def _segment(self, u, t_s, h_s, edges):
        q_ss = [-u / p for p in self._poles]
        res = self._residues
        y_ss = sum(r * q for r, q in zip(res, q_ss, strict=True)).real
        cs = tuple(r * (q - qs) for r, q, qs in zip(res, self._q, q_ss, strict=True))
        y_fun = ExpSum(y_ss, 0.0, cs, self._poles, cmath.exp)
        t_run = h_s
        s = _direction(y_fun)
        if s:  # a speed reversal ends the segment, so the angle is monotone within it
            t_ev = y_fun.crossing(-s * _Y_TOL, s < 0, 0.0, h_s)
            t_run = h_s if t_ev is None else t_ev
        theta_fun = y_fun.integral(PAPER_Y_FS_RPM / RPM_PER_RAD_S)
        dtheta = theta_fun.at(t_run)
        if dtheta != 0.0:
            self.halls.segment_edges(self.theta_e_rad, self.pole_pairs, theta_fun, dtheta,
                                     t_s, t_run, edges)
        self._q = [qs + (q - qs) * cmath.exp(p * t_run)
                   for q, qs, p in zip(self._q, q_ss, self._poles, strict=True)]
        self.theta_rad += dtheta
        self.theta_e_rad = (self.theta_e_rad + self.pole_pairs * dtheta) % TWO_PI
        return t_run


def _direction(y_fun):
    """The sign of motion at t = 0+: of y, or of its first non-zero derivative."""
    f = y_fun
    for _ in range(3):
        v = f.at(0.0)
        if abs(v) > _Y_TOL:
            return 1 if v > 0 else -1
        f = f.derivative()
    return 0


def make_plant(name, seed=0, **options):
    """A plant by name (``bench``, ``road``, ``paper``), deterministic for ``seed``.

    Options: the hall faults (``HALL_OPTIONS``, see `HallSensors`), ``theta_e0_rad`` (default:
    drawn from the seed), ``max_substep_us``, any `MotorParams` field (bench, road), any
    `RoadLoad` field (road), ``pole_pairs`` (paper).
    """
    hall_kw = {k: options.pop(k) for k in HALL_OPTIONS if k in options}
    halls = HallSensors(seed=seed, **hall_kw)
    theta_e0 = options.pop("theta_e0_rad", random.Random(f"rotor-{seed}").uniform(0, TWO_PI))
    common = {"halls": halls, "theta_e0_rad": theta_e0}
    if "max_substep_us" in options:
        common["max_substep_us"] = options.pop("max_substep_us")
    if name == "paper":
        pp = options.pop("pole_pairs", 23)
        _no_more(name, options)
        return PaperPlant(pole_pairs=pp, **common)
    if name not in ("bench", "road"):
        raise ValueError(f"no plant named {name!r} (have: bench, road, paper)")
    motor_kw = _take(options, MotorParams)
    load = RoadLoad(**_take(options, RoadLoad)) if name == "road" else None
    _no_more(name, options)
    return Motor(MotorParams(**motor_kw), load=load, **common)


def physical_options(name):
    """The physics a plant takes as options, name -> type: every `MotorParams` field (bench,
    road), every `RoadLoad` field (road), ``pole_pairs`` (paper)."""
    if name == "paper":
        return {"pole_pairs": int}
    classes = (MotorParams, RoadLoad) if name == "road" else (MotorParams,)
    return {f.name: type(f.default) for cls in classes for f in dataclasses.fields(cls)}


def parse_options(name, assignments):
    """``["r_ohm=0.3", "synchronous=false", "jitter_us=20", ...]`` -> typed options for
    `make_plant`: the plant's physics and `SET_HALL_OPTIONS` (ValueError, one line, for an
    unknown name or a value of the wrong kind)."""
    types = {**physical_options(name), **SET_HALL_OPTIONS}
    options = {}
    for text in assignments:
        key, sep, value = text.partition("=")
        key, value = key.strip(), value.strip()
        if not sep or not key:
            raise ValueError(f"{text!r} is not NAME=VALUE")
        if key not in types:
            raise ValueError(f"plant {name!r} has no parameter {key!r} (have: "
                             f"{', '.join(sorted(types))})")
        options[key] = _parse_value(key, value, types[key])
    return options


def _parse_value(key, value, kind):
    if kind is bool:
        if value.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"{key} takes true or false, not {value!r}")
        return value.lower() in ("true", "1")
    try:
        return kind(value)
    except ValueError:
        raise ValueError(f"{key} takes {'a whole number' if kind is int else 'a number'}, "
                         f"not {value!r}") from None


def _take(options, cls):
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: options.pop(k) for k in list(options) if k in names}


def _no_more(name, options):
    if options:
        raise ValueError(f"plant {name!r} has no option {', '.join(sorted(options))}")


