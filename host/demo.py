"""``make demo``: the whole chain on the emulator, with the `host` commands a user types.

    python -m host.demo [--plant bench|road|paper] [--out out] [--speed 4] [--rpm 250]
                        [--small-from-rpm 200] [--small-rpm 210] [--small-seconds 2]

Starts `host sim`, flashes it, excites and captures a PRBS run, identifies the plant, tunes it
by every method (Ziegler–Nichols, SIMC, AMIGO, firefly), pushes each set of gains in turn, runs
the same step test with each, and prints the measured figures beside the predicted ones.  Plots
go to the output folder.  Every step is a subprocess running ``python -m host ...`` exactly as a
user would type it.

Two step tests, each tuned for and measured the same way: the paper's step from rest to
``--rpm`` with the paper's objective (``--objective itae``; its duty sits at the 95 % limit and
the motor at its current limit, which no linear model has: it measures the actuator), then the
ride objective (the default) at ``--small-from-rpm``: its small step to ``--small-rpm`` from the
loop held steady, inside the limits, which measures the tuning; and its hill, the load step the
board runs (`host step --from-rpm R0 --hill DUTY`), measured beside the tuner's hill IAE; and its
duty noise at R0, measured on a second emulator whose hall stamps jitter as the ride was tuned
for (``host sim --set jitter_us=J``, ``host tune --edge-jitter-us J``): the steps and hills run
without it, since their predictions are of the loop without noise and a 20 us jitter's 0.43 rpm
would swamp a 10 rpm step's ITAE.  Ms is the tuner's prediction.

On the road (``--plant road``) nothing jumps the duty: the excitation is a setpoint PRBS the
board's own loop follows (`host excite --closed-loop`), `host identify` fits through that loop,
and, while the board still runs its untuned linear loop, it surveys three speeds (`host
survey`), tunes a gain table by speed (`host tune --schedule`) and at the end prints whether
it pays against the single best set (pushing the table if so).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

from host import plots

FIGURES = (("rise_time_s", "rise s"), ("settling_time_s", "settle s"),
           ("overshoot_percent", "overshoot %"), ("itae", "ITAE s^2"), ("peak_duty", "peak duty"))
# predicted by the tuner (the hill's IAE and the duty noise measured beside it where the demo
# ran the hill and the noise run)
PREDICTED = (("hill_iae_rpm_s", "hill IAE rpm s"), ("ms", "Ms"), ("duty_noise", "duty noise"))
HALL_JITTER_US = 20.0  # the hall stamps' jitter (std, us) the ride is tuned for and measured at
NOISE_SETTLE_S = 2.0  # the steady window the duty noise is measured over: its std to ~7 %


class DemoError(Exception):
    pass


def _say(text: str) -> None:
    print(f"\n== {text}", flush=True)


def host(*args: str, json_out: bool = False) -> dict | None:
    """Run one `host` command as a user would; its output shows; DemoError if it fails."""
    cmd = [sys.executable, "-m", "host", *args]
    print("$ host " + " ".join(args), flush=True)
    proc = subprocess.run(cmd, stdout=subprocess.PIPE if json_out else None, text=True)
    if proc.returncode != 0:
        raise DemoError(f"`host {args[0]}` failed (exit {proc.returncode})")
    return json.loads(proc.stdout) if json_out else None


def start_sim(plant: str, speed: float, *extra: str) -> tuple[subprocess.Popen, str]:
    cmd = [sys.executable, "-m", "host", "sim", "--plant", plant, "--fresh", "--speed", str(speed),
           *extra]
    print("$ host " + " ".join(cmd[3:]) + " &", flush=True)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    port = proc.stdout.readline().strip() if proc.stdout else ""
    if not port:
        proc.wait(timeout=10)
        raise DemoError("`host sim` did not print its port")
    print(f"emulator serving on {port}")
    return proc, port


def stop_sim(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()


STEPPED = ("firefly", "zn", "simc-pi", "amigo-pid")  # the default: one of each family


def stepped(gains: dict, wanted: tuple[str, ...] | None) -> list[str]:
    """The file's methods to push and step: ``wanted`` (None: all), and the chosen one."""
    return [m for m in gains["methods"] if wanted is None or m in wanted or m == gains["method"]]


