"""The ride objective's trade-off: hill IAE against step ITAE at each Ms limit (a PNG).

    python -m tools.ride_tradeoff [--out docs/ride-tradeoff.png]

On the training plants that chose the ride's weights (`PLANTS`: not the benchmark's plants,
not the held-out plants of tests/tuning/test_tune_ride.py), the firefly tunes the ride objective at
hill weights 0.1 .. 10 (x the default, `engine.HILL_WEIGHT`) under Ms limits 1.3 .. 2.0, and
the SIMC and AMIGO sets are marked.  Each point is one tuned set's (step ITAE, hill IAE).
Prints the points as a table too.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from host.tuning import discrete, engine, loopconfig, rules

PLANTS = {  # duty -> rpm, DC gain 400, loop delay samples
    "lag 0.4 s + 0.03 s": ([400.0], np.polymul([0.4, 1], [0.03, 1]), 1),
    "lag 1 s + 0.08 s, 3 delays": ([400.0], np.polymul([1, 1], [0.08, 1]), 3),
    "lead 0.05 s, lags 0.6/0.2/0.02 s": (np.polymul([400.0], [0.05, 1]),
                                         np.polymul(np.polymul([0.6, 1], [0.2, 1]),
                                                    [0.02, 1]), 1),
}
HILL_WEIGHTS = (0.1, 0.3, 1.0, 3.0, 10.0)
MS_LIMITS = (1.3, 1.5, 1.7, 2.0)
HORIZON_S = 5.0


def problem(num, den, delay, max_ms, hill_weight) -> engine.Problem:
    config = loopconfig.LoopConfig(delay_samples=delay)
    plant = discrete.discretise(num, den, config.rate_hz)
    noise = engine.hall_noise_rpm(200.0, 23, 6, 20.0)
    return engine.Problem(plant, config, 210.0, HORIZON_S, "ride", from_rpm=200.0,
                          # the weights' trade-off alone: no duty noise limit
                          limits=engine.Limits(max_ms=max_ms, max_duty_noise=math.inf),
                          ride=engine.Ride(noise_rpm=noise, hill_weight=hill_weight))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="docs/ride-tradeoff.png")
    args = ap.parse_args()
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(PLANTS), figsize=(5 * len(PLANTS), 4.5))
    print(f"{'plant':>34} {'Ms<=':>5} {'w_hill':>6} {'kp':>9} {'ki':>9} {'kd':>9} "
          f"{'ITAE':>8} {'hill IAE':>8} {'Ms':>5} {'noise':>7}")
    for ax, (name, (num, den, delay)) in zip(axes, PLANTS.items(), strict=True):
        for max_ms in MS_LIMITS:
            pts = []
            for w in HILL_WEIGHTS:
                p = problem(num, den, delay, max_ms, w * engine.HILL_WEIGHT)
                found = engine.search(p, seed=0).result
                ev = engine.evaluate(p, found.gains[None, :])
                r = ev.row(0)
                pts.append((r["itae"], r["hill_iae_rpm_s"]))
                print(f"{name:>34} {max_ms:>5.2g} {w:>6.2g} {r['kp']:>9.4g} {r['ki']:>9.4g} "
                      f"{r['kd']:>9.4g} {r['itae']:>8.4g} {r['hill_iae_rpm_s']:>8.4g} "
                      f"{r['ms']:>5.3g} {r['duty_noise']:>7.3g}")
            x, y = np.array(pts).T
            ax.plot(x, y, "o-", label=f"ride, Ms <= {max_ms:g}")
            ax.annotate("w=1", (x[2], y[2]), fontsize="x-small")
        p = problem(num, den, delay, 1.7, engine.HILL_WEIGHT)
        base = rules.baselines(num, den, rules.loop_dead_time_s(delay, p.config.rate_hz))
        ev = engine.evaluate(p, np.array([[g.kp, g.ki, g.kd] for g in base]), full=True)
        for j, g in enumerate(base):
            ax.plot(ev.metrics.itae[j], ev.hill.iae_rpm_s[j], "k^" if ev.feasible[j] else "kx")
            ax.annotate(f"{g.rule} (Ms {ev.margins.ms[j]:.2g})",
                        (ev.metrics.itae[j], ev.hill.iae_rpm_s[j]), fontsize="x-small")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(name, fontsize="small")
        ax.set_xlabel("step ITAE 200->210 rpm (s^2)")
        ax.set_ylabel("hill IAE, duty -0.05 (rpm s)")
        ax.legend(fontsize="x-small")
    fig.suptitle("ride objective: hill weight 0.1..10 x default, per Ms limit "
                 "(triangles: SIMC/AMIGO meeting the limits, x: not)", fontsize="small")
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
