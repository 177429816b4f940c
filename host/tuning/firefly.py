"""Yang's firefly algorithm over PID gains, in a search space normalised to [0, 1] per gain.

The swarm's parameters are the paper's Table 1 (alpha 0.5, beta0 0.5, gamma 0.5, 50
fireflies, 3 dimensions).  They mean what Yang meant only in a normalised space: in raw
gain units gamma = 0.5 makes attraction vanish beyond ~2 units and alpha = 0.5 of the range
makes every move a random jump across the box.  So each gain is mapped to [0, 1] -- on a log
scale where its bounds span more than a decade -- and the algorithm runs there.

As in Yang's reference implementation (``fa_ndim.m``) the swarm is evaluated once per
generation (50 + 50 x 50 = 2 550 evaluations for Table 1's 50 generations) and sorted by
brightness, and each firefly is attracted by every brighter one,
``x_i += beta0 exp(-gamma r^2) (x_j - x_i)``.  Three choices differ from ``fa_ndim.m``, each
from Yang's own description of the algorithm (``Settings.reference`` restores the file's
moves, for comparison):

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
``alpha_new`` damps to ``1e-4 / 0.9``).

One swarm lands in a poor basin from some seeds, and the cost's lowest points are isolated
(rippled by the speed's 1/16 rpm quantisation), which a search that models the cost as smooth
averages over.  So the default search (`Settings()`) runs three small swarms side by side from
independent seeds and then differential evolution from their fireflies (`_polish_de`), whose
greedy one-to-one choice keeps any low point it samples; a covariance-matrix-adaptation
evolution strategy (`_polish`) is the other polish.  ``polish_islands`` splits the DE into
populations that never mix, each in its own box if ``floors`` narrow it (the ride's search
keeps one island to PIDs, so that a broad PI plateau cannot take every member).
`Settings.table1` is the paper's single run.  docs/tuning.md has the measurements behind each
choice.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from host import jit


@dataclass(frozen=True)
class Settings:
    """The search's parameters; ``alpha`` as a fraction of [0, 1].

    `host tune`'s search (the defaults): ``starts`` swarms of ``n_fireflies`` run
    ``generations`` generations side by side from independent seeds (Table 1's alpha, beta0
    and gamma; alpha damped geometrically to ``alpha_final_fraction`` of its start, 1: no
    damping), then the polish refines their final fireflies, ``polish_steps`` steps of
    ``polish_points`` evaluations each.  ``polish_method`` "de" (`_polish_de`): differential
    evolution from the ``polish_points`` best fireflies, mutation factor drawn uniformly from
    ``polish_f`` each step, crossover probability ``polish_cr``, in ``polish_islands``
    populations that never mix (island j: swarms j, j + islands, ...; `minimise`'s ``floors``
    may narrow each one's box).  "cmaes" (`_polish`): CMA-ES
    from the best ``polish_centres`` swarms' best, initial standard deviation ``polish_step``
    of the unit box, stopping once every deviation is under ``polish_min_step``.
    `table1` is the paper's configuration, one swarm of 50 fireflies over 50 generations.
    ``reference``: Yang's ``fa_ndim.m`` as written, one swarm of its moves (start positions, a
    random kick per pairwise move with its ``alpha (rand - 1/2)``, the brightest still) and
    nothing else: ``starts`` and the polish do not apply.
    """

    n_fireflies: int = 17
    generations: int = 10
    alpha: float = 0.5
    beta0: float = 0.5
    gamma: float = 0.5
    alpha_final_fraction: float = 0.1
    reference: bool = False
    starts: int = 3
    polish_steps: int = 39
    polish_points: int = 51
    polish_method: str = "de"
    polish_f: tuple[float, float] = (0.5, 1.0)
    polish_cr: float = 0.9
    polish_islands: int = 1
    polish_centres: int = 1
    polish_step: float = 0.05
    polish_min_step: float = 1e-6

    def __post_init__(self):
        if self.polish_method not in ("de", "cmaes"):
            raise ValueError(f"polish_method {self.polish_method!r}: want 'de' or 'cmaes'")
        if not 1 <= self.polish_islands <= self.swarms:
            raise ValueError(f"polish_islands {self.polish_islands}: want 1..{self.swarms}")
        if (self.polish_method == "de" and self.polish_steps and not self.reference
                and min(self.polish_points // self.polish_islands,
                        self.starts // self.polish_islands * self.n_fireflies) < 3):
            raise ValueError("differential evolution needs a population of 3 at least")

    @classmethod
    def table1(cls, **changes) -> Settings:
        """The paper's configuration: one swarm of Table 1 (50 fireflies, 50 generations, alpha
        damped to 0.001 of its start), no restarts, no polish."""
        return cls(**{"n_fireflies": 50, "generations": 50, "alpha_final_fraction": 0.001,
                      "starts": 1, "polish_steps": 0, **changes})

    @property
    def swarms(self) -> int:
        return 1 if self.reference else self.starts

    @property
    def polish_budget(self) -> int:
        """The most evaluations the polish may take (CMA-ES stops early once converged)."""
        if self.reference or not self.polish_steps:
            return 0
        if self.polish_method == "de":  # each island its polish_points // islands best
            islands = self.polish_islands
            return self.polish_steps * islands * min(
                self.polish_points // islands, self.starts // islands * self.n_fireflies)
        return self.polish_steps * self.polish_points * min(self.polish_centres, self.starts)

    @property
    def progress_steps(self) -> int:
        """How many times `minimise` calls ``progress``: each generation, each polish step."""
        return self.generations + 1 + (0 if self.reference else self.polish_steps)

    @property
    def evaluations(self) -> int:
        """The most evaluations a run takes."""
        return self.swarms * self.n_fireflies * (self.generations + 1) + self.polish_budget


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

    ``best_cost_per_generation[k]`` is the best cost of the swarms after generation k (0: the
    initial swarms); ``last_improvement`` the generation of the last improvement of that;
    ``swarm_costs`` each swarm's best before the polish (``cost`` is at most their minimum).
    """

    gains: np.ndarray
    cost: float
    evaluations: int
    best_cost_per_generation: np.ndarray
    last_improvement: int
    swarm_costs: np.ndarray


