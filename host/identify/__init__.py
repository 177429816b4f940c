"""System identification: a continuous-time transfer function duty -> rpm from a sampled log.

The method follows MATLAB's ``tfest``: an instrumental-variable initialisation (SRIVC, the
simplified refined instrumental variable method for continuous-time models), then an
output-error refinement that minimises the simulation error of the ZOH-sampled model.

Signals are simulated in the complex Schur coordinates of the companion-form filter 1/A(s):
the sampled state transition is triangular, so every state is a chain of first-order
recursions whose poles are exp(p*dt), computed without ever forming the discrete polynomial
A_d(z). At 1 kHz the discrete poles of a slow motor lie within 1e-4 of z = 1, where the
coefficients of A_d(z) cannot be rounded without moving those poles by per cents.

The recursions over samples and the thin products of tall matrices are numba kernels
(`host.jit`): OpenBLAS's threads, fighting for 2 busy cores, cost more than the arithmetic.

Operating point: the duty reference is the mean duty of the estimation part; the rpm offset and
the initial state are estimated with the model (linear parameters), so a log need not start in
steady state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from host.errors import HostError
from host.identify import tall
from host.identify.output_error import Refined, Structure, covariance, design, refine, regressors
from host.identify.srivc import srivc

ESTIMATION_FRACTION = 2 / 3  # the first 2/3 fit the model, the last 1/3 validate it
MIN_SAMPLES = 200  # in the estimation part, and at least 20 per parameter
MAX_LOST_FRACTION = 0.01  # of the frames in the record
MAX_GAP_SAMPLES = 5  # longest run of lost frames that is filled rather than refused
DUTY_LIMITS = (0.0, 1.0)
MAX_POLES = 6
AUTO_ORDERS = [(n_p, n_z) for n_p in range(1, 5) for n_z in range(n_p)]
AUTO_TOLERANCE_POINTS = 0.2  # a bigger model must beat a smaller one by this validation fit


# ---------------------------------------------------------------- one fit on one segment


@dataclass(frozen=True)
class Uncertainty:
    """One-sigma parameter uncertainty from the Jacobian at the optimum.

    Assumes white measurement noise; coloured noise or unmodelled dynamics make it optimistic.
    """

    num_std: np.ndarray  #: of ``num``, highest power first
    den_std: np.ndarray  #: of ``den``, highest power first (0 for the leading 1)
    dc_gain_std: float  #: rpm per unit duty
    covariance: np.ndarray  #: of den[1:] followed by num


@dataclass(frozen=True)
class Estimate:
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
    def poles(self) -> np.ndarray:
        """Poles, rad/s."""
        return np.roots(self.den)

    @property
    def zeros(self) -> np.ndarray:
        """Zeros, rad/s."""
        return np.roots(self.num) if len(self.num) > 1 else np.array([], complex)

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
        any initial state; ``"auto"``: whichever has the lower AIC.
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
    grad[n - 1], grad[-1] = -num[-1] / den[-1] ** 2, 1.0 / den[-1]
    return Uncertainty(num_std=std[n:], den_std=np.concatenate([[0.0], std[:n]]),
                       dc_gain_std=float(np.sqrt(max(grad @ cov @ grad, 0.0))), covariance=cov)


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


# ---------------------------------------------------------------- a simulated experiment


PAPER_NUM = np.array([8.86, 0.9537])  #: the paper's G(s), rpm per unit duty
PAPER_DEN = np.array([1.0, 1.069, 5.199, 0.5215])


def prbs_run(seed: int, fs_hz: float = 200.0, duration_s: float = 60.0, clock_s: float = 4.0,
             bits: int = 4, snr_db: float = 40.0, num: np.ndarray = PAPER_NUM,
             den: np.ndarray = PAPER_DEN, duty0: float = 0.5,
             amplitude: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A simulated identification experiment, the one the accuracy figures are measured on.

    A maximal-length PRBS of ``bits`` bits on a ``clock_s`` clock (by default one period = 15
    clocks of 4 s = 60 s), ``duty0 +- amplitude``, drives num/den (ZOH), at rest at duty0 at
    t = 0; white output noise ``snr_db`` below the output's variance.

    Returns
    -------
    (t_s, duty, rpm) : ndarray
    """
    from scipy import signal  # here only: importing it costs `host identify` ~0.4 s

    rng = np.random.default_rng(seed)
    samples = int(round(duration_s * fs_hz))
    state = rng.integers(0, 2, bits)
    state[0] = 1
    seq = signal.max_len_seq(bits, state=state)[0]
    hold = int(round(clock_s * fs_hz))
    reps = samples // (len(seq) * hold) + 1
    duty = duty0 + amplitude * (2.0 * np.repeat(np.tile(seq, reps), hold)[:samples] - 1)
    t_s = np.arange(samples) / fs_hz
    clean = signal.lsim((num, den), duty - duty0, t_s, interp=False)[1] + duty0 * num[-1] / den[-1]
    noise = rng.standard_normal(samples) * np.std(clean) * 10 ** (-snr_db / 20)
    return t_s, duty, clean + noise


# ---------------------------------------------------------------- records and refusals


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
    _check_excitation(duty_u, rpm_u)
    return Record(t_s[0] + grid * dt_s, duty_u, rpm_u, dt_s, int(lost[1:].sum()))


def _check_gaps(lost: np.ndarray, frames: int) -> None:
    if lost[1:].max(initial=0) > MAX_GAP_SAMPLES:
        raise HostError(f"a gap of {lost[1:].max()} lost frames, more than the "
                        f"{MAX_GAP_SAMPLES} that can be filled")
    if lost[1:].sum() > MAX_LOST_FRACTION * frames:
        raise HostError(f"{lost[1:].sum()} of {frames} frames lost, more than "
                        f"{MAX_LOST_FRACTION:.0%}")


def _check_excitation(duty: np.ndarray, rpm: np.ndarray) -> None:
    low, high = DUTY_LIMITS
    at_limit = (duty <= low + 1e-9) | (duty >= high - 1e-9)
    if np.all(at_limit):
        raise HostError(f"duty is at its limit ({low:g} or {high:g}) in every sample: the input "
                        "is saturated throughout")
    if np.ptp(duty) <= 1e-9:
        raise HostError(f"duty is constant ({duty[0]:g}): no excitation to identify from")
    if np.ptp(rpm) <= 1e-9 * max(1.0, np.max(np.abs(rpm))):
        raise HostError(f"rpm is constant ({rpm[0]:g}): the output does not respond")


# ---------------------------------------------------------------- identification of a log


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
    _check_excitation(est_duty, est_rpm)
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
