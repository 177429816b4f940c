"""Hills and the current limit on the emulator's road plant, through the pty, with the commands
a user types: `host step --hill` (the load step the firmware runs) and `host sim
--grade-step-at/--grade-percent` (a real torque step on the wheel), measured beside what the
tuner predicts on the road motor's own linearised model (`hil_sim.motor.Motor.small_signal_tf`,
so the model is exact and what is left is the loop).

A 10 rpm step runs into the power stage's 20 A limit: for a deliberately aggressive set the
tuner's linear loop predicts it 5x too good, and with the limit as the motor's acceleration at it
(`--accel-limit-rpm-per-s`, (Kt i_max - T_load) / J at R0) within 20 %.  The tuner's own ride
set for the road, from `host tune` on the model as a user runs it (quiet: its duty noise under
the limit), is measured beside its prediction on the step and the hill (issue 16, item 7).
"""

from __future__ import annotations

import json
import select
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from hosttools import ROOT, gains, host, one_line_error

from hil_sim.motor import RPM_PER_RAD_S, Motor, MotorParams, RoadLoad
from host.files import gainsfile, modelfile
from host.files.runlog import read_run
from host.tuning import discrete, engine, limits, loopconfig

SPEED = 8  # simulated seconds per wall second (the comm timeout is 2 s of wall time at any)
# The grade step's time is fixed on the emulator's clock before the host commands start: at
# 4x their start-up on a loaded machine leaves the wheel time to reach R0 and settle first.
GRADE_SPEED = 4
R0, R1, HILL = 150.0, 160.0, -0.05
# kp 0.303, ki 2.63: a 10 rpm step asks for 3 duty, deep into the 20 A limit (an old ride set
# of `host tune`'s, from before the duty noise limit: its duty noise std is 0.076 at 150 rpm)
AGGRESSIVE_Q23 = (2543631, 22045682, 21)
GENTLE_Q23 = (83886, 167772, 0)  # kp 0.01, ki 0.02: a hill that dips 1.7 rpm
# 1 % grade: m g sin(atan 0.01) r = 3.24 N m, through R / (Kt V_bus) (1 - dead band): 0.051 duty
GRADE_PERCENT = 1.0


def _road_physics() -> tuple[Motor, float, float]:
    """The road motor, its acceleration at the current limit at R0 (rpm/s), and the duty a
    1 % grade is worth."""
    motor = Motor(MotorParams(), RoadLoad())
    p, load = motor.params, motor.load
    w0 = R0 / RPM_PER_RAD_S
    t_load = (p.coulomb_nm + load.rolling_nm + p.b_nm_s_per_rad * w0 + load.drag_nm_s2 * w0 ** 2)
    j = p.j_kg_m2 + load.inertia_kg_m2
    accel = (p.kt_nm_per_a * p.i_max_a - t_load) / j * RPM_PER_RAD_S
    grade_nm = RoadLoad(grade_percent=GRADE_PERCENT).grade_nm
    duty = grade_nm * p.r_ohm * (1 - p.dead_band_duty) / (p.kt_nm_per_a * p.v_bus_v)
    return motor, accel, duty


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    out = tmp_path_factory.mktemp("road")
    motor, _, _ = _road_physics()
    num, den = motor.small_signal_tf(R0 / RPM_PER_RAD_S)
    k = num[0] / den[-1]
    modelfile.write_model(out / "model.json", modelfile.Model(
        num=num, den=den, sample_rate_hz=200.0, operating_point_duty=R0 / k,
        operating_point_rpm=R0, fit_estimation_percent=100.0, fit_validation_percent=100.0))
    gainsfile.write(out / "aggressive.json", gains(*AGGRESSIVE_Q23, gm_db=21.0, pm_deg=55.0))
    tuned = host("tune", str(out / "model.json"), "-o", str(out / "tuned.json"), timeout=180)
    assert tuned.returncode == 0, tuned.stderr  # the road's ride set, as a user gets it
    gainsfile.write(out / "gentle.json", gains(*GENTLE_Q23, gm_db=20.0, pm_deg=60.0))
    return out


