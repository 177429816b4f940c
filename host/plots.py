"""Every figure the host draws, each written atomically through one set-up (matplotlib's Agg
backend, imported only when a figure is drawn)."""

from __future__ import annotations

import os
import pathlib
from typing import TYPE_CHECKING

from host.errors import HostError
from host.files.atomic import atomic_open

if TYPE_CHECKING:
    from host.files.runlog import RunLog


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot

    return pyplot


def save(fig, path: str | os.PathLike[str], dpi: float | None = None) -> None:
    """Write ``fig`` to ``path`` in the format its suffix names (png without one), atomically;
    the figure is closed whatever happens."""
    plt = _pyplot()
    suffix = pathlib.Path(path).suffix.lstrip(".").lower()
    try:
        with atomic_open(path, "wb") as f:  # a full disk leaves no half a plot
            fig.savefig(f, format=suffix or "png", dpi=dpi)
    except (OSError, ValueError) as exc:  # ValueError: a format matplotlib does not know
        raise HostError(f"cannot write plot {path}: {exc}") from exc
    finally:
        plt.close(fig)


def step_run(path: str, run: RunLog, title: str) -> None:
    """rpm and setpoint against time, and duty below; written atomically."""
    plt = _pyplot()
    fig, (ax_rpm, ax_duty) = plt.subplots(2, 1, sharex=True, figsize=(8, 5.5),
                                          gridspec_kw={"height_ratios": [2, 1]})
    ax_rpm.plot(run.t_s, run.setpoint_rpm, label="setpoint", color="0.4", drawstyle="steps-post")
    ax_rpm.plot(run.t_s, run.rpm, label="rpm")
    ax_rpm.set_ylabel("speed (rpm)")
    ax_rpm.set_title(title)
    ax_rpm.legend(loc="lower right")
    ax_rpm.grid(True, alpha=0.3)
    ax_duty.plot(run.t_s, run.duty * 100, color="tab:red")
    ax_duty.set_ylabel("duty (%)")
    ax_duty.set_xlabel("time (s)")
    ax_duty.grid(True, alpha=0.3)
    fig.tight_layout()
    save(fig, path)


def tune_responses(path: str, problem, results: dict) -> None:
    """Each method's step (rpm, duty) and hill (rpm) as the tuner scored them."""
    plt = _pyplot()
    fig, (ax_rpm, ax_hill, ax_duty) = plt.subplots(3, 1, sharex=True, figsize=(8, 8))
    for name, ev in results.items():
        ax_rpm.plot(ev.run.t_s, ev.run.rpm[:, 0], label=name)
        ax_duty.plot(ev.run.t_s, ev.run.duty_q27[:, 0] / 2**27, label=name)
        if ev.hill_run is not None:
            ax_hill.plot(ev.hill_run.t_s, ev.hill_run.rpm[:, 0], label=name)
    ax_rpm.axhline(problem.setpoint_rpm, color="k", lw=0.5)
    ax_rpm.set_ylabel("step: rpm")
    ax_hill.set_ylabel(f"hill {problem.ride.hill_duty:+g}: rpm")
    ax_duty.set_ylabel("step: duty")
    ax_duty.set_xlabel("t (s)")
    ax_rpm.legend(fontsize="small")
    save(fig, path, dpi=100)


def identification(result, path: str) -> None:
    """Measured and simulated speed over the estimation and validation parts, duty below."""
    plt = _pyplot()
    rec, split = result.record, result.split
    fig, (ax_rpm, ax_duty) = plt.subplots(2, 1, sharex=True, figsize=(9, 6),
                                          gridspec_kw={"height_ratios": [3, 1]})
    for part, label in ((slice(0, split), "estimation"), (slice(split, None), "validation")):
        fit = (result.fit_estimation_percent if label == "estimation"
               else result.fit_validation_percent)
        ax_rpm.plot(rec.t_s[part], rec.rpm[part], lw=0.6, color="0.55" if label == "estimation"
                    else "0.3", label=f"measured ({label})")
        ax_rpm.plot(rec.t_s[part], result.rpm_sim[part], lw=1.0,
                    label=f"simulated ({label}, fit {fit:.1f} %)")
    ax_rpm.axvline(rec.t_s[split], color="k", ls=":", lw=0.8)
    ax_rpm.set_ylabel("rpm")
    ax_rpm.legend(loc="best", fontsize=8)
    ax_duty.step(rec.t_s, rec.duty, where="post", lw=0.7)
    ax_duty.set_ylabel("duty")
    ax_duty.set_xlabel("t (s)")
    fig.tight_layout()
    save(fig, path, dpi=120)


