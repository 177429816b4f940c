"""The output-error model, its sensitivities and the search for its best A(s).

The model is rpm = rpm_ref + B(s)/A(s) (duty - duty_ref), simulated exactly for a zero-order
hold, plus the free response of an initial state. Operating point: the duty reference is the
mean duty of the segment (or, for a record that starts at rest, a parameter of the search); the
rpm offset and the initial state are estimated with the model (linear parameters), so a log
need not start in steady state.

The Levenberg-Marquardt search (`refine`) runs over A(s) only: B(s), the rpm offset and the
initial state are solved exactly at every step (variable projection). The Jacobian is
analytic in the modal form (`_output_jacobian`), by central differences where poles cluster.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from host import jit
from host.identify import sampling, tall

# ---------------------------------------------------------------- the output-error model


def regressors(den: np.ndarray, n_zeros: int, dt_s: float, duty: np.ndarray, duty_ref: float,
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


@dataclass(frozen=True)
class Structure:
    """What is fitted: orders, the sample period and how the record starts."""

    n_zeros: int
    dt_s: float
    free: bool  # True: initial state estimated; False: at rest at duty_ref before the record


def design(st: Structure, den: np.ndarray, duty: np.ndarray, duty_ref: float,
           cache: dict | None = None) -> np.ndarray:
    return regressors(den, st.n_zeros, st.dt_s, duty, duty_ref, st.free, cache)


def _unpack(st: Structure, x: np.ndarray, duty_ref: float) -> tuple[np.ndarray, float]:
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


def _output_jacobian(st: Structure, den: np.ndarray, duty: np.ndarray, duty_ref: float,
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


def _output_jacobian_fd(st: Structure, den: np.ndarray, duty: np.ndarray, duty_ref: float,
                        coeffs: np.ndarray) -> np.ndarray:
    """`_output_jacobian` by central differences in the den coefficients."""
    cols = []
    for i in range(1, len(den)):
        h = 1e-6 * max(abs(den[i]), 1e-3)
        up, down = den.copy(), den.copy()
        up[i] += h
        down[i] -= h
        cols.append((design(st, up, duty, duty_ref) @ coeffs
                     - design(st, down, duty, duty_ref) @ coeffs) / (2 * h))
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


@dataclass(frozen=True)
class Refined:
    """What `refine` found: the best A(s), with its duty_ref and linear parameters."""

    st: Structure
    den: np.ndarray
    duty_ref: float
    coeffs: np.ndarray
    rss: float  # rpm^2
    evaluations: int


def _trial(st: Structure, x: np.ndarray, duty_ref0: float, duty: np.ndarray, rpm: np.ndarray,
           cache: dict) -> _Point | None:
    """The model at ``x`` and its residual, or None when it is not numerically usable (an
    overflowing or non-finite A(s), simulation or least-squares solution)."""
    with np.errstate(all="ignore"):
        den, duty_ref = _unpack(st, x, duty_ref0)
        if not (np.all(np.isfinite(den)) and np.isfinite(duty_ref)):
            return None
        d = design(st, den, duty, duty_ref, cache)
        coeffs = tall.lstsq(d, rpm)
        r = rpm - tall.dot(d, coeffs)
    if not np.all(np.isfinite(r)):
        return None
    return _Point(den, duty_ref, d, coeffs, r)


def _search_jacobian(st: Structure, x: np.ndarray, pt: _Point, duty: np.ndarray,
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


def refine(st: Structure, den0: np.ndarray, duty: np.ndarray, rpm: np.ndarray) -> Refined:
    """Output-error refinement: minimise ||rpm - simulated rpm||^2 over A(s) (and, for a record
    that starts at rest, over the duty it rests at); the numerator, rpm offset and initial
    state are solved exactly for each (variable projection)."""
    duty_ref0 = float(np.mean(duty))
    cache: dict = {}

    def trial(x: np.ndarray) -> _Point | None:
        return _trial(st, x, duty_ref0, duty, rpm, cache)

    def jacobian(x: np.ndarray, pt: _Point) -> np.ndarray:
        design(st, pt.den, duty, pt.duty_ref, cache)  # the cache holds this A(s) again
        with np.errstate(all="ignore"):
            jac = _search_jacobian(st, x, pt, duty, cache)
        return np.where(np.isfinite(jac), jac, 0.0)

    x0 = _factors_from_poles(np.roots(den0))
    if not st.free:
        x0 = np.append(x0, duty_ref0)
    pt, evaluations = _levenberg_marquardt(trial, jacobian, x0)
    if pt is None:
        raise ArithmeticError("the output-error search found no numerically usable model")
    return Refined(st, pt.den, pt.duty_ref, pt.coeffs, tall.sum_squares(pt.residual),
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


def covariance(st: Structure, den: np.ndarray, duty_ref: float, coeffs: np.ndarray,
               duty: np.ndarray, rpm: np.ndarray) -> np.ndarray:
    """Covariance of (den[1:], b_nz..b_0) from the Jacobian of the simulated output at the
    optimum, all parameters free, white measurement noise (an underestimate if it is coloured).
    NaN where the Jacobian is not finite."""
    n, nb = len(den) - 1, st.n_zeros + 1
    cache: dict = {}
    d = design(st, den, duty, duty_ref, cache)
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
