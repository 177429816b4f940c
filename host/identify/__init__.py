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

from host import jit
from host.errors import HostError
from host.identify import sampling, tall

ESTIMATION_FRACTION = 2 / 3  # the first 2/3 fit the model, the last 1/3 validate it
MIN_SAMPLES = 200  # in the estimation part, and at least 20 per parameter
MAX_LOST_FRACTION = 0.01  # of the frames in the record
MAX_GAP_SAMPLES = 5  # longest run of lost frames that is filled rather than refused
DUTY_LIMITS = (0.0, 1.0)
MAX_POLES = 6
AUTO_ORDERS = [(n_p, n_z) for n_p in range(1, 5) for n_z in range(n_p)]
AUTO_TOLERANCE_POINTS = 0.2  # a bigger model must beat a smaller one by this validation fit


# ---------------------------------------------------------------- the output-error model


def _regressors(den: np.ndarray, n_zeros: int, dt_s: float, duty: np.ndarray, duty_ref: float,
                free: bool, cache: dict | None = None) -> np.ndarray:
    """Columns whose combination is the simulated output, for a zero-order hold on
    ``duty - duty_ref``: s^j/A(s) (duty - duty_ref) for j <= n_zeros (the numerator, b0 first),
    a constant (the rpm offset) and, if ``free``, n free responses (the initial state).

    ``cache`` (one search's, over one ``duty``) keeps the filtered signals of the last A(s):
    by linearity a new duty_ref costs no filtering.
    """
    key = den.tobytes()
    if cache is not None and key in cache:
        x_duty, x_one = cache[key]
    else:
        x = sampling.states(den, dt_s, np.vstack([duty, np.ones(len(duty))]), n_zeros + 1)
        x_duty, x_one = x[:, 0], x[:, 1]
        if cache is not None:
            cache.clear()
            cache[key] = x_duty, x_one
    cols = [*(x_duty - duty_ref * x_one), np.ones(len(duty))]
    if free:
        cols += list(sampling.free_responses(den, dt_s, len(duty)))
    return np.column_stack(cols)


def _den_from_factors(theta: np.ndarray) -> np.ndarray:
    """Monic A(s) from the logs of (s^2 + p s + q) and (s + r) coefficients: always stable."""
    e = np.exp(theta)
    den = np.array([1.0])
    for p, q in zip(e[0:len(e) - 1:2], e[1::2], strict=True):
        den = np.polymul(den, [1.0, p, q])
    if len(theta) % 2:
        den = np.polymul(den, [1.0, e[-1]])
    return den


def _factors_from_poles(poles: np.ndarray) -> np.ndarray:
    """Inverse of _den_from_factors for stable poles: pairs of conjugates or of sorted reals."""
    is_real = np.abs(poles.imag) <= 1e-9 * np.abs(poles)
    real = np.sort(poles[is_real].real)
    pairs = [(-2 * p.real, abs(p) ** 2) for p in poles[~is_real & (poles.imag > 0)]]
    pairs += [(-(p1 + p2), p1 * p2) for p1, p2 in zip(real[0::2], real[1::2], strict=False)]
    theta = [np.log(c) for pair in pairs for c in pair]
    if len(real) % 2:
        theta.append(np.log(-real[-1]))
    return np.array(theta)


def _stabilised(den: np.ndarray) -> np.ndarray:
    """Mirror right-half-plane poles (and nudge those on the axis) into the left half plane."""
    poles = np.roots(den)
    floor = 1e-6 * max(np.max(np.abs(poles)), 1e-9)
    real = np.minimum(-np.abs(poles.real), -floor)
    return np.real(np.poly(real + 1j * poles.imag))


@dataclass(frozen=True)
class _Structure:
    """What is fitted: orders, the sample period and how the record starts."""

    n_zeros: int
    dt_s: float
    free: bool  # True: initial state estimated; False: at rest at duty_ref before the record


def _design(st: _Structure, den: np.ndarray, duty: np.ndarray, duty_ref: float,
            cache: dict | None = None) -> np.ndarray:
    return _regressors(den, st.n_zeros, st.dt_s, duty, duty_ref, st.free, cache)