def _sim(*extra: str, speed: float = SPEED) -> tuple[subprocess.Popen, str]:
    sim = subprocess.Popen([sys.executable, "-m", "host", "sim", "--plant", "road", "--fresh",
                            "--speed", str(speed), *extra], cwd=ROOT, stdout=subprocess.PIPE,
                           stderr=subprocess.PIPE, text=True)
    port = sim.stdout.readline().strip()
    assert port.startswith("/dev/"), sim.stderr.read()
    return sim, port


def _close(sim: subprocess.Popen) -> str:
    sim.send_signal(signal.SIGINT)
    try:
        return sim.communicate(timeout=20)[1]
    except subprocess.TimeoutExpired:
        sim.kill()
        return ""


@pytest.fixture(scope="module")
def measured(files):
    """Each measurement once on one emulated road: {name: `host step --json` output}."""
    _, accel, _ = _road_physics()
    sim, port = _sim()
    runs = {}
    model = ("--model", str(files / "model.json"))
    limit = ("--accel-limit-rpm-per-s", f"{accel:.4g}")
    try:
        for name, gain_file, args in (
                ("step", "aggressive.json", ("--rpm", str(R1), *model, *limit)),
                ("step, no limit", "aggressive.json", ("--rpm", str(R1), *model)),
                ("hill", "gentle.json", ("--hill", str(HILL), *model, *limit)),
                ("tuned step", "tuned.json", ("--rpm", str(R1), *model, *limit)),
                ("tuned hill", "tuned.json", ("--hill", str(HILL), *model, *limit))):
            pushed = host("push", port, str(files / gain_file))
            assert pushed.returncode == 0, pushed.stderr
            r = host("step", port, "--from-rpm", str(R0), "--seconds", "3", *args, "--json",
                     "-o", str(files / f"{len(runs)}.csv"), timeout=180)
            assert r.returncode == 0, r.stderr
            runs[name] = json.loads(r.stdout)
        runs["hill log"] = str(files / "2.csv")
        (files / "measured.json").write_text(json.dumps(runs))
        runs["table"] = host("step", port, "--from-rpm", str(R0), "--hill", str(HILL), "--seconds",
                             "1", *model, "-o", str(files / "t.csv"), timeout=180).stdout
    finally:
        _close(sim)
    return runs


def _print(title: str, got: dict, keys: tuple[str, ...]) -> None:
    """A measurement beside its prediction, for docs/tuning.md's road table (pytest -s)."""
    print(f"\n{title}: " + ", ".join(f"{k} {got[k]:.4g} measured / {got['predicted'][k]:.4g}"
                                     " predicted" for k in keys))


STEP_KEYS = ("itae", "rise_time_s", "settling_time_s", "overshoot_percent")
HILL_KEYS = ("hill_iae_rpm_s", "hill_max_dev_rpm", "hill_recovery_s")


def test_the_current_limit_in_the_tuners_loop_predicts_the_road_step(measured):
    got, linear = measured["step"], measured["step, no limit"]
    _, accel, _ = _road_physics()
    _print("aggressive set's step, with the limit", got, STEP_KEYS)
    _print("aggressive set's step, linear loop", linear, STEP_KEYS)
    print(f"peak acceleration {got['accel_max_rpm_per_s']:.4g} rpm/s, the limit {accel:.4g}")
    assert got["accel_max_rpm_per_s"] == pytest.approx(accel, rel=0.1)  # the log shows it
    assert got["itae"] == pytest.approx(got["predicted"]["itae"], rel=0.2)
    assert got["rise_time_s"] == pytest.approx(got["predicted"]["rise_time_s"], rel=0.2)
    assert linear["itae"] > 3 * linear["predicted"]["itae"]  # the linear loop alone: far off