def minimise(cost: Callable[[np.ndarray], np.ndarray], bounds: Bounds,
             settings: Settings | None = None, seed: int | None = 0,
             progress: Callable[[int, int], None] | None = None,
             given: np.ndarray | None = None, floors: np.ndarray | None = None) -> Result:
    """Minimise ``cost`` (gains of shape (N, d) -> costs (N,)) over ``bounds``.

    ``settings.starts`` swarms run side by side (one call of ``cost`` per generation for all
    of them), then the polish (``settings.polish_method``) refines their results.
    Reproducible for a given ``seed`` (numpy Generators; the first swarm's stream is
    ``default_rng(seed)``, so the first of ``starts`` swarms is the single run of the same
    swarm settings).
    ``progress(done, total)`` is called after each generation's and each polish step's
    evaluation.  ``given`` gain sets (rows; clipped to the bounds; at most ``n_fireflies``) take
    the place of the first random fireflies of every swarm, so that each swarm searches from
    known sets (the textbook rules') as well as from random ones; the random streams are
    drawn as without them.  ``floors`` (``polish_islands`` rows of d, in [0, 1); None: zeros)
    narrow each island's box: swarm s, of island s % ``polish_islands``, and that island's DE
    search ``[floor, 1]`` of each unit coordinate (the moves run in the island's own [0, 1]^d,
    mapped onto it), so one island can be kept out of a region that would take every member.
    """
    settings = Settings() if settings is None else settings
    n, dims = settings.n_fireflies, bounds.lower.size
    starts = settings.swarms
    polish_steps = 0 if settings.reference else settings.polish_steps
    total = settings.progress_steps
    islands = settings.polish_islands
    floors = np.zeros((islands, dims)) if floors is None else np.asarray(floors, float)
    if floors.shape != (islands, dims) or not np.all((floors >= 0) & (floors < 1)):
        raise ValueError(f"floors: want {islands} rows of {dims} values in [0, 1)")
    low = floors[np.arange(starts) % islands][:, None, :]  # each swarm's floor

    def box(y):  # a swarm's own coordinates -> the unit box
        return low + (1.0 - low) * y

    rngs = [np.random.default_rng(seed)] + [
        np.random.default_rng(child) for child in np.random.SeedSequence(seed).spawn(starts - 1)]
    x = np.stack([rng.random((n, dims)) for rng in rngs])  # Yang's uniform random start
    if given is not None and len(given):
        unit = bounds.to_unit(np.atleast_2d(given))[:n]
        x[:, :len(unit)] = np.clip((unit[None] - low) / (1.0 - low), 0.0, 1.0)
    costs = _evaluate(cost, bounds, box(x).reshape(-1, dims)).reshape(starts, n)
    evaluations = x.shape[0] * n
    best_x, best_c = _best(box(x), costs)
    history, last = [best_c], 0
    if progress:
        progress(1, total)
    for gen in range(1, settings.generations + 1):
        alpha = settings.alpha * settings.alpha_final_fraction ** (gen / settings.generations)
        kept = []
        for k, rng in enumerate(rngs):
            order = np.argsort(costs[k], kind="stable")
            x[k], costs[k] = x[k][order], costs[k][order]
            xk = np.ascontiguousarray(x[k])
            if settings.reference:
                _move_reference(xk, costs[k], alpha, settings.beta0, settings.gamma,
                                rng.random((n, n, dims)) - 0.5)
            else:
                kept.append((xk[0].copy(), costs[k, 0]))
                _move(xk, costs[k], alpha, settings.beta0, settings.gamma,
                      2.0 * rng.random((n, dims)) - 1.0)
            x[k] = xk
        costs = _evaluate(cost, bounds, box(x).reshape(-1, dims)).reshape(starts, n)
        evaluations += starts * n
        for k, (brightest, brightest_cost) in enumerate(kept):
            if costs[k, 0] > brightest_cost:  # its walk failed: undo
                x[k, 0], costs[k, 0] = brightest, brightest_cost
        gen_x, gen_c = _best(box(x), costs)
        if gen_c < best_c:
            best_x, best_c, last = gen_x, gen_c, gen
        history.append(best_c)
        if progress:
            progress(gen + 1, total)
    swarm_best = np.argmin(costs, axis=1)
    centres = box(x)[np.arange(starts), swarm_best].copy()
    swarm_costs = costs[np.arange(starts), swarm_best].copy()
    if polish_steps and settings.polish_method == "de":
        px, pc, used = _polish_de(cost, bounds, x, costs, settings, floors,
                                  rngs[0], None if progress is None else lambda step: progress(
                                      settings.generations + 1 + step, total))
        evaluations += used
        if pc < best_c:
            best_x, best_c = px, pc
    elif polish_steps:
        chosen = np.argsort(swarm_costs, kind="stable")[:settings.polish_centres]
        centres, centre_costs, used = _polish(
            cost, bounds, centres[chosen], swarm_costs[chosen], settings, rngs[0],
            None if progress is None else lambda step: progress(
                settings.generations + 1 + step, total))
        evaluations += used
        k = int(np.argmin(centre_costs))
        if centre_costs[k] < best_c:
            best_x, best_c = centres[k].copy(), float(centre_costs[k])
    return Result(bounds.to_gains(best_x[None, :])[0], best_c, evaluations,
                  np.array(history), last, swarm_costs)