def run_chain(plant: str, out: pathlib.Path, speed: float, rpm: float, small,
              wanted: tuple[str, ...] | None = STEPPED) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    sim, port = start_sim(plant, speed)
    try:
        _say("flash the firmware onto the (emulated) board")
        host("flash", port, "--yes")
        if plant == "road":  # no open-loop duty jumps on a road: the board holds the speed
            _say("excite: PRBS on the setpoint around 150 rpm, the board's own loop holding it "
                 "(closed loop: safe on the road), captured to a CSV")
            host("excite", port, *ROAD_EXCITE, "-o", str(out / "prbs.csv"))
            _say("identify: through the known loop (the log's header says closed loop), the "
                 "rider's mechanical pole and a pole-zero pair for the delay")
            host("identify", str(out / "prbs.csv"), *ROAD_ORDER, "-o", str(out / "model.json"),
                 "--plot", str(out / "fit.png"))
            scheduled = schedule_section(port, out)  # on the board's untuned, linear loop
        else:
            _say("excite: PRBS on the duty around an operating point, captured to a CSV")
            host("excite", port, "-o", str(out / "prbs.csv"))
            # --auto: the paper's 3 poles and 1 zero cannot hold both the loop's delay and the
            # paper plant's slow pole-zero pair; the order is chosen on held-out data
            _say("identify: a transfer function from duty to rpm, its order chosen on held-out "
                 "data")
            host("identify", str(out / "prbs.csv"), "--auto", "-o", str(out / "model.json"),
                 "--plot", str(out / "fit.png"))
        _say("tune for the paper's step from rest: every method on the firmware's own loop")
        host("tune", str(out / "model.json"), "--objective", "itae", "--setpoint", str(rpm), "-o",
             str(out / "gains.json"), "--plot", str(out / "tune.png"))
        gains = json.loads((out / "gains.json").read_text())
        measured = {}
        for method in stepped(gains, wanted):
            _say(f"push the {method} gains and run a {rpm:g} rpm step")
            measured[method] = push_and_step(port, out, method, ("--rpm", str(rpm),
                                                                 "--seconds", "10"),
                                             predicted=gains["methods"][method])
        result = {"gains": gains, "measured": measured,
                  "small": small_signal(port, out, small, wanted)}
        if plant == "road":
            result["schedule"] = scheduled
            if scheduled["decision"].get("pays"):
                _say("the schedule pays: push the table")
                host("push", port, str(out / "gains_schedule.json"))
    finally:
        stop_sim(sim)
    noise_section(plant, out, speed, small, result["small"]["measured"])
    return result


def noise_section(plant: str, out: pathlib.Path, speed: float, small,
                  measured: dict) -> None:
    """Each ride method that ran, pushed onto a second emulator whose hall stamps jitter by
    `HALL_JITTER_US` (the figure the ride was tuned for), held at ``small.from_rpm``: its duty
    noise there (`host step --from-rpm`'s, over `NOISE_SETTLE_S`), into ``measured[method]
    ["noise"]``; a method whose run fails is a row, not the end."""
    r0, r1 = str(small.from_rpm), str(small.rpm)
    _say(f"the duty noise at {r0} rpm: a fresh emulator whose hall stamps jitter by "
         f"{HALL_JITTER_US:g} us (std), what the ride was tuned for")
    sim, port = start_sim(plant, speed, "--set", f"jitter_us={HALL_JITTER_US:g}")
    try:
        for method in ran(measured):
            force = ("--force",) if measured[method].get("forced") else ()
            host("push", port, str(out / "gains_small.json"), "--method", method, *force)
            try:
                got = host("step", port, "--from-rpm", r0, "--rpm", r1, "--seconds", "0.5",
                           "--settle-s", f"{NOISE_SETTLE_S:g}", "--model",
                           str(out / "model.json"), "--json", "-o",
                           str(out / f"noise_{method}.csv"), json_out=True) or {}
            except DemoError as exc:
                print(f"(the {method} noise run failed: {exc}; the motor is stopped)")
                host("stop", port)
                measured[method]["noise"] = {"failed": str(exc)}
                continue
            measured[method]["noise"] = {
                "duty_noise": got.get("duty_noise"),
                "duty_noise_window_s": got.get("duty_noise_window_s"),
                "predicted": got.get("predicted", {}).get("duty_noise")}
    finally:
        stop_sim(sim)


