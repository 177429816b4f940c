"""The step's figures (`StepMetrics`), measured as the board measures the speed, on a simulated
run or a board's log resampled on the control period (`LoopRun`, `step_metrics`)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from host.tuning import kernels
from host.tuning.loopconfig import LoopConfig

OBJECTIVES = {
    "itae": "integral of t |e| dt / r (s^2)",
    "iae": "integral of |e| dt / r (s)",
    "ise": "integral of (e / r)^2 dt (s)",
    "itse": "integral of t (e / r)^2 dt (s^2)",
}


@dataclass(frozen=True)
class StepMetrics:
    """Step-response figures per candidate (arrays of shape (N,)).

    Measured on the speed as the board measures and logs it -- the true rpm quantised to
    rpm_q4 when taken, before the loop's delay -- so that a prediction is scored as `host step`
    scores the board's log.  (On the true speed, a residual below the measurement's 1/16 rpm,
    which neither the controller nor the log can see, decided up to ~10 % of an ITAE over 10 s:
    docs/tuning.md.)  Over the run's horizon, for the step of the setpoint
    from ``r0`` (0: from rest) to ``r``: every figure is of the change, the speed as the
    fraction ``(rpm - r0) / (r - r0)`` of the step.  Error integrals are rectangle sums at the
    control period of the error normalised by the step, ``e / (r - r0)``, so they compare
    across plants, setpoints and operating points (see `OBJECTIVES` for the units; ``r`` there
    is the step ``r - r0``).  Times are inf where the response never gets there within the
    horizon.  ``steady_state_error`` is ``(r - rpm_end) / (r - r0)`` (a fraction);
    ``peak_duty`` a fraction; ``saturated_s`` the time the duty sat at a limit.
    """

    rise_time_s: np.ndarray
    settling_time_s: np.ndarray
    overshoot_percent: np.ndarray
    steady_state_error: np.ndarray
    itae: np.ndarray
    iae: np.ndarray
    ise: np.ndarray
    itse: np.ndarray
    peak_duty: np.ndarray
    saturated_s: np.ndarray

    @classmethod
    def from_table(cls, table: np.ndarray) -> StepMetrics:
        """From the kernel's (N, 10) table, columns in field order."""
        return cls(*(np.ascontiguousarray(table[:, k]) for k in range(table.shape[1])))

    def objective(self, name: str) -> np.ndarray:
        if name not in OBJECTIVES:
            raise ValueError(f"unknown objective {name!r} (have: {', '.join(OBJECTIVES)})")
        return getattr(self, name)

    def row(self, j: int) -> dict:
        """Candidate ``j`` as a dict of floats."""
        return {k: float(getattr(self, k)[j]) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class LoopRun:
    """One run: arrays of shape (T, N), row k at ``t_s[k] = k dt``.

    ``rpm`` is the plant's true speed, ``rpm_q4`` the measurement the controller used at step
    k (quantised, delayed), ``duty_q27`` the duty applied (the Pid's output after the duty
    limit and slew), held over the period that follows.  The
    traces are None when `simulate` was asked for ``metrics`` only.
    """

    t_s: np.ndarray
    rpm: np.ndarray | None
    rpm_q4: np.ndarray | None
    duty_q27: np.ndarray | None
    config: LoopConfig = field(repr=False)
    metrics: StepMetrics | None = field(default=None, repr=False)


def step_metrics(run: LoopRun, setpoint_rpm: float, from_rpm: float = 0.0) -> StepMetrics:
    """The figures of a recorded step from ``from_rpm`` (0: rest) to ``setpoint_rpm`` (see
    `StepMetrics`).

    The same code as the figures `simulate` measures as it runs; ``run`` may be a log from a
    board resampled on the control period.
    """
    if not (setpoint_rpm > 0 and setpoint_rpm != from_rpm):
        raise ValueError("the step's setpoint must be > 0 rpm and differ from its start")
    if run.rpm is None or run.duty_q27 is None:
        raise ValueError("the run kept no traces (simulate(..., record=False))")
    n = run.rpm.shape[1]
    table = np.full(n * kernels.METRICS, np.nan)
    kernels.measure(np.ascontiguousarray(run.rpm, dtype=float).ravel(),
                    np.ascontiguousarray(run.duty_q27, dtype=np.int64).ravel(), n,
             float(setpoint_rpm), float(from_rpm), run.config.dt_s, run.config.out_min_q27,
             run.config.out_max_q27, table)
    return StepMetrics.from_table(table.reshape(n, kernels.METRICS))
