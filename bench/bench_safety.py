"""Safety in bulk: power cuts inside gains saves, the port lost during captures, fuzzed frames
through the firmware's parser in MicroPython and the host's decoder, and the failsafe reaction
times tests/sil/test_failsafe_sil.py measures on the emulator (the silent host in every mode).
docs/safety.md quotes the numbers.
"""

from __future__ import annotations

import collections
import random
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.append(str(ROOT / "tests"))  # the emulator and fuzz helpers the tests use

N_POWER_CUTS = 120
N_CAPTURE_LOSSES = 51
N_FUZZ_FRAMES = 1_000_000
FUZZ_SEED = 2024


def _power_cuts() -> dict:
    from sil_safety import power_cut_sweep

    t0 = time.perf_counter()
    counts = power_cut_sweep(N_POWER_CUTS, max_delay_s=3e-3)
    counts.pop("corrupt_examples", None)
    return {"cuts": N_POWER_CUTS, "delays_swept_s": [0.0, 3e-3], **counts,
            "wall_s": round(time.perf_counter() - t0, 1)}


def _capture_losses() -> dict:
    from sil_safety import LOSSES, capture_with_loss

    rng = random.Random(7)
    reasons: collections.Counter = collections.Counter()
    parsed = accounted = 0
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(N_CAPTURE_LOSSES):
            loss = LOSSES[k % len(LOSSES)]
            try:
                got = capture_with_loss(Path(tmp) / f"run{k}.csv", loss, rng.uniform(0.2, 1.5),
                                        seed=k)
            except Exception as exc:  # noqa: BLE001 -- counted: the number must be 0
                reasons[f"FAILED: {type(exc).__name__}: {exc}"[:120]] += 1
                continue
            parsed += 1
            accounted += got["rows"] == got["frames"] and got["lost_before"] == got["lost"]
            reasons[f"{loss}: {re.sub(r'[0-9.]+ s', 'N s', got['stop_reason'])}"] += 1
    return {"captures": N_CAPTURE_LOSSES, "partial_csv_parsed": parsed,
            "frames_accounted": accounted, "stop_reasons": dict(reasons),
            "wall_s": round(time.perf_counter() - t0, 1)}


def _fuzz() -> dict:
    from fuzzframes import COUNTERS, classify, corpus
    from fuzzrun import MICROPYTHON, feed

    from firmware import protocol as p

    t0 = time.perf_counter()
    stream = corpus(random.Random(FUZZ_SEED), N_FUZZ_FRAMES)
    expected = classify(stream)
    out = {"frames": N_FUZZ_FRAMES, "bytes": len(stream), "expected": expected,
           "corpus_and_oracle_s": round(time.perf_counter() - t0, 1)}
    names = COUNTERS + ("accepted",)
    for mode in ("decoder", "app"):
        t0 = time.perf_counter()
        got = feed(stream, mode, str(MICROPYTHON), timeout_s=1800)
        match = all(got[k] == expected[k] for k in names)
        if mode == "app":
            match = match and got["acks"] + got["naks"] == expected["frames_ok"] + expected[
                "nakable"]
        out[f"micropython_{mode}"] = {"matches_oracle": match, "counts": got,
                                      "wall_s": round(time.perf_counter() - t0, 1)}
    t0 = time.perf_counter()
    host = p.Decoder(lambda ftype, seq, payload: None)
    for i in range(0, len(stream), 4096):
        host.feed(stream[i:i + 4096])
    out["host_decoder"] = {"matches_oracle": all(getattr(host, k) == expected[k]
                                                 for k in COUNTERS),
                           "wall_s": round(time.perf_counter() - t0, 1)}
    return out


def _reaction_times() -> dict:
    """The `[safety] name: value unit` lines tests/sil/test_failsafe_sil.py prints, and the
    silent-host reaction per mode (idle, speed, each test, relay, e-stop) gathered."""
    from tests.sil.test_failsafe_sil import SILENT_MODES

    done = subprocess.run([sys.executable, "-m", "pytest", "-q", "-s", "-p", "no:cacheprovider",
                           "tests/sil/test_failsafe_sil.py"], cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    found = re.findall(r"^\[safety\] (.+): ([-0-9.e]+) (\S+)$", done.stdout, re.M)
    silent = {m[1]: float(value) for name, value, _ in found
              if (m := re.fullmatch(r"silent host, (.+): last frame -> duty 0", name))}
    return {"tests_passed": done.returncode == 0,
            **{f"{name} ({unit})": float(value) for name, value, unit in found},
            "silent_host_to_duty_0_s": silent,
            "silent_host_every_mode": sorted(silent) == sorted(m for m, _ in SILENT_MODES)}


def run() -> dict:
    return {"reaction_times": _reaction_times(), "power_cuts": _power_cuts(),
            "capture_losses": _capture_losses(), "fuzz": _fuzz()}