# The road's identification (docs/identification.md): 500 ms bits put the PRBS's energy
# where the rider's ~6 s mechanical time constant is; the survey's speeds stay under the
# ~285 rpm the road allows at the 95 % duty limit (less the hill's 5 %).
ROAD_EXCITE = ("--closed-loop", "--setpoint-rpm", "150", "--amplitude-rpm", "20", "--bit-ms",
               "500", "--seconds", "130")
ROAD_ORDER = ("--poles", "2", "--zeros", "1")
ROAD_SURVEY = ("--speeds", "100,175,250", "--bit-ms", "500", "--seconds", "64",
               *ROAD_ORDER, "--settle-timeout-s", "240")


def schedule_section(port: str, out: pathlib.Path) -> dict:
    """Survey the road at three speeds (closed loop, on the gains the board runs: its
    defaults, slow but linear -- tuned ones would drive a +-20 rpm setpoint PRBS from duty 0
    to 95 %), tune a schedule and say whether it pays."""
    _say("survey: the plant at 100, 175 and 250 rpm, each identified in closed loop")
    host("survey", port, *ROAD_SURVEY, "-o", str(out / "survey"))
    _say("tune a gain table by speed, and the single best set, and compare them")
    gains = host("tune", "--schedule", str(out / "survey" / "survey.json"), "-o",
                 str(out / "gains_schedule.json"), "--json", json_out=True) or {}
    return {"gains": gains, "decision": gains.get("objective", {}).get("schedule_decision", {})}


def schedule_table(result: dict) -> str:
    """The schedule against the single set at each surveyed speed and between, and the rule's
    verdict."""
    d = result["decision"]
    lines = [f"{'rpm':>8} {'model':>9} " + " ".join(
        f"{h:>22}" for h in ("step ITAE single/sched", "hill IAE single/sched",
                             "duty noise single/sched", "Ms single/sched"))]
    for row in d.get("rows", []):
        a, b = row["single"], row["schedule"]
        lines.append(f"{row['rpm']:>8g} {row['model']:>9} " + " ".join(
            f"{_fmt(a[k]) + ' / ' + _fmt(b[k]):>22}"
            for k in ("itae", "hill_iae_rpm_s", "duty_noise", "ms")))
    lines.append(f"decision: {d.get('reason', '-')}")
    return "\n".join(lines)


def small_signal(port: str, out: pathlib.Path, small,
                 wanted: tuple[str, ...] | None = STEPPED) -> dict:
    """Tune and measure the small step from the loop held at ``small.from_rpm``."""
    r0, r1, seconds = (str(v) for v in (small.from_rpm, small.rpm, small.seconds))
    _say(f"the ride at {r0} rpm: its step {r0} -> {r1} rpm, a hill and the hall noise, over "
         f"{seconds} s")
    host("tune", str(out / "model.json"), "--from-rpm", r0, "--setpoint", r1, "--horizon",
         seconds, "--edge-jitter-us", f"{HALL_JITTER_US:g}", "-o", str(out / "gains_small.json"),
         "--plot", str(out / "tune_small.png"))
    gains = json.loads((out / "gains_small.json").read_text())
    measured = {}
    hill = str(gains["objective"].get("hill_duty", -0.05))
    for method in stepped(gains, wanted):
        _say(f"push the {method} gains, run the {r0} -> {r1} rpm step and a {hill} duty hill "
             f"at {r0} rpm")
        measured[method] = push_and_step(
            port, out, method, ("--from-rpm", r0, "--rpm", r1, "--seconds", seconds),
            "_small", gains["methods"][method])
        if method not in ran(measured):
            continue
        measured[method]["hill"] = host(
            "step", port, "--from-rpm", r0, "--hill", hill, "--seconds", seconds, "-o",
            str(out / f"hill_{method}.csv"), "--json", json_out=True) or {}
    return {"gains": gains, "measured": measured}


