"""The figures docs/safety.md and docs/dashboard.md quote are bench/results.json's: a `make
bench` that changes one fails here until the page says the new number (docs take numbers from the
bench, not by hand)."""

from __future__ import annotations

import json
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
RESULTS = json.loads((ROOT / "bench" / "results.json").read_text())
SAFETY = (ROOT / "docs" / "safety.md").read_text()
_RT = ("safety", "reaction_times")


def _group(n: int) -> str:
    return f"{n:,}".replace(",", " ")


# (what the page says, with {} for the number; where in results.json; how it is written)
QUOTES = [
    ("duty 0 after **{} ms** (one period", _RT + ("brake -> duty 0 (ms)",), "{:g}"),
    ("ramp starts **{} s** after the last frame heard, **100 rpm/s**",
     _RT + ("silent host: last frame heard -> ramp starts (s)",), "{:.2f}"),
    ("ramp starts **2.00 s** after the last frame heard, **{} rpm/s**",
     _RT + ("silent host: ramp rate (rpm/s)",), "{:g}"),
    ("**{} s** after the last ping that got through",
     _RT + ("host->board wire cut: last frame heard -> ramp starts (s)",), "{:.2f}"),
    ("duty 0 **{} s** after the cut", _RT + ("real host link cut -> duty 0 (s)",), "{:.1f}"),
    ("duty 0 after **{} ms** (stuck at 0)", _RT + ("hall sensor stuck at 0 -> duty 0 (ms)",),
     "{:g}"),
    ("and **{} ms** (stuck at 1)", _RT + ("hall sensor stuck at 1 -> duty 0 (ms)",), "{:g}"),
    ("rpm 0 after **{} s**", _RT + ("stall: edges lost -> rpm reads 0 (s)",), "{:g}"),
    ("duty 0 after **{} s**; stays 0", _RT + ("stall: edges lost -> duty 0 (s)",), "{:g}"),
    ("0 → 95 % in **{} ms**", _RT + ("duty 0 -> limit (ms)",), "{:g}"),
    ("hang detected after **{} s**", _RT + ("liveness stops -> hang detected (s)",), "{:.2f}"),
    ("duty 0 after **{} s** (`watchdog_s`)",
     _RT + ("liveness stops -> watchdog reset (duty 0) (s)",), "{:.2f}"),
    ("**{} cuts** over 0–3 ms", ("safety", "power_cuts", "cuts"), "{}"),
    ("**{} old,", ("safety", "power_cuts", "old"), "{}"),
    (" {} new, 0 corrupt**", ("safety", "power_cuts", "new"), "{}"),
    ("new, {} corrupt**", ("safety", "power_cuts", "corrupt"), "{}"),
    ("bench: **{}\n  captures,", ("safety", "capture_losses", "captures"), "{}"),
    ("MB): {} accepted", ("safety", "fuzz", "expected", "frames_ok"),
     "group"),
    ("accepted, {} bad CRC", ("safety", "fuzz", "expected", "bad_crc"), "group"),
    ("bad CRC, {}\n  bad length", ("safety", "fuzz", "expected", "bad_length"),
     "group"),
    ("bad length, {} unknown type", ("safety", "fuzz", "expected", "unknown_type"), "group"),
    ("unknown type, {} wrong version", ("safety", "fuzz", "expected", "wrong_version"), "group"),
    ("MicroPython's decoder ({} s)", ("safety", "fuzz", "micropython_decoder", "wall_s"), "{:g}"),
    (" s, {} ACKs", ("safety", "fuzz", "micropython_app", "counts", "acks"), "group"),
    ("ACKs + {} NAKs", ("safety", "fuzz", "micropython_app", "counts", "naks"), "group"),
    ("**10⁶ frames** ({} MB)", ("safety", "fuzz", "bytes"), "mb"),
    ("its\n  App ({} s,", ("safety", "fuzz", "micropython_app", "wall_s"), "{:g}"),
    ("the host's decoder ({} s)", ("safety", "fuzz", "host_decoder", "wall_s"), "{:g}"),
]


def _value(path: tuple[str, ...]):
    node = RESULTS
    for key in path:
        node = node[key]
    return node


@pytest.mark.parametrize("quote, path, fmt", QUOTES, ids=[q[1][-1] for q in QUOTES])
def test_docs_safety_quotes_the_bench(quote, path, fmt):
    value = _value(path)
    text = quote.format(_group(value) if fmt == "group" else f"{value / 1e6:.1f}" if fmt == "mb"
                        else fmt.format(value))
    assert text in SAFETY, f"docs/safety.md should say {text!r} (bench/results.json {path})"


DASHBOARD = (ROOT / "docs" / "dashboard.md").read_text()
_LIVE = ("live",)
# docs/dashboard.md's `python -m bench live` figures, the same way
LIVE_QUOTES = [
    ("**{} page updates/s**", _LIVE + ("page_updates_per_s",), "{:g}"),
    ("latency **p50 {} ms**", _LIVE + ("latency_p50_ms",), "{:.0f}"),
    ("**p95 {} ms**", _LIVE + ("latency_p95_ms",), "{:.0f}"),
    ("max\n{} ms", _LIVE + ("latency_max_ms",), "{:.0f}"),
    ("dashboard **{} %** of a core", _LIVE + ("dashboard_cpu_percent",), "{:.0f}"),
    ("Chromium {} %", _LIVE + ("browser_cpu_percent",), "{:.0f}"),
    ("**{} frames lost**", _LIVE + ("dashboard_frames_lost",), "{}"),
    ("at load average\n{}.", _LIVE + ("load_average_1min",), "{:.1f}"),
]


@pytest.mark.parametrize("quote, path, fmt", LIVE_QUOTES, ids=[q[1][-1] for q in LIVE_QUOTES])
def test_docs_dashboard_quotes_the_bench(quote, path, fmt):
    text = quote.format(fmt.format(_value(path)))
    assert text in DASHBOARD, f"docs/dashboard.md should say {text!r} (bench/results.json {path})"
