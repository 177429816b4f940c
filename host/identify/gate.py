"""The fit gate: the reasons an identified model should not be tuned on.

`host identify` records them in model.json and `host tune` refuses such a model unless forced;
docs/identification.md gives the thresholds' reasons.  Four checks, each from the log alone or
the fit:

- ``fit``: the validation fit is below FIT_MIN_PERCENT;
- ``closed_loop``: the log was taken with the speed loop closed (the setpoint in use, or the
  duty following the speed as a controller drives it), so the fit finds the loop's own
  transfer function mixed with the plant's (Ljung's closed-loop identifiability);
- ``partial``: the capture did not complete;
- ``excitation``: the duty moved the speed too little against its noise.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from host.identify import tall
from host.identify.identification import Identification

FIT_MIN_PERCENT = 90.0
CLOSED_LOOP_R2 = 0.5  # of the duty's changes explained by the speed as a PID would use it
EXCITATION_MIN_RATIO = 5.0  # the response's std over the rpm noise's (14 dB)
COMPLETED = "completed"  # host.board.capture's stop_reason of a capture that ran to its end


def check(result: Identification, meta: Mapping[str, str],
          setpoint_rpm: np.ndarray | None = None) -> tuple[tuple[str, str], ...]:
    """The gate's failures for ``result`` of a log with metadata ``meta`` and setpoint column
    ``setpoint_rpm``, as (check, reason) pairs; () when the model passes."""
    failures = []
    fit = result.fit_validation_percent
    if not fit >= FIT_MIN_PERCENT:
        failures.append(("fit", f"validation fit {fit:.2f} % is below {FIT_MIN_PERCENT:g} %"))
    closed = closed_loop(meta, setpoint_rpm, result.record.duty, result.record.rpm)
    if closed:
        failures.append(("closed_loop", closed))
    partial = partial_log(meta)
    if partial:
        failures.append(("partial", partial))
    weak = weak_excitation(result.record.rpm, result.rpm_sim)
    if weak:
        failures.append(("excitation", weak))
    return tuple(failures)


def closed_loop(meta: Mapping[str, str], setpoint_rpm: np.ndarray | None, duty: np.ndarray,
                rpm: np.ndarray) -> str | None:
    """Why the log looks closed-loop, or None.

    A log of `host excite` on duty (``target: duty``) drives the duty itself: its setpoint
    column is only the operating point it held.  Any other log with a non-zero setpoint ran
    the speed loop.  Whatever the metadata, the duty of a loop follows the speed: a PID with
    its derivative filter is exactly du[k] = a1 du[k-1] + a2 du[k-2] + b0 y[k] + b1 y[k-1]
    + b2 y[k-2] + c.  So the speed terms are fitted beside the duty's own past (which alone
    explains the slew's ramps of an open-loop input), and the share of what the duty's past
    leaves unexplained that the speed explains (a partial R^2, Granger's test) above
    CLOSED_LOOP_R2 marks a controller.  Open-loop PRBS logs of the emulator give 0.001-0.11;
    an unsaturated PI loop ~1.  A loop that saturates its duty most of the time escapes it
    (its setpoint does not).
    """
    if meta.get("target") != "duty" and setpoint_rpm is not None and np.any(setpoint_rpm != 0):
        nonzero = setpoint_rpm[setpoint_rpm != 0]
        kind = f"this {meta['test']} log" if meta.get("test") else "this log"
        return (f"the setpoint is {nonzero[0]:g} rpm in {kind}: the speed loop was closed; "
                "identify from `host excite` (open loop on duty)")
    r2 = speed_explains_duty(duty, rpm)
    if r2 > CLOSED_LOOP_R2:
        return (f"the duty follows the speed as a controller drives it (partial R^2 {r2:.2f} > "
                f"{CLOSED_LOOP_R2:g}): a closed-loop log; identify from `host excite`")
    return None


def speed_explains_duty(duty: np.ndarray, rpm: np.ndarray) -> float:
    """The partial R^2 of y[k], y[k-1], y[k-2] in du[k] beside du[k-1], du[k-2] and a constant
    (see `closed_loop`); 0 for a duty that does not change."""
    du, y = np.diff(duty), rpm[1:]
    n = len(du)
    if n < 20 or not np.any(du):
        return 0.0
    own = np.column_stack([du[1:n - 1], du[:n - 2], np.ones(n - 2)])
    speed = np.column_stack([y[2:], y[1:n - 1], y[:n - 2]])
    target = du[2:]

    def rss(x: np.ndarray) -> float:
        x = np.ascontiguousarray(x)
        return tall.sum_squares(target - tall.dot(x, tall.lstsq(x, target)))

    restricted = rss(own)
    if restricted <= 0:
        return 0.0
    return 1.0 - rss(np.column_stack([own, speed - speed.mean(axis=0)])) / restricted


def partial_log(meta: Mapping[str, str]) -> str | None:
    """Why the log is partial, or None: marked so, stopped for another reason than completion,
    or written by a capture (it names its ``test``) that never wrote its stop_reason."""
    if meta.get("partial", "").strip().lower() in ("1", "true", "yes"):
        return "the log is marked partial"
    reason = meta.get("stop_reason")
    if reason is not None and reason != COMPLETED:
        return f"the capture stopped early: {reason}"
    if reason is None and "test" in meta:
        return "the log has no stop_reason: its capture did not finish"
    return None


def noise_std(rpm: np.ndarray) -> float:
    """The rpm's white-noise std from its second differences (var 6 sigma^2 for white noise;
    the plant's smooth response adds little at the log rate), by the median, so that the few
    kinks at the input's steps do not count."""
    d2 = np.diff(rpm, 2)
    return float(np.median(np.abs(d2 - np.median(d2))) / 0.6745 / np.sqrt(6.0))


def weak_excitation(rpm: np.ndarray, rpm_sim: np.ndarray) -> str | None:
    """Why the excitation is too weak, or None: the model's response to the duty (its std over
    the record) below EXCITATION_MIN_RATIO times the rpm noise (`noise_std`)."""
    noise = noise_std(rpm)
    response = float(np.std(rpm_sim))
    if noise > 0 and response < EXCITATION_MIN_RATIO * noise:
        return (f"the duty moves the speed by {response:.3g} rpm (std), only "
                f"{response / noise:.2g}x the rpm noise of {noise:.3g} rpm (at least "
                f"{EXCITATION_MIN_RATIO:g}x): raise the excitation's amplitude")
    return None
