"""How fast a command starts: the cold wall time of `host --help`, `host status` against the
emulator and `host tune --method zn` on a model, each a fresh process, beside Python's own start
(`python -c pass`) measured in the same run.

Runs are interleaved (pass, help, status, tune, pass, ...) so that a shared machine's load falls
on every command alike; each figure is the median of ``RUNS``, after one tune has written the
.pyc files: the start a user sees from the second run on.
"""

from __future__ import annotations

import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parent.parent
sys.path.append(str(ROOT / "tests"))  # `host sim` started and stopped as the tests do it
from hosttools import sim  # noqa: E402

RUNS = 7


def _wall_s(args: list[str]) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, *args], cwd=ROOT, stdout=subprocess.DEVNULL,
                          stderr=subprocess.PIPE, text=True)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(args)} failed: {proc.stderr.strip()}")
    return elapsed


def _model(folder: pathlib.Path) -> str:
    """The paper's plant, in rpm (x300), with its operating point: a model `host tune` takes."""
    from host.files import modelfile
    from host.identify import PAPER_DEN, PAPER_NUM

    path = folder / "model.json"
    modelfile.write_model(path, modelfile.Model(
        num=tuple(300 * PAPER_NUM), den=tuple(PAPER_DEN), sample_rate_hz=200.0,
        operating_point_duty=0.5, operating_point_rpm=0.91 * 300, fit_estimation_percent=99.0,
        fit_validation_percent=98.9, source={"file": "bench"}))
    return str(path)


def run() -> dict:
    with tempfile.TemporaryDirectory() as tmp, sim("--fresh") as port:
        model = _model(pathlib.Path(tmp))
        gains = str(pathlib.Path(tmp) / "gains.json")
        commands = {
            "python_pass": ["-c", "pass"],
            "help": ["-m", "host", "--help"],
            "status": ["-m", "host", "status", port],
            # ZN's sets chatter (duty noise 0.16-0.21 std): lifted, the limit lets one be chosen
            "tune_zn": ["-m", "host", "tune", model, "--method", "zn", "--max-duty-noise", "0.5",
                        "-o", gains],
        }
        _wall_s(commands["tune_zn"])  # the .pyc files, once
        times: dict[str, list[float]] = {name: [] for name in commands}
        for _ in range(RUNS):
            for name, args in commands.items():
                times[name].append(_wall_s(args))
    median = {name: statistics.median(t) for name, t in times.items()}
    base = median["python_pass"]
    return {
        "runs": RUNS,
        "python_pass_s": round(base, 3),
        "help_s": round(median["help"], 3),
        "help_above_python_s": round(median["help"] - base, 3),
        "status_s": round(median["status"], 3),
        "status_above_python_s": round(median["status"] - base, 3),
        "tune_zn_s": round(median["tune_zn"], 3),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }


if __name__ == "__main__":
    print(run())
