"""One fit on one uniformly sampled segment, as MATLAB's ``tfest``, and what it gives.

`estimate` starts from SRIVC and refines by the output-error search, choosing the initial state
by Schwarz's criterion; `Estimate` is the result, `simulate` its output, `fit_percent` the
NRMSE fit, and `compare` the fit of a given transfer function on fresh data.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from host.errors import HostError
from host.identify import tall
from host.identify.output_error import Refined, Structure, covariance, design, refine, regressors
from host.identify.srivc import srivc
from host.transfer import PolesZeros

MAX_POLES = 6


@dataclass(frozen=True)
class Uncertainty:
    """One-sigma parameter uncertainty from the Jacobian at the optimum.

    Assumes white measurement noise; coloured noise or unmodelled dynamics make it optimistic.
    """

    num_std: np.ndarray  #: of ``num``, highest power first
    den_std: np.ndarray  #: of ``den``, highest power first (0 for the leading 1)
    dc_gain_std: float | None  #: rpm per unit duty (None: a pole at 0, no finite DC gain)
    covariance: np.ndarray  #: of den[1:] followed by num


@dataclass(frozen=True)
class Estimate(PolesZeros):
    """A transfer function duty -> rpm, rpm = rpm_ref + G(s) (duty - duty_ref).

    Attributes
    ----------
    num, den : ndarray
        Coefficients of s, highest power first; ``den[0] == 1``. Units: rpm per unit duty with
        time in seconds.
    dt_s : float
        Sample period of the data it was fitted to, s.
    duty_ref, rpm_ref : float
        Operating point: a duty (fraction) and the rpm the model holds there in steady state.
    initial_state : str
        ``"zero"`` (the record starts at rest at ``duty_ref``) or ``"estimate"``.
    fit_percent : float
        NRMSE fit on the data it was fitted to, per cent.
    uncertainty : Uncertainty or None
    evaluations : int
        Simulations the output-error search needed.
    """

    num: np.ndarray
    den: np.ndarray
    dt_s: float
    duty_ref: float
    rpm_ref: float
    initial_state: str
    fit_percent: float
    uncertainty: Uncertainty | None
    evaluations: int
    coeffs: np.ndarray  #: linear parameters: b0..b_nz, rpm offset, initial-state weights

    @property
    def dc_gain(self) -> float:
        """Steady-state rpm per unit duty (inf for a pole at the origin)."""
        return float(self.num[-1] / self.den[-1]) if self.den[-1] != 0 else float("inf")

    @property
    def n_poles(self) -> int:
        return len(self.den) - 1

    @property
    def n_zeros(self) -> int:
        return len(self.num) - 1


def fit_percent(rpm: np.ndarray, rpm_sim: np.ndarray) -> float:
    """NRMSE fit as tfest reports it: 100 (1 - ||rpm - rpm_sim|| / ||rpm - mean(rpm)||), %."""
    return float(100.0 * (1.0 - np.sqrt(tall.sum_squares(rpm - rpm_sim)
                                        / tall.sum_squares(rpm - np.mean(rpm)))))


def _prefilter(n_poles: int, dt_s: float) -> np.ndarray:
    """The first SRIVC prefilter (s + lam)^n; the iterations forget it (tested from 0.1 to
    100 rad/s), lam only has to be well inside the Nyquist band."""
    lam = min(3.0, 0.05 * np.pi / dt_s)
    return np.poly(-lam * np.ones(n_poles))


def estimate(dt_s: float, duty: np.ndarray, rpm: np.ndarray, n_poles: int = 3,
             n_zeros: int = 1, initial_state: str = "auto") -> Estimate:
    """Fit G(s) = B(s)/A(s) to one uniformly sampled segment (zero-order-hold duty).

    Parameters
    ----------
    dt_s : float
        Sample period, s.
    duty, rpm : ndarray
        Input (fraction) and output (rpm), the same length.
    n_poles, n_zeros : int
        Orders of A and B, ``0 <= n_zeros < n_poles``.
    initial_state : {"auto", "zero", "estimate"}
        ``"zero"``: at rest, at a duty found by the fit, when the record starts; ``"estimate"``:
        any initial state; ``"auto"``: whichever has the lower BIC.
    """
    if not 0 <= n_zeros < n_poles <= MAX_POLES:
        raise HostError(f"orders: need 0 <= zeros < poles <= {MAX_POLES}, got {n_poles} poles, "
                        f"{n_zeros} zeros")
    den0 = srivc(_prefilter(n_poles, dt_s), n_zeros, dt_s, duty - np.mean(duty), rpm)
    if initial_state not in ("auto", "zero", "estimate"):
        raise ValueError(f"initial_state {initial_state!r}")
    free = Structure(n_zeros, dt_s, free=True)
    if initial_state == "estimate":
        return _finish(refine(free, den0, duty, rpm), duty, rpm)
    best = refine(Structure(n_zeros, dt_s, free=False), den0, duty, rpm)
    if initial_state == "auto":  # SRIVC with a free initial state is already near its optimum
        d = design(free, den0, duty, float(np.mean(duty)))
        coeffs = tall.lstsq(d, rpm)
        r = rpm - tall.dot(d, coeffs)
        srivc_fit = Refined(free, den0, 0.0, coeffs, tall.sum_squares(r), 0)
        if _bic(srivc_fit, len(rpm)) < _bic(best, len(rpm)):
            best = refine(free, den0, duty, rpm)
    return _finish(best, duty, rpm)


def _bic(f: Refined, samples: int) -> float:
    """Schwarz's criterion: an estimated initial state must pay for its n - 1 extra parameters
    with log(samples) each, so a record that starts at rest keeps the zero-state model."""
    params = len(f.coeffs) + len(f.den) - 1 + (not f.st.free)
    return samples * np.log(max(f.rss, 1e-300) / samples) + params * np.log(samples)


def _finish(f: Refined, duty: np.ndarray, rpm: np.ndarray) -> Estimate:
    st, nb = f.st, f.st.n_zeros + 1
    rpm_sim = tall.dot(design(st, f.den, duty, f.duty_ref), f.coeffs)
    num = f.coeffs[nb - 1::-1].copy()
    cov = covariance(st, f.den, f.duty_ref, f.coeffs, duty, rpm)
    return Estimate(num=num, den=f.den, dt_s=st.dt_s, duty_ref=f.duty_ref,
                    rpm_ref=float(f.coeffs[nb]), initial_state="estimate" if st.free else "zero",
                    fit_percent=fit_percent(rpm, rpm_sim),
                    uncertainty=_uncertainty(cov, num, f.den),
                    evaluations=f.evaluations, coeffs=f.coeffs)


def _uncertainty(cov: np.ndarray, num: np.ndarray, den: np.ndarray) -> Uncertainty | None:
    std = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    if not np.all(np.isfinite(std)):
        return None
    n = len(den) - 1
    grad = np.zeros(len(cov))  # DC gain b0/a0: d/da0 = -b0/a0^2, d/db0 = 1/a0
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        grad[n - 1], grad[-1] = -num[-1] / den[-1] ** 2, 1.0 / den[-1]
        var = grad @ cov @ grad
    # a pole at (or, in floating point, indistinguishable from) 0: no DC gain, no spread of one
    dc_std = float(np.sqrt(max(var, 0.0))) if np.isfinite(var) else None
    return Uncertainty(num_std=std[n:], den_std=np.concatenate([[0.0], std[:n]]),
                       dc_gain_std=dc_std, covariance=cov)


def simulate(est: Estimate, duty: np.ndarray) -> np.ndarray:
    """The model's rpm for ``duty`` continuing the record it was fitted to (same start)."""
    st = Structure(est.n_zeros, est.dt_s, est.initial_state == "estimate")
    return tall.dot(design(st, est.den, duty, est.duty_ref), est.coeffs)


def compare(num: np.ndarray, den: np.ndarray, dt_s: float, duty: np.ndarray,
            rpm: np.ndarray) -> tuple[float, np.ndarray]:
    """Fit percent of G = num/den on a fresh record, as MATLAB's ``compare``: the rpm offset
    and initial state are fitted (least squares), the transfer function is not.

    Returns ``(fit_percent, rpm_sim)``.
    """
    num, den = np.asarray(num, float), np.asarray(den, float)
    duty_ref = float(np.mean(duty))
    d = regressors(den, len(num) - 1, dt_s, duty, duty_ref, free=True)
    forced = tall.dot(d[:, :len(num)], num[::-1].copy())
    rest = d[:, len(num):]
    rpm_sim = forced + tall.dot(rest, tall.lstsq(rest, rpm - forced))
    return fit_percent(rpm, rpm_sim), rpm_sim
