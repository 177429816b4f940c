"""``host identify run.csv``: fit the motor's transfer function duty -> rpm, write model.json."""

from __future__ import annotations

import json
from pathlib import Path

import click

from host.errors import HostError


@click.command(name="identify")
@click.argument("run_csv", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--poles", type=click.IntRange(1, 6), default=3, show_default=True,
              help="Poles of G(s).")
@click.option("--zeros", type=click.IntRange(0, 5), default=1, show_default=True,
              help="Zeros of G(s) (fewer than poles).")
@click.option("--auto", "auto_order", is_flag=True,
              help="Choose the order on the held-out validation part.")
@click.option("--max-dead-time-s", type=click.FloatRange(0.0, 1.0), default=None,
              help="Longest dead time tried, chosen on the validation part (0: none; "
                   "default 0.05).")
@click.option("-o", "--output", type=click.Path(dir_okay=False, path_type=Path),
              default=Path("model.json"), show_default=True, help="model.json to write.")
@click.option("--plot", type=click.Path(dir_okay=False, path_type=Path),
              help="Write a plot of measured and simulated rpm (PNG, SVG or PDF).")
@click.option("--json", "as_json", is_flag=True, help="Print model.json instead of the table.")
@click.option("--partial", "allow_partial", is_flag=True,
              help="Fit a log whose capture did not complete (Ctrl-C, a lost link).")
@click.pass_context
def command(ctx: click.Context, run_csv: Path, poles: int, zeros: int, auto_order: bool,
            max_dead_time_s: float | None, output: Path, plot: Path | None, as_json: bool,
            allow_partial: bool) -> None:
    """Fit G(s) = B(s)/A(s) from duty to rpm in RUN_CSV (first 2/3 fit, last 1/3 validate)."""
    from host import identify as idf
    from host.files import modelfile
    from host.files.runlog import read_run
    from host.identify.gate import partial_log

    if auto_order and _given(ctx, "poles", "zeros"):
        raise HostError("identify: --auto chooses the order; drop --poles/--zeros")
    if zeros >= poles:
        raise HostError(f"identify: {zeros} zeros need more than {zeros} poles")
    run = read_run(run_csv)
    partial = partial_log(run.meta)
    if partial and not allow_partial:
        raise HostError(f"{run_csv}: {partial}: a partial excitation fits a partial model "
                        "(--partial fits it anyway)")
    lost = run.columns.get("lost_before")
    record = _prepare(idf, run_csv, run.t_s, run.duty, run.rpm, lost)
    max_delay = idf.max_delay_samples(
        record, idf.DEAD_TIME_MAX_S if max_dead_time_s is None else max_dead_time_s)
    result = _fit(idf, run_csv, record, poles, zeros, auto_order, max_delay)
    model = _model(result, run_csv, idf.check_gate(result, run.meta, run.setpoint_rpm))
    try:
        modelfile.check(model)
    except ValueError as exc:
        raise HostError(f"{run_csv}: identification failed: an implausible model ({exc})") from None
    modelfile.write_model(output, model)
    for check, reason in model.gate_failures:
        click.echo(f"host: warning: {run_csv}: fit gate ({check}): {reason}", err=True)
    if plot is not None:
        from host import plots

        plots.identification(result, plot)
    if as_json:
        click.echo(json.dumps(modelfile.to_dict(model), indent=2))
    else:
        click.echo(_table(result, model, output))


def _given(ctx: click.Context, *names: str) -> bool:
    return any(ctx.get_parameter_source(n) is not click.core.ParameterSource.DEFAULT
               for n in names)


def _prepare(idf, path: Path, t_s, duty, rpm, lost):
    try:
        return idf.prepare(t_s, duty, rpm, lost)
    except HostError as exc:
        raise HostError(f"{path}: cannot identify: {exc}") from None


def _fit(idf, path: Path, record, poles: int, zeros: int, auto_order: bool, max_delay: int):
    """The fit, with any numerical failure (scipy's "must not contain infs or NaNs", a
    singular matrix) as one line, not a traceback or numpy warnings; its causes belong to
    the host/identify package."""
    import numpy as np

    try:
        with np.errstate(all="ignore"):
            if auto_order:
                return idf.identify_auto(record, max_delay=max_delay)
            return idf.identify_dead_time(record, poles, zeros, max_delay=max_delay)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        reason = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
        raise HostError(f"{path}: identification failed: {reason}") from exc


def _model(result, run_csv: Path, gate_failures):
    from host.files.modelfile import Model
    from host.files.readfile import sha256_hex

    m, unc = result.model, result.model.uncertainty
    source = {"file": run_csv.name, "sha256": sha256_hex(run_csv),
              "samples": len(result.record.duty), "filled_samples": result.record.filled_samples,
              "estimation_samples": result.split, "initial_state": m.initial_state,
              "method": "SRIVC initialisation, output-error refinement (ZOH)",
              "dead_time_samples": result.delay_samples,
              "tried": [{"poles": p, "zeros": z, "dead_time_samples": d, "validation_percent": v}
                        for p, z, d, v in result.candidates]}
    return Model(num=tuple(map(float, m.num)), den=tuple(map(float, m.den)),
                 sample_rate_hz=1.0 / m.dt_s, operating_point_duty=m.duty_ref,
                 operating_point_rpm=m.rpm_ref,
                 fit_estimation_percent=result.fit_estimation_percent,
                 fit_validation_percent=result.fit_validation_percent,
                 num_std=None if unc is None else tuple(map(float, unc.num_std)),
                 den_std=None if unc is None else tuple(map(float, unc.den_std)),
                 dc_gain_std=None if unc is None else unc.dc_gain_std, source=source,
                 dead_time_s=result.dead_time_s, gate_failures=gate_failures)


def _table(result, model, output: Path) -> str:
    def coeffs(values, stds) -> str:
        if stds is None:
            return "  ".join(f"{v:.6g}" for v in values)
        return "  ".join(f"{v:.6g} (±{s:.2g})" for v, s in zip(values, stds, strict=True))

    def roots(values) -> str:
        return "  ".join(f"{r.real:.4g}{r.imag:+.4g}j" if r.imag else f"{r.real:.4g}"
                         for r in values) or "-"

    gain = "inf" if model.dc_gain is None else f"{model.dc_gain:.6g} rpm/duty"
    if model.dc_gain_std is not None and model.dc_gain is not None:
        gain += f" (±{model.dc_gain_std:.2g})"
    rows = [("num", coeffs(model.num, model.num_std)), ("den", coeffs(model.den, model.den_std)),
            ("poles (rad/s)", roots(model.poles)), ("zeros (rad/s)", roots(model.zeros)),
            ("DC gain", gain),
            ("dead time", f"{model.dead_time_s * 1e3:.4g} ms ({result.delay_samples} samples)"),
            ("operating point", f"duty {model.operating_point_duty:.4g}, "
                                f"rpm {model.operating_point_rpm:.4g}"),
            ("fit estimation", f"{model.fit_estimation_percent:.2f} %"),
            ("fit validation", f"{model.fit_validation_percent:.2f} %"),
            ("samples", f"{result.split} fit + {len(result.record.duty) - result.split} "
                        f"validate at {model.sample_rate_hz:g} Hz"),
            ("fit gate", "passed" if not model.gate_failures else
             "FAILED: " + ", ".join(c for c, _ in model.gate_failures)),
            ("written", str(output))]
    if len(result.candidates) > 1:
        rows.insert(-2, ("tried (val %)", "  ".join(f"{p}p{z}z+{d} {v:.2f}"
                                                    for p, z, d, v in result.candidates)))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


