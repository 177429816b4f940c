"""Helpers for the host command tests: run `host` as a user would, and make gains files."""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import signal
import subprocess
import sys
from types import SimpleNamespace

from hil_sim import plants
from host.files import gainsfile, modelfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def host(*args: str, timeout: float = 30, stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "host", *args], capture_output=True, text=True,
                          cwd=ROOT, timeout=timeout, input=stdin)


@contextlib.contextmanager
def sim(*args: str):
    """`host sim ARGS` running as a user starts it; yields its pty, then ends it as Ctrl-C would
    (killed if it does not end within 10 s).  An exception from the body carries the
    emulator's stderr as a note."""
    proc = subprocess.Popen([sys.executable, "-m", "host", "sim", *args], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    failed = None
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/"), proc.stderr.read()
        yield port
    except BaseException as exc:
        failed = exc
        raise
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            err = proc.communicate(timeout=10)[1]
        except subprocess.TimeoutExpired:
            proc.kill()
            err = proc.communicate()[1]
        if failed is not None and err:
            failed.add_note(f"host sim's stderr:\n{err.strip()}")


def run(*args: str) -> SimpleNamespace:
    """`host ARGS` in this process (no interpreter start-up): returncode, stdout, stderr."""
    from host.cli import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:  # click's own usage errors
            code = exc.code if isinstance(exc.code, int) else 1
    return SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def one_line_error(r, *words: str) -> None:
    """The issue-6 contract: exit != 0, one `host: ...` line naming the problem, no traceback."""
    assert r.returncode != 0, r.stdout
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("host: "), r.stderr
    assert "Traceback" not in r.stderr
    for word in words:
        assert word in lines[0], lines[0]


def method_row(kp: float, ki: float, kd: float, gm_db: float = 12.0,
               pm_deg: float = 60.0) -> dict:
    return {"kp": kp, "ki": ki, "kd": kd, "rise_time_s": 0.3, "settling_time_s": 1.0,
            "overshoot_percent": 2.0, "steady_state_error": 0.0, "itae": 0.05, "iae": 0.2,
            "peak_duty": 0.8, "gain_margin_db": gm_db, "phase_margin_deg": pm_deg}


def gains(kp_q23: int = 20_000, ki_q23: int = 90_000, kd_q23: int = 300, rate_hz: int = 200,
          methods: dict | None = None, **row) -> gainsfile.Gains:
    q = 1 << 23
    chosen = method_row(kp_q23 / q, ki_q23 / q, kd_q23 / q, **row)
    return gainsfile.Gains(kp_q23, ki_q23, kd_q23, "firefly", rate_hz, 20,
                           {"name": "itae", "horizon_s": 10.0, "setpoint_rpm": 200.0,
                            "units": "s^2"}, "0" * 64,
                           {"firefly": chosen, **(methods or {})})


def table_file(path, gains_q23: tuple[int, int, int], rpms: tuple[float, ...],
               scale: tuple[float, ...], kp_scale: float = 1.0) -> tuple:
    """Write a gains file (`gains` of ``gains_q23``) whose schedule has that set's kp and ki
    scaled by ``scale`` at ``rpms`` (and every kp by ``kp_scale``); its board points."""
    kp, ki, kd = gains_q23
    points = [{"rpm": r, "kp_q23": round(kp * s * kp_scale), "ki_q23": round(ki * s),
               "kd_q23": kd} for r, s in zip(rpms, scale, strict=True)]
    g = dataclasses.replace(gains(kp, ki, kd), schedule={"by": "setpoint", "points": points})
    gainsfile.write(path, g)
    return gainsfile.table(g)


def paper_model() -> modelfile.Model:
    """The emulator's paper plant, exactly, in duty -> rpm."""
    scale = plants.PAPER_U_FS * plants.PAPER_Y_FS_RPM
    return modelfile.Model(
        num=tuple(c * scale for c in plants.PAPER_NUM), den=plants.PAPER_DEN,
        sample_rate_hz=200.0, operating_point_duty=0.27, operating_point_rpm=200.0,
        fit_estimation_percent=100.0, fit_validation_percent=100.0)