def _best(x: np.ndarray, costs: np.ndarray) -> tuple[np.ndarray, float]:
    k, i = np.unravel_index(int(np.argmin(costs)), costs.shape)
    return x[k, i].copy(), float(costs[k, i])


def _polish(cost, bounds: Bounds, centres: np.ndarray, centre_costs: np.ndarray,
            settings: Settings, rng: np.random.Generator, step_done) -> tuple:
    """CMA-ES (Hansen's (mu/mu_w, lambda), rank-one and rank-mu updates) from each centre
    (rows of [0, 1]^d), all sampled in one call of ``cost`` per step: ``polish_points``
    samples a step, initial step size ``polish_step``.  Samples outside [0, 1]^d are clipped
    and enter the update where they were evaluated.  A centre stops once its largest
    standard deviation falls under ``polish_min_step``; each keeps the best point it saw.
    Returns those points, their costs and the evaluations used.
    """
    k, n = centres.shape
    lam = settings.polish_points
    mu = lam // 2
    w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w /= w.sum()
    mueff = 1.0 / float(np.sum(w * w))
    cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
    cs = (mueff + 2) / (n + mueff + 5)
    c1 = 2 / ((n + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
    damps = 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (n + 1)) - 1) + cs
    chi_n = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n * n))
    mean = centres.copy()
    sigma = np.full(k, settings.polish_step)
    cov = np.repeat(np.eye(n)[None], k, axis=0)
    basis = cov.copy()  # B * D: columns the principal axes scaled by their deviations
    inv_sqrt = cov.copy()  # C^-1/2
    pc, ps = np.zeros((k, n)), np.zeros((k, n))
    best_x, best_c = centres.copy(), centre_costs.copy()
    used = 0
    for step in range(1, settings.polish_steps + 1):
        deviation = sigma * np.sqrt(np.array([np.max(np.diag(c)) for c in cov]))
        active = np.flatnonzero(deviation >= settings.polish_min_step)
        if active.size:  # else converged: the remaining steps only report progress
            z = rng.standard_normal((active.size, lam, n))
            y = np.einsum("kij,klj->kli", basis[active], z)
            x = np.clip(mean[active, None, :] + sigma[active, None, None] * y, 0.0, 1.0)
            c = _evaluate(cost, bounds, x.reshape(-1, n)).reshape(active.size, lam)
            used += active.size * lam
            for a, idx in enumerate(active):
                order = np.argsort(c[a], kind="stable")
                if c[a, order[0]] < best_c[idx]:
                    best_x[idx], best_c[idx] = x[a, order[0]], c[a, order[0]]
                ys = (x[a, order[:mu]] - mean[idx]) / sigma[idx]
                yw = w @ ys
                mean[idx] = mean[idx] + sigma[idx] * yw
                ps[idx] = (1 - cs) * ps[idx] + math.sqrt(cs * (2 - cs) * mueff) * (
                    inv_sqrt[idx] @ yw)
                norm_ps = float(np.linalg.norm(ps[idx]))
                hsig = norm_ps / math.sqrt(1 - (1 - cs) ** (2 * step)) / chi_n < 1.4 + 2 / (
                    n + 1)
                pc[idx] = (1 - cc) * pc[idx] + hsig * math.sqrt(cc * (2 - cc) * mueff) * yw
                cov[idx] = ((1 - c1 - cmu) * cov[idx]
                            + c1 * (np.outer(pc[idx], pc[idx])
                                    + (1 - hsig) * cc * (2 - cc) * cov[idx])
                            + cmu * (ys.T * w) @ ys)
                sigma[idx] *= math.exp(min(1.0, (cs / damps) * (norm_ps / chi_n - 1)))
                cov[idx] = 0.5 * (cov[idx] + cov[idx].T)
                evals, vecs = np.linalg.eigh(cov[idx])
                d = np.sqrt(np.maximum(evals, 1e-30))
                basis[idx] = vecs * d
                inv_sqrt[idx] = (vecs / d) @ vecs.T
        if step_done:
            step_done(step)
    return best_x, best_c, used