def _unpack(st: _Structure, x: np.ndarray, duty_ref: float) -> tuple[np.ndarray, float]:
    return (_den_from_factors(x), duty_ref) if st.free else (_den_from_factors(x[:-1]), x[-1])


# ---------------------------------------------------------------- sensitivities


@jit.kernel
def _sensitivity_kernel(lam, g, dlam, dg, v, m_out, d_out):
    """Each ZOH mode m[k] = lam m[k-1] + g v[k-1] and its derivative in the pole,
    d[k] = lam d[k-1] + dlam m[k-1] + dg v[k-1]: a first-order recursion as well."""
    for i in range(lam.shape[0]):
        m = 0j
        d = 0j
        before = 0.0
        for k in range(v.shape[0]):
            d = lam[i] * d + dlam[i] * m + dg[i] * before
            m = lam[i] * m + g[i] * before
            before = v[k]
            m_out[i, k] = m
            d_out[i, k] = d


def _zoh_gain_derivative(p: np.ndarray, dt_s: float) -> np.ndarray:
    """d/dp of the ZOH input gain (exp(p dt) - 1)/p, s^2: a series where p dt is small, as the
    closed form cancels there."""
    x = p * dt_s
    series = dt_s**2 * (1 / 2 + x / 3 + x**2 / 8 + x**3 / 30 + x**4 / 144)
    small = np.abs(x) < 1e-3
    safe = np.where(small, 1.0, x)
    e = sampling.cexpm1(safe)
    closed = dt_s**2 * (safe * e - (e - safe)) / safe**2
    return np.where(small, series, closed)


def _output_jacobian(st: _Structure, den: np.ndarray, duty: np.ndarray, duty_ref: float,
                     coeffs: np.ndarray) -> np.ndarray:
    """d(simulated rpm)/d(den[1:]) with the linear parameters held, (N, n).

    Analytic in the modal form: d/da_j of B/A = -s^j B/A^2, whose partial fractions have double
    poles; the ZOH response of 1/(s - p)^2 is the pole derivative of that of 1/(s - p), a
    first-order recursion (`_sensitivity_kernel`).  Clustered poles fall back to central
    differences.
    """
    m = sampling.modes(den, st.dt_s, False)
    if m is None:
        return _output_jacobian_fd(st, den, duty, duty_ref, coeffs)
    n, nb, samples = len(den) - 1, st.n_zeros + 1, len(duty)
    p = m.poles
    is_pair = np.abs(p.imag) > 1e-9 * np.abs(p)
    mult = np.where(is_pair, 2.0, 1.0)
    modes = np.empty((len(p), samples), complex)
    sens = np.empty((len(p), samples), complex)
    _sensitivity_kernel(m.lam, m.g_now, st.dt_s * m.lam, _zoh_gain_derivative(p, st.dt_s),
                        np.ascontiguousarray(duty - duty_ref, float), modes, sens)
    every = np.concatenate([p, np.conj(p[is_pair])])  # all n poles
    gap = p[:, None] - every[None, :]
    gap[np.arange(len(p)), np.arange(len(p))] = np.inf
    others = np.sum(1.0 / gap, axis=1)  # sum over the other poles of 1/(p_l - p_m)
    num = coeffs[nb - 1::-1]
    b_p = np.polyval(num, p)
    db_p = np.polyval(np.polyder(num), p) if nb > 1 else np.zeros_like(p)
    da_p = np.polyval(np.polyder(den), p)
    jac = np.zeros((samples, n))
    coef = np.empty((2 * len(p), n), complex)
    for j in range(n):  # Q = -s^j B: double-pole residues rho (of 1/(s-p)^2) and sigma
        q = -p**j * b_p
        dq = -(j * p ** (j - 1) * b_p if j else 0.0) - p**j * db_p
        rho = q / da_p**2
        sigma = dq / da_p**2 - 2.0 * rho * others
        coef[:, n - 1 - j] = np.concatenate([mult * rho, mult * sigma])
    _re_combine_kernel(coef, np.concatenate([sens, modes]), jac)
    if st.free:
        jac += _free_jacobian(m, coeffs[nb + 1:], da_p, st.dt_s, n, samples)
    return jac