def test_the_tuners_own_road_set_is_quiet_and_measured_as_predicted(measured, files):
    """`host tune`'s ride set on the road: duty noise under the limit, and its 10 rpm step
    (into the current limit) and its hill measured within 20 % of the prediction."""
    tuned = gainsfile.read(files / "tuned.json")
    row = tuned.methods[tuned.method]
    assert row["duty_noise"] <= tuned.objective["max_duty_noise"] == limits.MAX_DUTY_NOISE
    step, hill = measured["tuned step"], measured["tuned hill"]
    print(f"\ntuned ride set ({tuned.method}): kp {tuned.kp:.4g}, ki {tuned.ki:.4g}, kd "
          f"{tuned.kd:.3g}, duty noise {row['duty_noise']:.3g}")
    _print("tuned set's step", step, STEP_KEYS)
    _print("tuned set's hill", hill, HILL_KEYS)
    assert step["itae"] == pytest.approx(step["predicted"]["itae"], rel=0.2)
    assert hill["hill_iae_rpm_s"] == pytest.approx(hill["predicted"]["hill_iae_rpm_s"], rel=0.2)
    assert hill["hill_max_dev_rpm"] > 0.1  # deeper than the speed's resolution (1/16 rpm)


def test_a_hill_on_the_board_is_the_predicted_one(measured):
    got = measured["hill"]
    pred = got["predicted"]
    _print("gentle PI's hill", got, HILL_KEYS)
    assert got["hill_max_dev_rpm"] > 1.0  # a dip the measurement resolves (1/16 rpm steps)
    assert got["hill_iae_rpm_s"] == pytest.approx(pred["hill_iae_rpm_s"], rel=0.2)
    assert got["hill_max_dev_rpm"] == pytest.approx(pred["hill_max_dev_rpm"], rel=0.2)
    assert abs(got["hill_recovery_s"] - pred["hill_recovery_s"]) <= 0.2 * pred["hill_recovery_s"]
    log = read_run(measured["hill log"])
    assert log.meta["test"] == "hill" and np.all(log.setpoint_rpm == R0)  # the setpoint held
    table = measured["table"]
    assert "measured" in table and "predicted" in table and "rpm s" in table


