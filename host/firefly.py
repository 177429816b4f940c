"""Yang's firefly algorithm over PID gains, in a search space normalised to [0, 1] per gain.

Settings default to the paper's Table 1 (alpha 0.5, beta0 0.5, gamma 0.5, 50 fireflies, 50
generations, 3 dimensions).  They mean what Yang meant only in a normalised space: in raw
gain units gamma = 0.5 makes attraction vanish beyond ~2 units and alpha = 0.5 of the range
makes every move a random jump across the box.  So each gain is mapped to [0, 1] -- on a log
scale where its bounds span more than a decade -- and the algorithm runs there.

As in Yang's reference implementation (``fa_ndim.m``) the swarm is evaluated once per
generation (50 + 50 x 50 = 2 550 evaluations at the defaults) and sorted by brightness, and
each firefly is attracted by every brighter one, ``x_i += beta0 exp(-gamma r^2) (x_j - x_i)``.
Three choices differ from ``fa_ndim.m``, each from Yang's own description of the algorithm
(``Settings.reference`` restores the file's moves, for comparison):

* the moves are sequential: firefly i moves towards where j is now, after j's own moves this
  generation (``fa_ndim.m`` uses the generation's start positions), so the swarm follows its
  brighter members instead of where they were;
* the random step ``alpha_t eps_i`` is taken once per firefly and generation, with eps_i
  uniform in [-1, 1]^d, as in the update x_i(t+1) = x_i(t) + attraction + alpha_t eps_i
  (``fa_ndim.m`` adds ``alpha (rand - 1/2)`` inside the pairwise loop, so the dimmest firefly
  takes 49 random kicks a generation: a restart rather than a search);
* the brightest, which nothing attracts, "moves randomly": a step of ``alpha_t / 20`` at most
  per gain, kept only if it is not dimmer (its evaluation is one of the generation's 50).

Alpha is damped every generation, ``alpha_t = alpha f ** (t / generations)``, so it ends at
``f`` (default 0.001) of its start: a wide search first, a fine one at the end (Yang's
``alpha_new`` damps to ``1e-4 / 0.9``).  docs/tuning.md has the measurements behind each choice.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from host import jit


@dataclass(frozen=True)
class Settings:
    """Firefly parameters (the paper's Table 1 by default); ``alpha`` as a fraction of [0, 1].

    ``alpha_final_fraction``: alpha is damped geometrically to this fraction of its start over
    the generations (1: no damping).  ``reference``: the moves of Yang's ``fa_ndim.m`` as
    written (start positions, a random kick per pairwise move, the brightest still), with
    its ``alpha (rand - 1/2)``; see the module docstring.
    """

    n_fireflies: int = 50
    generations: int = 50
    alpha: float = 0.5
    beta0: float = 0.5
    gamma: float = 0.5
    alpha_final_fraction: float = 0.001
    reference: bool = False

    @property
    def evaluations(self) -> int:
        return self.n_fireflies * (self.generations + 1)


@dataclass(frozen=True)
class Bounds:
    """Per-gain search bounds in physical units; ``log`` where the unit interval maps
    logarithmically (bounds > 0 spanning more than a decade)."""

    lower: np.ndarray
    upper: np.ndarray
    log: np.ndarray

    @classmethod
    def from_ranges(cls, lower, upper) -> Bounds:
        lo, hi = np.asarray(lower, float), np.asarray(upper, float)
        if lo.shape != hi.shape or not np.all(np.isfinite(lo) & np.isfinite(hi) & (hi > lo)):
            raise ValueError("each bound needs finite lower < upper")
        if np.any(lo < 0):
            raise ValueError("gain bounds must be >= 0")
        return cls(lo, hi, (lo > 0) & (hi > 10.0 * lo))

    def to_gains(self, unit: np.ndarray) -> np.ndarray:
        """Points of [0, 1]^d (rows) -> gains."""
        u = np.clip(unit, 0.0, 1.0)
        lin = self.lower + u * (self.upper - self.lower)
        with np.errstate(divide="ignore", invalid="ignore"):
            logs = np.exp(np.log(self.lower) + u * np.log(self.upper / self.lower))
        return np.where(self.log, logs, lin)

    def to_unit(self, gains: np.ndarray) -> np.ndarray:
        g = np.clip(np.asarray(gains, float), self.lower, self.upper)
        lin = (g - self.lower) / (self.upper - self.lower)
        with np.errstate(divide="ignore", invalid="ignore"):
            logs = np.log(g / self.lower) / np.log(self.upper / self.lower)
        return np.where(self.log, logs, lin)


@dataclass(frozen=True)
class Result:
    """The best gains found, their cost, and how the search went.

    ``best_cost_per_generation[k]`` is the best cost after generation k (0: the initial
    swarm); ``last_improvement`` the generation of the last improvement of the best.
    """

    gains: np.ndarray
    cost: float
    evaluations: int
    best_cost_per_generation: np.ndarray
    last_improvement: int


def minimise(cost: Callable[[np.ndarray], np.ndarray], bounds: Bounds,
             settings: Settings | None = None, seed: int | None = 0,
             progress: Callable[[int, int], None] | None = None) -> Result:
    """Minimise ``cost`` (gains of shape (N, d) -> costs (N,)) over ``bounds``.

    Reproducible for a given ``seed`` (numpy Generator).  ``progress(done, total)`` is called
    after each generation's evaluation.
    """
    settings = Settings() if settings is None else settings
    rng = np.random.default_rng(seed)
    n, dims = settings.n_fireflies, bounds.lower.size
    x = rng.random((n, dims))  # Yang's uniform random start
    costs = _evaluate(cost, bounds, x)
    best_x, best_c = x[np.argmin(costs)].copy(), float(np.min(costs))
    history, last = [best_c], 0
    if progress:
        progress(1, settings.generations + 1)
    for gen in range(1, settings.generations + 1):
        order = np.argsort(costs, kind="stable")
        x, costs = np.ascontiguousarray(x[order]), np.ascontiguousarray(costs[order])
        alpha = settings.alpha * settings.alpha_final_fraction ** (gen / settings.generations)
        if settings.reference:
            _move_reference(x, costs, alpha, settings.beta0, settings.gamma,
                            rng.random((n, n, dims)) - 0.5)
        else:
            brightest, brightest_cost = x[0].copy(), costs[0]
            _move(x, costs, alpha, settings.beta0, settings.gamma,
                  2.0 * rng.random((n, dims)) - 1.0)
        costs = _evaluate(cost, bounds, x)
        if not settings.reference and costs[0] > brightest_cost:  # its walk failed: undo
            x[0], costs[0] = brightest, brightest_cost
        k = int(np.argmin(costs))
        if costs[k] < best_c:
            best_x, best_c, last = x[k].copy(), float(costs[k]), gen
        history.append(best_c)
        if progress:
            progress(gen + 1, settings.generations + 1)
    return Result(bounds.to_gains(best_x[None, :])[0], best_c, settings.evaluations,
                  np.array(history), last)


def _evaluate(cost, bounds: Bounds, x: np.ndarray) -> np.ndarray:
    c = np.asarray(cost(bounds.to_gains(x)), dtype=float)
    return np.where(np.isfinite(c), c, np.inf)


_BRIGHTEST_STEP = 1.0 / 20.0  # the brightest's random step, as a fraction of alpha_t


@jit.kernel
def _move(x, costs, alpha, beta0, gamma, eps):
    """One generation's moves in place, on a swarm sorted by cost (see the module docstring):
    each firefly towards every brighter one where that one is now, then one random step
    ``alpha eps_i`` for each that moved; the brightest a step of ``alpha eps_0 / 20``; then
    clipped into [0, 1]."""
    n, dims = x.shape
    for j in range(n):
        for i in range(j + 1, n):
            if costs[i] > costs[j]:
                beta = _attraction(x, i, x, j, beta0, gamma)
                for m in range(dims):
                    x[i, m] += beta * (x[j, m] - x[i, m])
    for i in range(n):
        scale = alpha if costs[i] > costs[0] else alpha * _BRIGHTEST_STEP if i == 0 else 0.0
        for m in range(dims):
            x[i, m] = min(max(x[i, m] + scale * eps[i, m], 0.0), 1.0)


@jit.kernel
def _move_reference(x, costs, alpha, beta0, gamma, jitter):
    """One generation of ``fa_ndim.m``'s ``ffa_move`` in place, on a swarm sorted by cost:
    each firefly moves towards every brighter one's start position,
    ``x_i += beta0 exp(-gamma r^2) (x_j - x_i) + alpha (rand - 1/2)``; then clipped into
    [0, 1]."""
    n, dims = x.shape
    x_old = x.copy()
    for j in range(n):
        for i in range(n):
            if costs[i] > costs[j]:
                beta = _attraction(x, i, x_old, j, beta0, gamma)
                for m in range(dims):
                    x[i, m] += beta * (x_old[j, m] - x[i, m]) + alpha * jitter[j, i, m]
    for i in range(n):
        for m in range(dims):
            x[i, m] = min(max(x[i, m], 0.0), 1.0)


@jit.kernel
def _attraction(x, i, towards, j, beta0, gamma):
    """``beta0 exp(-gamma r^2)``, r the distance from ``x[i]`` to ``towards[j]``."""
    r2 = 0.0
    for m in range(x.shape[1]):
        r2 += (x[i, m] - towards[j, m]) ** 2
    return beta0 * math.exp(-gamma * r2)