def _free_jacobian(m: sampling.Modes, weights: np.ndarray, da_p: np.ndarray, dt_s: float,
                   n: int, samples: int) -> np.ndarray:
    """d/d(den[1:]) of the free response sum Re(kappa_i lam_i^k), the weights held: lam_i^k
    moves with its pole as k dt lam_i^k, and dp_i/da_j = -p_i^j / A'(p_i)."""
    kappa, col = [], 0
    for lam in m.lam:  # `sampling.free_responses`' columns: Re lam^k, and Im lam^k for a pair
        kappa.append(weights[col] - (1j * weights[col + 1] if lam.imag != 0 else 0.0))
        col += 1 if lam.imag == 0 else 2
    moving = sampling.mode_powers(m, samples) * (dt_s * np.arange(samples))
    coef = np.column_stack([np.asarray(kappa) * -m.poles**j / da_p for j in range(n - 1, -1, -1)])
    jac = np.zeros((samples, n))
    _re_combine_kernel(coef, moving, jac)
    return jac


@jit.kernel
def _re_combine_kernel(coef, signals, out):
    """out[k, j] += sum_i Re(coef[i, j] signals[i, k]): real Jacobian columns from complex
    mode signals, in one pass."""
    for i in range(signals.shape[0]):
        for k in range(signals.shape[1]):
            for j in range(out.shape[1]):
                out[k, j] += (coef[i, j].real * signals[i, k].real
                              - coef[i, j].imag * signals[i, k].imag)


def _output_jacobian_fd(st: _Structure, den: np.ndarray, duty: np.ndarray, duty_ref: float,
                        coeffs: np.ndarray) -> np.ndarray:
    """`_output_jacobian` by central differences in the den coefficients."""
    cols = []
    for i in range(1, len(den)):
        h = 1e-6 * max(abs(den[i]), 1e-3)
        up, down = den.copy(), den.copy()
        up[i] += h
        down[i] -= h
        cols.append((_design(st, up, duty, duty_ref) @ coeffs
                     - _design(st, down, duty, duty_ref) @ coeffs) / (2 * h))
    return np.column_stack(cols)


def _den_jacobian(theta: np.ndarray) -> np.ndarray:
    """d den[1:] / d theta of `_den_from_factors`, (n, len(theta))."""
    e = np.exp(theta)
    factors = [np.array([1.0, p, q]) for p, q in zip(e[0:len(e) - 1:2], e[1::2], strict=True)]
    moves = [([0.0, p, 0.0], [0.0, 0.0, q]) for p, q in zip(e[0:len(e) - 1:2], e[1::2],
                                                           strict=True)]
    if len(theta) % 2:
        factors.append(np.array([1.0, e[-1]]))
        moves.append(([0.0, e[-1]],))
    cols = []
    for k, dfs in enumerate(moves):
        rest = np.array([1.0])
        for f in factors[:k] + factors[k + 1:]:
            rest = np.convolve(rest, f)
        cols += [np.convolve(df, rest)[1:] for df in dfs]  # convolve keeps the leading 0
    return np.column_stack(cols)


# ---------------------------------------------------------------- the output-error search


@dataclass
class _Point:
    """One trial model of the search, with what its Jacobian needs."""

    den: np.ndarray
    duty_ref: float
    design: np.ndarray
    coeffs: np.ndarray
    residual: np.ndarray


def _trial(st: _Structure, x: np.ndarray, duty_ref0: float, duty: np.ndarray, rpm: np.ndarray,
           cache: dict) -> _Point | None:
    """The model at ``x`` and its residual, or None when it is not numerically usable (an
    overflowing or non-finite A(s), simulation or least-squares solution)."""
    with np.errstate(all="ignore"):
        den, duty_ref = _unpack(st, x, duty_ref0)
        if not (np.all(np.isfinite(den)) and np.isfinite(duty_ref)):
            return None
        d = _design(st, den, duty, duty_ref, cache)
        coeffs = tall.lstsq(d, rpm)
        r = rpm - tall.dot(d, coeffs)
    if not np.all(np.isfinite(r)):
        return None
    return _Point(den, duty_ref, d, coeffs, r)


