"""The dashboard live: end-to-end latency in the browser and the CPU it costs at 200 frames/s.

The emulated board (200 Hz control rate) streams every step; `host dashboard` (with its
embedded `host serve`) feeds a headless Chromium.  The page records, for each stream update,
the age of its newest point when the next animation frame draws it: Date.now() minus the
host's wall-clock time when the dashboard took that frame from its link (after the serve hop).
CPU is user+system time from /proc over the window, in % of one core: the dashboard process
(serve included) and every Chromium process of this run's profile.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
WINDOW_S = 10.0
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _cpu_s(pids: list[int]) -> float:
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        try:
            with open(f"/proc/{pid}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / tick
        except (OSError, IndexError, ValueError):
            pass  # gone meanwhile
    return total


def _pids_with(text: str) -> list[int]:
    out = []
    for name in os.listdir("/proc"):
        if name.isdigit():
            try:
                with open(f"/proc/{name}/cmdline", "rb") as f:
                    if text.encode() in f.read():
                        out.append(int(name))
            except OSError:
                pass
    return out


def _start(*args: str) -> tuple[subprocess.Popen, str]:
    p = subprocess.Popen([sys.executable, "-m", "host", *args], cwd=ROOT, text=True,
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
    return p, p.stdout.readline().strip()


def _end(p: subprocess.Popen) -> None:
    p.send_signal(signal.SIGTERM)
    try:
        p.wait(timeout=15)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


def run() -> dict:
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        return {"skipped": "playwright is not installed (pip install -e '.[dev]')"}
    if not os.path.exists(CHROMIUM):
        return {"skipped": "no chromium (make chromium)"}
    sim, port = _start("sim", "--fresh")
    dash, page_url = _start("dashboard", port, "--no-browser")
    profile = tempfile.mkdtemp(prefix="bench-live-")
    pw = sync_playwright().start()
    try:
        ctx = pw.chromium.launch_persistent_context(profile, executable_path=CHROMIUM,
                                                    headless=True, args=FLAGS,
                                                    viewport={"width": 1000, "height": 820})
        page = ctx.new_page()
        page.goto(page_url)
        page.wait_for_function("window.Bokeh !== undefined && Bokeh.documents.length > 0 && "
                               "Bokeh.documents[0].get_model_by_name('telemetry')"
                               ".data.t.length > 0", timeout=60_000)
        doc = "Bokeh.documents[0]"
        page.evaluate(f"{doc}.get_model_by_name('hold_rpm').value = 100")
        page.get_by_role("button", name="hold speed").click()
        time.sleep(3.0)  # warm: the JIT, the plot's first draws
        page.evaluate("window.__live_latency_ms = []")
        pids = [dash.pid]
        browser_pids = _pids_with(profile)
        t0, cpu_dash0, cpu_br0 = time.monotonic(), _cpu_s(pids), _cpu_s(browser_pids)
        time.sleep(WINDOW_S)
        elapsed = time.monotonic() - t0
        cpu_dash, cpu_br = _cpu_s(pids) - cpu_dash0, _cpu_s(browser_pids) - cpu_br0
        lat = sorted(page.evaluate("window.__live_latency_ms"))
        status = page.evaluate(f"{doc}.get_model_by_name('status').text")
        page.get_by_role("button", name="stop", exact=True).click()
        time.sleep(0.5)
        ctx.close()
    finally:
        pw.stop()
        _end(dash)
        _end(sim)
        shutil.rmtree(profile, ignore_errors=True)
    lost = status.split(" lost ")[1].split()[0] if " lost " in status else "?"

    def pct(q: float) -> float:
        return round(lat[min(len(lat) - 1, int(q * len(lat)))], 1) if lat else float("nan")

    return {"frame_rate_hz": 200, "window_s": round(elapsed, 1),
            "page_updates_per_s": round(len(lat) / elapsed, 1),
            "latency_p50_ms": pct(0.5), "latency_p95_ms": pct(0.95),
            "latency_max_ms": round(lat[-1], 1) if lat else float("nan"),
            "dashboard_cpu_percent": round(100 * cpu_dash / elapsed, 1),
            "browser_cpu_percent": round(100 * cpu_br / elapsed, 1),
            "dashboard_frames_lost": int(lost) if lost.isdigit() else lost,
            "load_average_1min": round(os.getloadavg()[0], 2)}