def demo_steps(out: pathlib.Path, methods: list[str], tag: str) -> None:
    """The demo's measured steps (out/step{tag}_{method}.csv) into out/steps{tag}.png."""
    from host.files.runlog import read_run

    plt = _pyplot()
    fig, (ax, ax_duty) = plt.subplots(2, 1, sharex=True, figsize=(8, 6),
                                      gridspec_kw={"height_ratios": [3, 1]})
    for method in methods:
        log = read_run(out / f"step{tag}_{method}.csv")
        ax.plot(log.t_s, log.rpm, label=method)
        ax_duty.plot(log.t_s, log.duty * 100, label=method)
    ax.plot(log.t_s, log.setpoint_rpm, "k--", lw=0.8, label="setpoint")
    ax.set_ylabel("rpm")
    ax.legend()
    ax.grid(alpha=0.3)
    ax_duty.set_ylabel("duty %")
    ax_duty.set_xlabel("t (s)")
    ax_duty.grid(alpha=0.3)
    fig.suptitle("measured step responses on the emulator"
                 + (" (small signal, from steady state)" if tag else " (from rest)"))
    save(fig, out / f"steps{tag}.png", dpi=100)


def demo_bode(out: pathlib.Path, gains: dict, methods: list[str]) -> None:
    """The loop gain L = C(z) z^-1 G(z) of each method, as the tuner models it."""
    import numpy as np

    from firmware.fixedpoint_host import gain_to_q23
    from firmware.pid import coefficients
    from host.files.modelfile import read_model
    from host.tuning import discrete

    plt = _pyplot()
    model = read_model(out / "model.json")
    rate_hz, d_filter_hz = gains["rate_hz"], gains["d_filter_hz"]
    plant = discrete.discretise(model.num, model.den, rate_hz)
    w = discrete.frequency_grid(plant.dt_s)
    fig, (ax_mag, ax_ph) = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    for method in methods:
        row = gains["methods"][method]
        kp, ki_step, ki_shift, pole, kd_step = coefficients(
            gain_to_q23(row["kp"]), gain_to_q23(row["ki"]), gain_to_q23(row["kd"]),
            rate_hz, d_filter_hz)
        ctl = discrete.ControllerTf(np.array([kp / 2**23]),
                                    np.array([ki_step / 2 ** (23 + ki_shift)]),
                                    np.array([kd_step / 2**23]), pole / 2**14)
        loop = ctl.response(w, plant.dt_s)[0] * discrete.plant_response(plant, w, 1)
        ax_mag.semilogx(w, 20 * np.log10(np.abs(loop)), label=method)
        ax_ph.semilogx(w, np.degrees(np.unwrap(np.angle(loop))), label=method)
    ax_mag.axhline(0, color="k", lw=0.6)
    ax_ph.axhline(-180, color="k", lw=0.6)
    ax_mag.set_ylabel("|L| dB")
    ax_ph.set_ylabel("phase deg")
    ax_ph.set_xlabel("rad/s")
    ax_mag.legend()
    for a in (ax_mag, ax_ph):
        a.grid(alpha=0.3, which="both")
    fig.suptitle(f"loop gain at {rate_hz} Hz (identified plant, firmware controller, 1 sample "
                 "delay)")
    save(fig, out / "bode.png", dpi=100)