def _search_jacobian(st: _Structure, x: np.ndarray, pt: _Point, duty: np.ndarray,
                     cache: dict) -> np.ndarray:
    """Kaufman's variable-projection Jacobian of the residual: -(I - P) d(D c)/dx, P the
    projection on the design's columns, c held; its gradient is the exact one."""
    nb = st.n_zeros + 1
    theta = x if st.free else x[:-1]
    jac = tall.matmul(_output_jacobian(st, pt.den, duty, pt.duty_ref, pt.coeffs),
                      _den_jacobian(theta))
    if not st.free:  # the forced response is B/A (duty - duty_ref)
        x_one = cache[pt.den.tobytes()][1]
        jac = np.column_stack([jac, -np.einsum("i,ik->k", pt.coeffs[:nb], x_one)])
    return -(jac - tall.matmul(pt.design, tall.lstsq(pt.design, jac)))


def _refine(st: _Structure, den0: np.ndarray, duty: np.ndarray, rpm: np.ndarray) -> _Refined:
    """Output-error refinement: minimise ||rpm - simulated rpm||^2 over A(s) (and, for a record
    that starts at rest, over the duty it rests at); the numerator, rpm offset and initial
    state are solved exactly for each (variable projection)."""
    duty_ref0 = float(np.mean(duty))
    cache: dict = {}

    def trial(x: np.ndarray) -> _Point | None:
        return _trial(st, x, duty_ref0, duty, rpm, cache)

    def jacobian(x: np.ndarray, pt: _Point) -> np.ndarray:
        _design(st, pt.den, duty, pt.duty_ref, cache)  # the cache holds this A(s) again
        with np.errstate(all="ignore"):
            jac = _search_jacobian(st, x, pt, duty, cache)
        return np.where(np.isfinite(jac), jac, 0.0)

    x0 = _factors_from_poles(np.roots(den0))
    if not st.free:
        x0 = np.append(x0, duty_ref0)
    pt, evaluations = _levenberg_marquardt(trial, jacobian, x0)
    if pt is None:
        raise ArithmeticError("the output-error search found no numerically usable model")
    return _Refined(st, pt.den, pt.duty_ref, pt.coeffs, tall.sum_squares(pt.residual),
                    evaluations)


def _levenberg_marquardt(trial, jacobian, x0: np.ndarray, max_evaluations: int = 100,
                         tol: float = 1e-10) -> tuple[_Point | None, int]:
    """Levenberg-Marquardt (Nielsen's damping) on the normal equations of the search.

    Parameters
    ----------
    trial : callable
        ``trial(x)``: the `_Point` at ``x``, or None for a model that is not numerically usable,
        which counts as a step to reject (never raised, never NaN).
    jacobian : callable
        ``jacobian(x, point)``: d residual / dx, (N, len(x)).
    x0 : ndarray
        Start.
    max_evaluations : int
        Residual evaluations at most; a model drifting to a pole at infinity (a log that no
        linear model fits) stops here with the best model found.
    tol : float
        Stop when a step changes the cost and the scaled parameters by less than this,
        relatively (minpack's ftol and xtol).

    Returns
    -------
    (point, evaluations)
        The best point (None if ``x0`` itself is unusable) and the residual evaluations.

    The (N, p) Jacobian is reduced to its p x p Gram matrix by a compiled pass: scipy's minpack
    factorises the tall matrix with threaded LAPACK, which on 2 busy cores costs more than the
    rest of the step.
    """
    x, pt, evaluations = x0, trial(x0), 1
    if pt is None:
        return None, evaluations
    cost, damping, growth = tall.sum_squares(pt.residual), None, 2.0
    while evaluations < max_evaluations:
        jac = jacobian(x, pt)
        gram, grad = tall.gram(jac, jac), tall.gram(jac, pt.residual[:, None])[:, 0]
        scale = np.sqrt(np.diag(gram))
        scale[scale == 0] = 1.0
        gram_s, grad_s = gram / np.outer(scale, scale), grad / scale
        if np.max(np.abs(grad_s)) <= tol * np.sqrt(cost):  # minpack's gtol: J^T r _|_ r
            break
        damping = 1e-3 if damping is None else damping
        while evaluations < max_evaluations and damping < 1e16:  # else: no step shrinks it
            step_s = np.linalg.solve(gram_s + damping * np.eye(len(x)), -grad_s)
            x_new = x + step_s / scale
            new, evaluations = trial(x_new), evaluations + 1
            new_cost = np.inf if new is None else tall.sum_squares(new.residual)
            predicted = float(step_s @ (damping * step_s - grad_s))
            gain = (cost - new_cost) / predicted if predicted > 0 else -1.0
            if gain > 0:
                break
            damping, growth = damping * growth, growth * 2.0
        else:
            break
        small_step = np.linalg.norm(step_s) <= tol * (np.linalg.norm(x * scale) + tol)
        small_gain = cost - new_cost <= tol * cost and predicted <= tol * cost
        x, pt, cost = x_new, new, new_cost
        damping *= max(1 / 3, 1 - (2 * gain - 1) ** 3)
        growth = 2.0
        if small_step or small_gain:
            break
    return pt, evaluations


