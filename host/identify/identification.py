"""The identification of a log: a model fitted on its first part and validated on the rest.

`identify` fits given orders; `identify_auto` tries several and lets the held-out part choose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from host.errors import HostError
from host.identify.fit import Estimate, estimate, fit_percent, simulate
from host.identify.records import MIN_SAMPLES, Record, check_excitation

ESTIMATION_FRACTION = 2 / 3  # the first 2/3 fit the model, the last 1/3 validate it
AUTO_ORDERS = [(n_p, n_z) for n_p in range(1, 5) for n_z in range(n_p)]
AUTO_TOLERANCE_POINTS = 0.2  # a bigger model must beat a smaller one by this validation fit


@dataclass(frozen=True)
class Identification:
    """A model fitted on the first part of a record and validated on the rest.

    Attributes
    ----------
    model : Estimate
        Fitted on ``record`` samples ``[:split]``.
    fit_estimation_percent, fit_validation_percent : float
        NRMSE fit (as tfest) on the estimation part and on the held-out validation part, where
        the simulation continues from the estimation part (no validation data is fitted).
    record : Record
    split : int
        First validation sample.
    rpm_sim : ndarray
        The model's simulated rpm over the whole record.
    candidates : tuple of (n_poles, n_zeros, fit_validation_percent)
        The orders tried by ``--auto`` (just the one fitted otherwise).
    """

    model: Estimate
    fit_estimation_percent: float
    fit_validation_percent: float
    record: Record
    split: int
    rpm_sim: np.ndarray
    candidates: tuple[tuple[int, int, float], ...]


def identify(record: Record, n_poles: int = 3, n_zeros: int = 1,
             estimation_fraction: float = ESTIMATION_FRACTION) -> Identification:
    """Fit ``n_poles``/``n_zeros`` on the first part of ``record``, validate on the rest."""
    split = int(round(estimation_fraction * len(record.duty)))
    need = max(MIN_SAMPLES, 20 * (n_poles + n_zeros + 2))
    if split < need or len(record.duty) - split < need // 2:
        raise HostError(f"too short: {len(record.duty)} samples, {n_poles} poles and {n_zeros} "
                        f"zeros need {need} to fit and {need // 2} to validate")
    est_duty, est_rpm = record.duty[:split], record.rpm[:split]
    check_excitation(est_duty, est_rpm)
    model = estimate(record.dt_s, est_duty, est_rpm, n_poles, n_zeros)
    rpm_sim = simulate(model, record.duty)
    fit_val = fit_percent(record.rpm[split:], rpm_sim[split:])
    return Identification(model, model.fit_percent, fit_val, record, split, rpm_sim,
                          ((n_poles, n_zeros, fit_val),))


def identify_auto(record: Record, orders: list[tuple[int, int]] | None = None,
                  tolerance_points: float = AUTO_TOLERANCE_POINTS) -> Identification:
    """Try ``orders`` (default AUTO_ORDERS) and keep the one with the fewest parameters whose
    validation fit is within ``tolerance_points`` of the best: held-out data, not the
    estimation fit, decides, and a bigger model must earn its parameters there."""
    fits = [identify(record, n_p, n_z) for n_p, n_z in (orders or AUTO_ORDERS)]
    best = max(f.fit_validation_percent for f in fits)
    good = [f for f in fits if f.fit_validation_percent >= best - tolerance_points]
    chosen = min(good, key=lambda f: (f.model.n_poles + f.model.n_zeros, -f.fit_validation_percent))
    table = tuple(c for f in fits for c in f.candidates)
    return Identification(chosen.model, chosen.fit_estimation_percent,
                          chosen.fit_validation_percent, record, chosen.split, chosen.rpm_sim,
                          table)
