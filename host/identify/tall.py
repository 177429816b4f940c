"""Products and least squares of tall, thin matrices (samples by a few columns), compiled.

They are numba kernels (`host.jit`) rather than numpy's BLAS calls: OpenBLAS's threads,
fighting for 2 busy cores, cost more than the arithmetic.
"""

from __future__ import annotations

import numpy as np

from host import jit


def gram(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a.T @ b for tall a (N, p) and b (N, q), in one compiled pass: OpenBLAS's threads cost
    milliseconds on these thin products when they compete for 2 busy cores."""
    out = np.zeros((a.shape[1], b.shape[1]))
    _gram_kernel(np.ascontiguousarray(a, float), np.ascontiguousarray(b, float), out)
    return out


def sum_squares(x: np.ndarray) -> float:
    """x @ x without BLAS: OpenBLAS threads a long dot product, and its idle threads then spin
    for milliseconds on the cores the rest of the fit needs."""
    return float(np.einsum("i,i->", x, x))


def dot(a: np.ndarray, c: np.ndarray) -> np.ndarray:
    """a @ c for tall a (N, p) and c (p,), compiled (see `gram`)."""
    return matmul(a, c[:, None])[:, 0]


def matmul(a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """a @ w for tall a (N, p) and small w (p, q), compiled (see `gram`)."""
    out = np.zeros((a.shape[0], w.shape[1]))
    _matmul_kernel(np.ascontiguousarray(a, float), np.ascontiguousarray(w, float), out)
    return out


@jit.kernel
def _gram_kernel(a, b, out):
    for k in range(a.shape[0]):
        for i in range(a.shape[1]):
            aki = a[k, i]
            for j in range(b.shape[1]):
                out[i, j] += aki * b[k, j]


@jit.kernel
def _matmul_kernel(a, w, out):
    for k in range(a.shape[0]):
        for i in range(a.shape[1]):
            aki = a[k, i]
            for j in range(w.shape[1]):
                out[k, j] += aki * w[i, j]


def lstsq(d: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Least squares by the scaled Gram matrix and one refinement step (rank-deficiency safe),
    for one right-hand side ``y`` (N,) or several (N, q).

    Faster than LAPACK's lstsq on a tall, thin matrix; the refinement step restores the
    accuracy lost by squaring.  Non-finite data give NaN coefficients, not an exception, so a
    search can reject the trial model that produced them.
    """
    rhs = y.reshape(len(y), -1)
    dtd = gram(d, d)
    if not (np.all(np.isfinite(dtd)) and np.all(np.isfinite(rhs))):
        return np.full((d.shape[1],) + y.shape[1:], np.nan)
    scale = np.sqrt(np.diag(dtd))
    scale[scale == 0] = 1.0
    w, v = np.linalg.eigh(dtd / np.outer(scale, scale))
    keep = w > w[-1] * 1e-13
    pinv = (v[:, keep] / w[keep]) @ v[:, keep].T / np.outer(scale, scale)  # (D^T D)^+
    c = pinv @ gram(d, rhs)
    c += pinv @ gram(d, rhs - matmul(d, c))
    return c.reshape((d.shape[1],) + y.shape[1:])