def _covariance(st: _Structure, den: np.ndarray, duty_ref: float, coeffs: np.ndarray,
                duty: np.ndarray, rpm: np.ndarray) -> np.ndarray:
    """Covariance of (den[1:], b_nz..b_0) from the Jacobian of the simulated output at the
    optimum, all parameters free, white measurement noise (an underestimate if it is coloured).
    NaN where the Jacobian is not finite."""
    n, nb = len(den) - 1, st.n_zeros + 1
    cache: dict = {}
    d = _design(st, den, duty, duty_ref, cache)
    parts = [_output_jacobian(st, den, duty, duty_ref, coeffs), d]
    if not st.free:
        parts.append(-np.einsum("i,ik->k", coeffs[:nb], cache[den.tobytes()][1])[:, None])
    jac = np.column_stack(parts)
    r = rpm - tall.dot(d, coeffs)
    sigma2 = tall.sum_squares(r) / max(len(rpm) - jac.shape[1], 1)
    gram = tall.gram(jac, jac)
    if not np.all(np.isfinite(gram)):
        return np.full((n + nb, n + nb), np.nan)
    scale = np.sqrt(np.diag(gram))
    scale[scale == 0] = 1.0
    w, v = np.linalg.eigh(gram / np.outer(scale, scale))
    keep = w > w[-1] * 1e-14
    cov = sigma2 * ((v[:, keep] / w[keep]) @ v[:, keep].T) / np.outer(scale, scale)
    order = list(range(n)) + [n + nb - 1 - j for j in range(nb)]  # den[1:], then num high first
    return cov[np.ix_(order, order)]


# ---------------------------------------------------------------- SRIVC initialisation