def test_a_grade_step_on_the_emulated_road_is_the_hill_it_is_worth(files):
    """A 1 % grade on the wheel (a torque step) at the loop held at R0 through `host serve`:
    the speed's deviation is the tuner's prediction for the duty load the grade is worth."""
    _, _, grade_duty = _road_physics()
    t_grade_s = 80.0  # of simulated time: the wheel at R0 (from rest at ~10 rpm/s) and steady
    sim, port = _sim("--grade-step-at", str(t_grade_s), "--grade-percent", str(GRADE_PERCENT),
                     speed=GRADE_SPEED)
    serve = hold = rec = None
    events = ""
    try:
        pushed = host("push", port, str(files / "gentle.json"))
        assert pushed.returncode == 0, pushed.stderr
        serve = subprocess.Popen([sys.executable, "-m", "host", "serve", port], cwd=ROOT,
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        url = serve.stdout.readline().strip()
        assert url.startswith("socket://"), serve.stderr.read()
        # the capture first: its decimation 1 is the server's; setpoint's 10 is a multiple
        rec = subprocess.Popen([sys.executable, "-m", "host", "capture", url, "-o",
                                str(files / "grade.csv")], cwd=ROOT, stdout=subprocess.PIPE,
                               stderr=subprocess.PIPE, text=True)
        _wait_file(files / "grade.csv", 60.0)
        hold = subprocess.Popen([sys.executable, "-m", "host", "setpoint", url, str(R0)],
                                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        events = _wait_for(sim, "grade: ", 240.0)  # the emulator's own clock says when
        time.sleep(4.0 / GRADE_SPEED * 2)  # and 4 s of board time after it, at half speed
        rec.send_signal(signal.SIGINT)  # Ctrl-C ends an open-ended capture normally
        _, err = rec.communicate(timeout=60)
        assert rec.returncode == 0, err
    finally:
        for proc in (rec, hold, serve):
            if proc is not None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.communicate(timeout=20)
                except subprocess.TimeoutExpired:
                    proc.kill()
        events += _close(sim)
    assert f"grade: 0 -> {GRADE_PERCENT:g} %" in events
    log = read_run(files / "grade.csv")
    dev = log.rpm - R0
    # the step is where the dip starts: the last time at R0 before the speed leaves it by 0.5 rpm
    # the grade is where the speed, steady at R0 for 5 s (within 0.25 rpm), dips below it by
    # 0.5 rpm: from the last sample at R0 before that (the spin-up from rest comes first)
    steady = [k for k in np.nonzero(dev < -0.5)[0]
              if log.t_s[k] > 5.0 and np.all(np.abs(dev[(log.t_s > log.t_s[k] - 5.0)
                                                     & (log.t_s < log.t_s[k] - 0.5)]) <= 0.25)]
    assert steady, "the speed was never steady at R0 before a dip"
    left = steady[0]
    at = left - int(np.argmax(dev[left::-1] >= 0))
    t = log.t_s[at:] - log.t_s[at]
    grid = np.arange(0.0, min(t[-1], 3.0), 1 / 200)
    speed = np.interp(grid, t, log.rpm[at:])
    problem = engine.Problem(*_model_problem(files), ride=engine.Ride(hill_duty=-grade_duty))
    pred, _ = engine.hill(problem, np.array([GENTLE_Q23]) / 2**23)
    got = engine.hill_metrics(speed, R0, engine.hill_band_rpm(1.0, 0.0), 1 / 200)
    print(f"\n{GRADE_PERCENT:g} % grade's dip: IAE {got.iae_rpm_s[0]:.4g} rpm s, max "
          f"{got.max_dev_rpm[0]:.4g} rpm measured; for {-grade_duty:.4g} duty predicted "
          f"{pred.iae_rpm_s[0]:.4g}, {pred.max_dev_rpm[0]:.4g}")
    assert got.iae_rpm_s[0] == pytest.approx(pred.iae_rpm_s[0], rel=0.2)
    assert got.max_dev_rpm[0] == pytest.approx(pred.max_dev_rpm[0], rel=0.2)


def _wait_for(sim: subprocess.Popen, text: str, timeout_s: float) -> str:
    """The emulator's event lines up to the first holding ``text`` (AssertionError after
    ``timeout_s`` of wall time without it)."""
    seen, deadline = "", time.monotonic() + timeout_s
    while text not in seen:
        left = deadline - time.monotonic()
        assert left > 0 and select.select([sim.stderr], [], [], left)[0], seen
        line = sim.stderr.readline()
        assert line, seen  # the emulator ended
        seen += line
    return seen


def _wait_file(path, timeout_s: float) -> None:
    """Until the run log at ``path`` holds a row (its capture streams)."""
    deadline = time.monotonic() + timeout_s
    while not _rows(path):
        assert time.monotonic() < deadline, f"{path} never had a row"
        time.sleep(0.1)


def _rows(path) -> bool:
    text = path.read_text() if path.exists() else ""
    return "\nt_s," in text and text.split("\nt_s,", 1)[1].count("\n") >= 2


def _model_problem(files) -> tuple:
    model = modelfile.read_model(files / "model.json")
    plant = discrete.discretise(model.num, model.den, 200)
    return plant, loopconfig.LoopConfig(), R0, 3.0, "itae", engine.Constraints(), R0


def test_hill_errors_are_one_line(files):
    for args, words in ((("--rpm", "160", "--hill", "-0.05"), ("not both",)),
                        (("--hill", "-0.05"), ("--from-rpm",)),
                        (("--from-rpm", "150", "--hill", "0.9"), ("--hill 0.9",)),
                        (("--from-rpm", "150"), ("--rpm", "--hill"))):
        one_line_error(host("step", "/dev/ebike-tune-no-such-port", *args), *words)