def _polish_de(cost, bounds: Bounds, x: np.ndarray, c: np.ndarray, settings: Settings,
               floors: np.ndarray, rng: np.random.Generator, step_done) -> tuple:
    """Differential evolution (Storn and Price's best/1/bin, one call of ``cost`` a step) on
    ``settings.polish_islands`` populations side by side: ``x`` (swarms, fireflies, d) points
    of the swarms' own [0, 1]^d with costs ``c`` (swarms, fireflies); island j holds swarms
    j, j + islands, ... and keeps its ``polish_points // islands`` best points, and maps its
    coordinates onto ``[floors[j], 1]`` of the unit box.

    Each member i's trial is its island's best member plus F times the difference of two other
    distinct members of the island, each coordinate taken from it with probability
    ``polish_cr`` (one at least) and from member i otherwise; a coordinate outside [0, 1] is
    drawn anew uniformly (as scipy does); the trial replaces member i if it is not dearer.  F
    is drawn from ``polish_f`` each step (dither).  The population's own spread sets the step,
    and the one-to-one greedy choice keeps any isolated low point it samples; islands that
    never mix each converge in the basin their swarms found, so one swarm's basin cannot take
    every member.  Returns the best point, its cost and the evaluations used.
    """
    k = settings.polish_islands
    dims = x.shape[-1]
    members = [np.concatenate(x[j::k]) for j in range(k)]
    member_c = [np.concatenate(c[j::k]) for j in range(k)]
    m = min(settings.polish_points // k, min(len(v) for v in member_c))
    keep = [np.argsort(v, kind="stable")[:m] for v in member_c]
    pop = np.stack([v[i] for v, i in zip(members, keep, strict=True)])
    pop_c = np.stack([v[i] for v, i in zip(member_c, keep, strict=True)])
    lo_f, hi_f = settings.polish_f
    rows = np.arange(m)
    islands = np.arange(k)[:, None]
    low = floors[:, None, :]

    def box(y):
        return low + (1.0 - low) * y

    for step in range(1, settings.polish_steps + 1):
        f = lo_f + (hi_f - lo_f) * rng.random()
        best = np.argmin(pop_c, axis=1)
        # two distinct members other than i: ranks of random keys with i's own pushed last
        keys = rng.random((k, m, m))
        keys[:, rows, rows] = 2.0
        pick = np.argsort(keys, axis=2)[:, :, :2]
        mutant = pop[np.arange(k), best][:, None, :] + f * (
            pop[islands, pick[:, :, 0]] - pop[islands, pick[:, :, 1]])
        cross = rng.random((k, m, dims)) < settings.polish_cr
        cross[islands, rows[None, :], rng.integers(0, dims, (k, m))] = True
        trial = np.where(cross, mutant, pop)
        outside = (trial < 0.0) | (trial > 1.0)
        trial = np.where(outside, rng.random((k, m, dims)), trial)
        trial_c = _evaluate(cost, bounds, box(trial).reshape(-1, dims)).reshape(k, m)
        better = trial_c <= pop_c
        pop[better], pop_c[better] = trial[better], trial_c[better]
        if step_done:
            step_done(step)
    i, j = np.unravel_index(int(np.argmin(pop_c)), pop_c.shape)
    return box(pop)[i, j].copy(), float(pop_c[i, j]), settings.polish_steps * k * m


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