def push_and_step(port: str, out: pathlib.Path, method: str, step_args: tuple,
                  tag: str = "", predicted: dict | None = None) -> dict:
    """Push one method's gains and run the step; a method that cannot run is a row, not the end.

    Gains `host push` refuses for their margins are forced (the emulator can take them), except
    those unstable on the model: measuring a divergent loop shows nothing, so they are skipped.
    A step that fails (it did not settle, say) is recorded and the motor stopped.
    """
    gains_path = str(out / f"gains{tag}.json")
    try:
        host("push", port, gains_path, "--method", method)
        forced = False
    except DemoError:
        if (predicted or {}).get("gain_margin_db") == "-inf":
            print(f"(push refused the {method} gains: their loop is unstable on the model, so "
                  "the demo does not force them onto the motor)")
            return {"skipped": "unstable on the model"}
        print(f"(push refused the {method} gains for their margins; the emulator can take "
              "them, a real motor should not: pushing with --force to measure them)")
        host("push", port, gains_path, "--method", method, "--force")
        forced = True
    try:
        result = host("step", port, *step_args, "-o", str(out / f"step{tag}_{method}.csv"),
                      "--json", json_out=True) or {}
    except DemoError as exc:
        print(f"(the {method} step failed: {exc}; the motor is stopped and the demo goes on)")
        host("stop", port)
        return {"forced": forced, "failed": str(exc)}
    result["forced"] = forced
    return result


def ran(measured: dict) -> list[str]:
    """The methods whose step ran to the end (not skipped, not failed)."""
    return [m for m, got in measured.items() if "skipped" not in got and "failed" not in got]


def table(gains: dict, measured: dict) -> str:
    objective = gains["objective"]
    r0 = objective.get("from_rpm", 0)
    step = (f"0 -> {objective['setpoint_rpm']:g} rpm step from rest" if not r0 else
            f"{r0:g} -> {objective['setpoint_rpm']:g} rpm step from steady state, "
            f"e / (r - {r0:g} rpm)")
    lines = [f"objective: {objective['name']} = {objective['units']}, {step}, "
             f"0..{objective['horizon_s']:g} s",
             f"{'method':>18} " + " ".join(f"{label:>22}" for _, label in FIGURES)
             + " " + " ".join(f"{label:>17}" for _, label in PREDICTED)
             + "   (measured on the emulator / predicted by the tuner; a lone figure is "
               "predicted)"]
    for method, row in gains["methods"].items():
        got = measured.get(method, {})
        cells = [f"{_fmt(got.get(key))} / {_fmt(row.get(key))}" for key, _ in FIGURES]
        # measured where the demo ran the hill and the noise run on the board
        extra = {**got.get("hill", {}), **{k: v for k, v in got.get("noise", {}).items()
                                           if k == "duty_noise"}}
        cells += [((f"{_fmt(extra[key])} / " if key in extra else "") + _fmt(row.get(key)))
                  .rjust(17) for key, _ in PREDICTED]
        mark = (" (forced)" if got.get("forced") else "") + (
            f" (not run: {got['skipped']})" if "skipped" in got else "") + (
            " (its step failed)" if "failed" in got else "") + (
            " * chosen" if method == gains["method"] else "")
        lines.append(f"{method:>18} " + " ".join(f"{c:>22}" for c in cells[:len(FIGURES)])
                     + " " + " ".join(cells[len(FIGURES):]) + mark)
    if not ran(measured):
        lines.append("no method's step ran to the end")
        return "\n".join(lines)
    best = min(ran(measured), key=lambda m: measured[m].get("itae", float("inf")))
    lines.append(f"lowest measured ITAE: {best}")
    if "firefly" in ran(measured) and best != "firefly":
        lines.append(f"firefly does not beat {best} on this step as measured: where the duty or "
                     "current limit binds, the step measures the actuator, which no linear model "
                     "predicts (docs/tuning.md)")
    return "\n".join(lines)


