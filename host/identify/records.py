"""Records and refusals: a log on a uniform grid, or the reason it cannot identify a model."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from host.errors import HostError

MIN_SAMPLES = 200  # in the estimation part, and at least 20 per parameter
MAX_LOST_FRACTION = 0.01  # of the frames in the record
MAX_GAP_SAMPLES = 5  # longest run of lost frames that is filled rather than refused
DUTY_LIMITS = (0.0, 1.0)


@dataclass(frozen=True)
class Record:
    """A uniformly sampled record: lost frames filled, checked for identifiability."""

    t_s: np.ndarray
    duty: np.ndarray
    rpm: np.ndarray
    dt_s: float
    filled_samples: int  #: lost frames filled in (duty held, rpm interpolated)


def prepare(t_s: np.ndarray, duty: np.ndarray, rpm: np.ndarray,
            lost_before: np.ndarray | None = None, min_samples: int = MIN_SAMPLES) -> Record:
    """Check a log and put it on a uniform grid; raise HostError if it cannot identify a model.

    Lost frames (``lost_before[i]`` frames just before row i) up to MAX_GAP_SAMPLES in a row and
    MAX_LOST_FRACTION in all are filled: duty held (the board kept its last output, as far as
    we know), rpm interpolated linearly. ``min_samples`` counts samples after filling.
    """
    t_s, duty, rpm = (np.asarray(a, float) for a in (t_s, duty, rpm))
    if not (t_s.ndim == duty.ndim == rpm.ndim == 1 and len(t_s) == len(duty) == len(rpm)):
        raise HostError("t_s, duty and rpm must be 1-D arrays of one length")
    for name, a in (("t_s", t_s), ("duty", duty), ("rpm", rpm)):
        if not np.all(np.isfinite(a)):
            raise HostError(f"{name} has {int(np.sum(~np.isfinite(a)))} NaN or infinite values")
    if len(t_s) < min_samples:
        raise HostError(f"too short: {len(t_s)} samples, identification needs {min_samples}")
    lost = np.zeros(len(t_s), int) if lost_before is None else np.asarray(lost_before, int)
    index = np.cumsum(1 + lost) - 1 - lost[0]  # grid position of every row
    _check_gaps(lost, index[-1] + 1)
    dt_s = float((t_s[-1] - t_s[0]) / index[-1])
    if dt_s <= 0 or np.max(np.abs(t_s - t_s[0] - index * dt_s)) > 0.25 * dt_s:
        raise HostError("sampling is not uniform: t_s departs from a fixed rate by over 1/4 "
                        "sample")
    grid = np.arange(index[-1] + 1)
    duty_u = duty[np.searchsorted(index, grid, side="right") - 1]  # hold the last duty
    rpm_u = np.interp(grid, index, rpm)
    check_excitation(duty_u, rpm_u)
    return Record(t_s[0] + grid * dt_s, duty_u, rpm_u, dt_s, int(lost[1:].sum()))


def _check_gaps(lost: np.ndarray, frames: int) -> None:
    if lost[1:].max(initial=0) > MAX_GAP_SAMPLES:
        raise HostError(f"a gap of {lost[1:].max()} lost frames, more than the "
                        f"{MAX_GAP_SAMPLES} that can be filled")
    if lost[1:].sum() > MAX_LOST_FRACTION * frames:
        raise HostError(f"{lost[1:].sum()} of {frames} frames lost, more than "
                        f"{MAX_LOST_FRACTION:.0%}")


def check_excitation(duty: np.ndarray, rpm: np.ndarray) -> None:
    low, high = DUTY_LIMITS
    at_limit = (duty <= low + 1e-9) | (duty >= high - 1e-9)
    if np.all(at_limit):
        raise HostError(f"duty is at its limit ({low:g} or {high:g}) in every sample: the input "
                        "is saturated throughout")
    if np.ptp(duty) <= 1e-9:
        raise HostError(f"duty is constant ({duty[0]:g}): no excitation to identify from")
    if np.ptp(rpm) <= 1e-9 * max(1.0, np.max(np.abs(rpm))):
        raise HostError(f"rpm is constant ({rpm[0]:g}): the output does not respond")
