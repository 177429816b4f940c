"""The tuner's scheduled loop against the firmware's: `firmware.pid.Pid` running a
`firmware.schedule.Schedule`, followed by `Failsafe.output`, on the same plant, gives the very
duties `closedloop.simulate(..., schedule=...)` gives, step for step; and the grid entry rule
of the kernel is the firmware's."""

import numpy as np
import pytest

from firmware.fixedpoint import DUTY_ONE, RPM_MAX_Q4
from firmware.schedule import Schedule, grid, index, steps
from host import jit
from host.tuning import closedloop, discrete, kernels, loopconfig, operating
from host.tuning.loopconfig import LoopConfig
from host.tuning.schedule import Point
from host.tuning.schedule import grid as tuner_grid

CONFIGS = [LoopConfig(),
           LoopConfig(rate_hz=250, d_filter_hz=100, delay_samples=3, slew_rpm_per_s=2000,
                      duty_slew_pct_per_s=333)]


def _table(rng, n):
    rpm = np.sort(rng.choice(np.arange(40, 400), n, replace=False)).astype(float)
    return [Point(float(r), (int(rng.uniform(0, 0.03) * 2**23), int(10 ** rng.uniform(-3, -1)
                                                                     * 2**23),
                             int(rng.uniform(0, 0.002) * 2**23)), "test") for r in rpm]


def _firmware_run(plant, config, points, setpoint_q4, start):
    """The board's speed mode under a schedule, written plainly: Pid + Schedule staged after a
    reset at the start, the failsafe's output, the float64 plant, the delayed rpm_q4."""
    pid = config.firmware_pid()
    table = [(int(round(p.rpm * 16)), *p.q23) for p in points]
    pid.reset(start.rpm_q4, start.duty_q27)
    pid.stage(Schedule(table, config.rate_hz, config.d_filter_hz))
    fs = config.firmware_output()
    fs.duty_q27 = start.duty_q27
    x, pending = start.x.copy(), [start.rpm_q4] * config.delay_samples
    duties, entries = [], []
    for s in setpoint_q4:
        y16 = 16.0 * float(plant.c[0] @ x)
        pending.append(int(np.rint(min(max(y16, -RPM_MAX_Q4), RPM_MAX_Q4))))
        duty = fs.output(pid.step(int(s), pending.pop(0)), 0)
        duties.append(duty)
        entries.append(pid.schedule.at)
        x = plant.a @ x + plant.b[:, 0] * (duty / DUTY_ONE)
    return duties, entries


@pytest.mark.parametrize("config", CONFIGS, ids=range(len(CONFIGS)))
@pytest.mark.parametrize("compiled", [True, False], ids=["compiled", "plain"])
def test_a_setpoint_profile_gives_the_firmwares_duties_under_a_schedule(config, compiled):
    rng = np.random.default_rng(config.rate_hz)
    for n in (2, 3, 5):
        points = _table(rng, n)
        k_rpm = rng.uniform(300, 700)
        plant = discrete.discretise([k_rpm], np.polymul([rng.uniform(0.2, 1.5), 1.0],
                                                        [0.02, 1.0]), config.rate_hz)
        start = operating.operating_point(plant, config, points[0].rpm * 0.8)
        # held below the table, through every segment, above it, and back down in steps
        levels = np.r_[points[0].rpm * 0.8, np.linspace(points[0].rpm, points[-1].rpm, 7),
                       points[-1].rpm * 1.1, points[1].rpm, points[0].rpm * 0.9]
        levels = np.minimum(levels, 0.9 * k_rpm)
        sp = np.repeat(np.rint(levels * 16).astype(np.int64), config.rate_hz // 4)
        _, sg, sched = tuner_grid(points, config)
        run = closedloop.simulate(plant, sg, sp, config, start=start, schedule=sched,
                                  compiled=compiled)
        want, entries = _firmware_run(plant, config, points, sp, start)
        assert len(set(entries)) >= n + 2  # the selection moved through the grid
        assert np.array_equal(run.duty_q27[:, 0], want), (n, config)
        assert np.any(run.duty_q27[:, 0] != run.duty_q27[0, 0])


def test_a_single_entry_schedule_path_is_the_plain_loop_for_a_constant_setpoint():
    # a steady setpoint never moves the entry: the run is that entry's gains' run, bit for bit
    config = LoopConfig()
    rng = np.random.default_rng(3)
    points = _table(rng, 3)
    plant = discrete.discretise([400.0], [0.5, 1.0], config.rate_hz)
    rpm = 0.5 * (points[0].rpm + points[1].rpm)
    start = operating.operating_point(plant, config, rpm)
    sp = np.full(400, start.rpm_q4)
    q, sg, sched = tuner_grid(points, config)
    entry = index(tuple(int(round(p.rpm * 16)) for p in points), steps(3), start.rpm_q4)
    one = loopconfig.swarm_gains(*q[entry], config)
    hill = np.r_[np.zeros(10), np.full(390, -0.05)]
    a = closedloop.simulate(plant, sg, sp, config, start=start, schedule=sched, load_duty=hill)
    b = closedloop.simulate(plant, one, sp, config, start=start, load_duty=hill)
    assert np.array_equal(a.duty_q27, b.duty_q27) and np.array_equal(a.rpm, b.rpm)


def test_the_kernels_entry_rule_is_the_firmwares():
    rng = np.random.default_rng(8)
    pick = jit.plain(kernels.schedule_index) if jit.COMPILED else kernels.schedule_index
    for n in range(2, 9):
        rpm_q4 = tuple(int(r) for r in np.sort(rng.choice(np.arange(0, RPM_MAX_Q4), n,
                                                          replace=False)))
        sched = np.array([steps(n), n, *rpm_q4], dtype=np.int64)
        xs = np.r_[rng.integers(-RPM_MAX_Q4, RPM_MAX_Q4, 300), rpm_q4,
                   np.array(rpm_q4) - 1, np.array(rpm_q4) + 1]
        for x in xs:
            want = index(rpm_q4, steps(n), int(x))
            assert kernels.schedule_index(sched, int(x)) == want == pick(sched, int(x))
        assert len(grid([(r, 1, 2, 3) for r in rpm_q4])) == (n - 1) * steps(n) + 1