def _fmt(x) -> str:
    return "-" if x is None else f"{x:.4g}" if not isinstance(x, str) else x


def draw(out: pathlib.Path, gains: dict, methods: list[str]) -> None:
    plots.demo_steps(out, methods, "")
    plots.demo_steps(out, methods, "_small")
    plots.demo_bode(out, gains, methods)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m host.demo", description=__doc__.split("\n")[0])
    parser.add_argument("--plant", choices=("bench", "road", "paper"), default="bench")
    parser.add_argument("--out", default="out", type=pathlib.Path)
    parser.add_argument("--speed", type=float, default=None,
                        help="emulated seconds per wall second (the host's heartbeat allows ~6; "
                             "default 4, on the road 2: its survey at 4 ended on the board's 2 s "
                             "silence timeout in both runs tried, at a load of 10-20)")
    parser.add_argument("--rpm", type=float, default=250.0,
                        help="the step from rest: its setpoint")
    parser.add_argument("--small-from-rpm", dest="from_rpm", type=float, default=200.0,
                        help="the small step: the speed it starts from, held steady")
    parser.add_argument("--small-rpm", type=float, default=210.0,
                        help="the small step: its setpoint (inside the duty and current limits)")
    parser.add_argument("--small-seconds", dest="seconds", type=float, default=2.0,
                        help="the small step: tuning horizon and time measured")
    parser.add_argument("--methods", default=",".join(STEPPED),
                        help="the methods pushed and stepped on the emulator, comma-separated, "
                             "or 'all' (the tables list every method, predicted)")
    args = parser.parse_args(argv)
    if args.speed is None:
        args.speed = 2.0 if args.plant == "road" else 4.0
    wanted = None if args.methods == "all" else tuple(args.methods.split(","))
    small = argparse.Namespace(from_rpm=args.from_rpm, rpm=args.small_rpm, seconds=args.seconds)
    os.environ.setdefault("MPLBACKEND", "Agg")
    t0 = time.monotonic()
    print(f"ebike-tune demo: plant {args.plant}, output in {args.out}/")
    try:
        result = run_chain(args.plant, args.out, args.speed, args.rpm, small, wanted)
        draw(args.out, result["gains"], sorted(set(ran(result["measured"]))
                                               & set(ran(result["small"]["measured"]))))
    except DemoError as exc:
        print(f"demo: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("demo: interrupted", file=sys.stderr)
        return 130
    _say("results: the step from rest (the paper's: duty and current limits)")
    print(table(result["gains"], result["measured"]))
    _say("results: the ride at the operating point (its small step inside the limits: the "
         f"tuning; its hill and its duty noise, with the halls jittered by {HALL_JITTER_US:g} "
         "us, on the board too, measured / predicted; Ms predicted)")
    print(table(result["small"]["gains"], result["small"]["measured"]))
    if "schedule" in result:
        _say("results: a gain schedule on the road (predicted on the surveyed models; between "
             "two speeds on the mean of their models)")
        print(schedule_table(result["schedule"]))
    (args.out / "demo.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nplots: {args.out}/fit.png, tune.png, steps.png, tune_small.png, "
          "steps_small.png, bode.png; "
          f"everything in {args.out}/demo.json ({time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
