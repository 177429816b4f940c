"""The filters 1/A(s), s/A(s), ... sampled with a hold: states from rest, free responses.

Each pole is simulated as its own first-order mode, lam = exp(p dt) computed directly
(`modes`); where poles cluster, in the complex Schur coordinates of the companion-form filter
1/A(s), whose sampled state transition is triangular, so every state is a chain of first-order
recursions (`_sample`). Neither path ever forms the discrete polynomial A_d(z): at 1 kHz the
discrete poles of a slow motor lie within 1e-4 of z = 1, where the coefficients of A_d(z)
cannot be rounded without moving those poles by per cents.

The recursions over samples are numba kernels (`host.jit`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg

from host import jit


@dataclass(frozen=True)
class _Sampled:
    """The companion-form filter 1/A(s) sampled with a hold, in complex Schur coordinates.

    ``x = Re(basis @ xi)`` are the states w, w', ..., w^(n-1) of w = v/A(s);
    ``xi[k+1] = phi @ xi[k] + gamma_now * v[k] + gamma_next * v[k+1]``.
    """

    basis: np.ndarray  # (n, n) unitary
    phi: np.ndarray  # (n, n) upper triangular
    gamma_now: np.ndarray  # (n,)
    gamma_next: np.ndarray  # (n,), zero for a zero-order hold


def _companion(den: np.ndarray) -> np.ndarray:
    n = len(den) - 1
    a_c = np.zeros((n, n))
    a_c[np.arange(n - 1), np.arange(1, n)] = 1.0
    a_c[-1] = -den[:0:-1]
    return a_c


def _expm(m: np.ndarray) -> np.ndarray:
    """exp(m) of a small matrix by scaling, a degree-18 Taylor series and squaring.

    Here ||m|| is about |pole| * dt << 1, so the series alone is exact to rounding; scipy's
    expm costs milliseconds per call where its threaded BLAS competes for 2 busy cores.
    """
    squarings = max(0, int(np.ceil(np.log2(max(np.abs(m).sum(axis=0).max(), 1e-300) / 0.5))))
    m = m / 2.0**squarings
    e = np.eye(len(m), dtype=m.dtype)
    for k in range(18, 0, -1):  # Horner: I + m/1 (I + m/2 (I + ...))
        e = np.eye(len(m), dtype=m.dtype) + (m @ e) / k
    for _ in range(squarings):
        e = e @ e
    return e


def _sample(den: np.ndarray, dt_s: float, first_order_hold: bool = False) -> _Sampled:
    """Sample 1/A(s) exactly for a zero-order hold (or a first-order hold) on its input."""
    n = len(den) - 1
    t_c, basis = linalg.schur(_companion(den), output="complex")
    b_c = basis.conj()[-1]  # basis^H @ e_(n-1)
    size = n + 2 if first_order_hold else n + 1
    m = np.zeros((size, size), complex)
    m[:n, :n] = t_c * dt_s
    m[:n, n] = b_c * dt_s
    if first_order_hold:
        m[n, n + 1] = 1.0
    e = _expm(m)
    if not first_order_hold:
        return _Sampled(basis, np.triu(e[:n, :n]), e[:n, n], np.zeros(n, complex))
    return _Sampled(basis, np.triu(e[:n, :n]), e[:n, n] - e[:n, n + 1], e[:n, n + 1])


def _schur_states(sampled: _Sampled, v: np.ndarray, rows: int) -> np.ndarray:
    """The first ``rows`` companion states Re(basis @ xi) from rest, (rows, columns, samples),
    for each row of ``v``."""
    out = np.zeros((rows,) + v.shape)
    _schur_kernel(sampled.phi, sampled.gamma_now, sampled.gamma_next,
                  np.ascontiguousarray(sampled.basis[:rows]), np.ascontiguousarray(v, float), out)
    return out


@jit.kernel
def _schur_kernel(phi, g_now, g_next, basis, v, out):
    """xi[k] = phi xi[k-1] + g_now v[k-1] + g_next v[k] (xi[0] = 0), phi upper triangular;
    out[r, c, k] = Re(basis[r] @ xi[k])."""
    n = phi.shape[0]
    xi = np.zeros(n, np.complex128)
    for c in range(v.shape[0]):
        xi[:] = 0
        for k in range(1, v.shape[1]):
            for i in range(n):  # top down: row i reads only old rows j >= i
                acc = g_now[i] * v[c, k - 1] + g_next[i] * v[c, k]
                for j in range(i, n):
                    acc += phi[i, j] * xi[j]
                xi[i] = acc
            for r in range(out.shape[0]):
                total = 0.0
                for j in range(n):
                    total += basis[r, j].real * xi[j].real - basis[r, j].imag * xi[j].imag
                out[r, c, k] = total


def cexpm1(z: np.ndarray) -> np.ndarray:
    """exp(z) - 1 without cancellation for small complex z."""
    x, y = z.real, z.imag
    return np.expm1(x) * np.cos(y) - 2.0 * np.sin(y / 2.0) ** 2 + 1j * np.exp(x) * np.sin(y)


@dataclass(frozen=True)
class Modes:
    """1/A(s) as a sum of first-order modes 1/(s - p), one per real pole or conjugate pair.

    States: ``x_j = sum_i Re(weight[j, i] * m_i)`` with ``m_i[k] = lam_i m_i[k-1]
    + g_next_i v[k] + g_now_i v[k-1]``.
    """

    poles: np.ndarray  # rad/s, one per real pole or conjugate pair (imag >= 0)
    lam: np.ndarray
    weight: np.ndarray  # (n, modes): p^j / A'(p), doubled for a pair
    g_now: np.ndarray
    g_next: np.ndarray


def modes(den: np.ndarray, dt_s: float, first_order_hold: bool) -> Modes | None:
    """The modal form, or None when poles are too close for partial fractions to be accurate."""
    poles = np.roots(den)
    n = len(poles)
    gap = np.abs(poles[:, None] - poles[None, :]) + np.diag(np.full(n, np.inf))
    size = np.maximum(np.abs(poles)[:, None], np.abs(poles)[None, :])
    if n > 1 and np.min(gap / size) < 1e-3:
        return None
    keep = poles.imag >= 0
    is_pair = np.abs(poles.imag) > 1e-9 * np.abs(poles)
    residue = 1.0 / np.polyval(np.polyder(den), poles)
    p, pdt = poles[keep], poles[keep] * dt_s
    weight = (p[None, :] ** np.arange(n)[:, None]) * residue[keep] * np.where(is_pair[keep], 2, 1)
    e = cexpm1(pdt)
    g0 = e / p  # the integral of exp(p (dt - tau)) over a sample, s
    g1 = (e - pdt) / (p * pdt) if first_order_hold else np.zeros_like(g0)
    return Modes(p.astype(complex), e + 1.0, weight.astype(complex), g0 - g1, g1)


def _modal_states(m: Modes, v: np.ndarray, rows: int) -> np.ndarray:
    out = np.zeros((rows,) + v.shape)
    _modal_kernel(m.lam, m.g_now, m.g_next, np.ascontiguousarray(m.weight[:rows], complex),
                  np.ascontiguousarray(v, float), out)
    return out


@jit.kernel
def _modal_kernel(lam, g_now, g_next, weight, v, out):
    """out[j, c, k] += Re(weight[j, i] m_i[c, k]) summed over the modes i, where
    m_i[c, k] = lam_i m_i[c, k-1] + g_next_i v[c, k] + g_now_i v[c, k-1], from rest."""
    for i in range(lam.shape[0]):
        for c in range(v.shape[0]):
            m = 0j
            before = 0.0
            for k in range(v.shape[1]):
                m = lam[i] * m + g_next[i] * v[c, k] + g_now[i] * before
                before = v[c, k]
                for j in range(out.shape[0]):
                    out[j, c, k] += weight[j, i].real * m.real - weight[j, i].imag * m.imag


@jit.kernel
def _powers_kernel(lam, out):
    """out[i, k] = lam_i^k: the sampled free response of each mode."""
    for i in range(lam.shape[0]):
        z = 1.0 + 0j
        for k in range(out.shape[1]):
            out[i, k] = z
            z *= lam[i]


def states(den: np.ndarray, dt_s: float, v: np.ndarray, rows: int,
           first_order_hold: bool = False) -> np.ndarray:
    """States w, w', ... (the first ``rows``) of w = v/A(s) from rest, for each row of ``v``:
    (rows, columns, samples). Modal when the poles are apart, Schur coordinates otherwise."""
    m = modes(den, dt_s, first_order_hold)
    if m is not None:
        return _modal_states(m, v, rows)
    return _schur_states(_sample(den, dt_s, first_order_hold), v, rows)


def free_responses(den: np.ndarray, dt_s: float, samples: int) -> np.ndarray:
    """A basis (n, samples) of the free responses of 1/A(s), sampled."""
    m = modes(den, dt_s, False)
    n = len(den) - 1
    if m is None:  # the states of an impulse response are free responses (x_j = e0' A^j x)
        v = np.zeros((1, samples + 1))
        v[0, 0] = 1.0
        return states(den, dt_s, v, n)[:, 0, 1:]
    powers = mode_powers(m, samples)
    rows = []
    for lam, z in zip(m.lam, powers, strict=True):  # one real sequence per real pole, two per pair
        rows += [z.real] if lam.imag == 0 else [z.real, z.imag]
    return np.vstack(rows)


def mode_powers(m: Modes, samples: int) -> np.ndarray:
    """lam_i^k for k < samples, (modes, samples) complex."""
    out = np.empty((len(m.lam), samples), complex)
    _powers_kernel(np.asarray(m.lam, complex), out)
    return out