def _filtered(den: np.ndarray, n_zeros: int, dt_s: float, duty: np.ndarray, rpm: np.ndarray,
              rpm_model: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Regressors, instruments and target of one SRIVC step with the prefilter 1/A(s).

    A_true/A * rpm = B/A * duty + (offset and initial-state terms, free responses of 1/A): the
    rpm states use a first-order hold (rpm is a smooth signal sampled), duty a zero-order hold.
    """
    n, samples = len(den) - 1, len(duty)
    xu = sampling.states(den, dt_s, np.vstack([duty, np.ones(samples)]), n_zeros + 1)
    xy = sampling.states(den, dt_s, np.vstack([rpm, rpm_model]), n, first_order_hold=True)
    known = [*xu[:, 0], xu[0, 1], *sampling.free_responses(den, dt_s, samples)]
    phi = np.column_stack([*(-xy[::-1, 0]), *known])
    zeta = np.column_stack([*(-xy[::-1, 1]), *known])
    target = rpm - np.einsum("i,ik->k", den[:0:-1], xy[:, 0])  # s^n/A rpm = rpm - sum a_i s^i/A rpm
    return phi, zeta, target


def _srivc(den0: np.ndarray, n_zeros: int, dt_s: float, duty: np.ndarray, rpm: np.ndarray,
           iterations: int = 12) -> np.ndarray:
    """Refined IV iterations from the prefilter ``den0`` (the first is least squares); returns
    the A(s) whose simulation fits best (the initial state estimated)."""
    st = _Structure(n_zeros, dt_s, free=True)
    n = len(den0) - 1
    den, rpm_model = den0, rpm
    best = (np.inf, den0)
    for _ in range(iterations):
        phi, zeta, target = _filtered(den, n_zeros, dt_s, duty, rpm, rpm_model)
        scale = np.sqrt(np.einsum("ij,ij->j", phi, phi))
        gram = tall.gram(zeta, phi) / np.outer(scale, scale)
        rhs = tall.gram(zeta, target[:, None])[:, 0] / scale
        theta = np.linalg.lstsq(gram, rhs, rcond=1e-13)[0] / scale
        new = _stabilised(np.concatenate([[1.0], theta[:n]]))
        d = _design(st, new, duty, 0.0)
        rpm_model = tall.dot(d, tall.lstsq(d, rpm))
        cost = float(np.sum((rpm - rpm_model) ** 2))
        if cost < best[0]:
            best = (cost, new)
        if np.max(np.abs(new - den) / np.abs(new)) < 1e-4:  # the OE search polishes the rest
            break
        den = new
    return best[1]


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
    den0 = _srivc(_prefilter(n_poles, dt_s), n_zeros, dt_s, duty - np.mean(duty), rpm)
    if initial_state not in ("auto", "zero", "estimate"):
        raise ValueError(f"initial_state {initial_state!r}")
    free = _Structure(n_zeros, dt_s, free=True)
    if initial_state == "estimate":
        return _finish(_refine(free, den0, duty, rpm), duty, rpm)
    best = _refine(_Structure(n_zeros, dt_s, free=False), den0, duty, rpm)
    if initial_state == "auto":  # SRIVC with a free initial state is already near its optimum
        d = _design(free, den0, duty, float(np.mean(duty)))
        coeffs = tall.lstsq(d, rpm)
        r = rpm - tall.dot(d, coeffs)
        srivc_fit = _Refined(free, den0, 0.0, coeffs, tall.sum_squares(r), 0)
        if _bic(srivc_fit, len(rpm)) < _bic(best, len(rpm)):
            best = _refine(free, den0, duty, rpm)
    return _finish(best, duty, rpm)


@dataclass(frozen=True)
class _Refined:
    st: _Structure
    den: np.ndarray
    duty_ref: float
    coeffs: np.ndarray
    rss: float  # rpm^2
    evaluations: int


def _bic(f: _Refined, samples: int) -> float:
    """Schwarz's criterion: an estimated initial state must pay for its n - 1 extra parameters
    with log(samples) each, so a record that starts at rest keeps the zero-state model."""
    params = len(f.coeffs) + len(f.den) - 1 + (not f.st.free)
    return samples * np.log(max(f.rss, 1e-300) / samples) + params * np.log(samples)


def _finish(f: _Refined, duty: np.ndarray, rpm: np.ndarray) -> Estimate:
    st, nb = f.st, f.st.n_zeros + 1
    rpm_sim = tall.dot(_design(st, f.den, duty, f.duty_ref), f.coeffs)
    num = f.coeffs[nb - 1::-1].copy()
    cov = _covariance(st, f.den, f.duty_ref, f.coeffs, duty, rpm)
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
    st = _Structure(est.n_zeros, est.dt_s, est.initial_state == "estimate")
    return tall.dot(_design(st, est.den, duty, est.duty_ref), est.coeffs)


def compare(num: np.ndarray, den: np.ndarray, dt_s: float, duty: np.ndarray,
            rpm: np.ndarray) -> tuple[float, np.ndarray]:
    """Fit percent of G = num/den on a fresh record, as MATLAB's ``compare``: the rpm offset
    and initial state are fitted (least squares), the transfer function is not.

    Returns ``(fit_percent, rpm_sim)``.
    """
    num, den = np.asarray(num, float), np.asarray(den, float)
    duty_ref = float(np.mean(duty))
    d = _regressors(den, len(num) - 1, dt_s, duty, duty_ref, free=True)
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
