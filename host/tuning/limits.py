"""The hard limits a gain set must meet on its model: the tuner never chooses a set that misses
one, and `host push` and `host trial` refuse (or, forced, warn about) gains that miss a margin.

Plain numbers, no numpy: a serial command reads them without importing the tuner.
"""

from __future__ import annotations

MAX_MS = 1.7  #: peak sensitivity max |1/(1+L)|
MIN_GAIN_MARGIN_DB = 6.0
MIN_PHASE_MARGIN_DEG = 30.0
#: the duty's std from the speed measurement's noise (fraction of full duty; docs/tuning.md,
#: "The duty's noise: a hard limit")
MAX_DUTY_NOISE = 0.05


def margin_problems(row: dict) -> list[str]:
    """Why the closed loop these gains were scored on is not safe enough ([] if it is).

    Margins as `host.files.gainsfile.read` gives them: +inf (no crossover) passes, -inf (unstable)
    and None (not recorded: null in gains.json) do not.
    """
    gm, pm = row.get("gain_margin_db"), row.get("phase_margin_deg")
    missing = [name for name, v in (("gain", gm), ("phase", pm)) if v is None]
    if missing:
        return [f"no {' or '.join(missing)} margin recorded (null: not computed, or a file "
                "from before infinite margins were written as \"inf\"/\"-inf\"; re-tune)"]
    if gm <= 0 or pm <= 0:
        return [f"the closed loop is unstable on the model (gain margin {gm:.1f} dB, "
                f"phase margin {pm:.1f} deg)"]
    problems = []
    if gm < MIN_GAIN_MARGIN_DB:
        problems.append(f"gain margin {gm:.1f} dB < {MIN_GAIN_MARGIN_DB:g} dB")
    if pm < MIN_PHASE_MARGIN_DEG:
        problems.append(f"phase margin {pm:.1f} deg < {MIN_PHASE_MARGIN_DEG:g} deg")
    return problems
