"""``host trial`` on the emulator's paper plant (its exact G(s) is the model): good gains kept,
unstable ones reverted by the board itself, and the model checks in front of both."""

from __future__ import annotations

import json

import pytest
from hosttools import gains, host, one_line_error, paper_model, sim

from host.files import gainsfile, modelfile

SPEED = 4
KP_Q23, KI_Q23, KD_Q23 = 244409, 114790, 41133  # the paper demo's firefly set (test_paper_step)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    out = tmp_path_factory.mktemp("trial")
    modelfile.write_model(out / "model.json", paper_model())
    gainsfile.write(out / "good.json", gains(KP_Q23, KI_Q23, KD_Q23))
    gainsfile.write(out / "wild.json", gains(10 * KP_Q23, 4 * KI_Q23, KD_Q23))
    return out


@pytest.fixture(scope="module")
def port():
    with sim("--plant", "paper", "--fresh", "--speed", str(SPEED)) as path:
        yield path


def _trial(port, files, name, *extra):
    return host("trial", port, str(files / name), "--model", str(files / "model.json"),
                "--from-rpm", "200", "-o", str(files / f"{name}.csv"), "--json", *extra,
                timeout=180)


def test_unstable_gains_are_refused_on_the_model_and_reverted_by_the_board(port, files):
    one_line_error(_trial(port, files, "wild.json"), "refusing to try", "on ", "--force")
    r = _trial(port, files, "wild.json", "--force")
    assert r.returncode == 3, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("host: trial reverted: the board reverted the gains: "), r.stderr
    result = json.loads(r.stdout)
    assert result["kept"] is False and result["by"] == "board"
    log = (files / "wild.json.csv").read_text().splitlines()
    rows = [line.split(",") for line in log if line and line[0].isdigit()]
    error = max(abs(float(row[2]) - float(row[3])) for row in rows)  # setpoint - rpm
    print(f"\n[trial] unstable gains: largest speed error before the revert {error:.1f} rpm")
    assert error < result["limit_rpm"] + 15  # caught near its limit at the latest
    st = json.loads(host("status", port, "--json").stdout)
    assert st["gains"]["kp_q23"] != 10 * KP_Q23  # the gains before the trial run again


def test_good_gains_are_kept(port, files):
    r = _trial(port, files, "good.json")
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout)
    assert result["kept"] is True, result
    assert result["measured"]["itae"] <= 2 * result["predicted"]["itae"] + 0.003
    st = json.loads(host("status", port, "--json").stdout)
    assert st["gains"]["kp_q23"] == KP_Q23 and st["mode_name"] == "idle"


def test_a_trial_needs_the_model(port, files):
    one_line_error(host("trial", port, str(files / "good.json")), "--model MODEL.json")


def test_a_table_trial_checks_every_entry_on_the_model_before_the_board_hears(tmp_path):
    """The step's gains (the entry at 210 rpm) pass on the model; the table's entries from
    228.6 rpm up (its last point's kp x 6) do not: refused before the port is opened (a port
    that does not exist: nothing reaches a board), naming each entry's speed."""
    import dataclasses

    from hosttools import run

    modelfile.write_model(tmp_path / "model.json", paper_model())
    points = [{"rpm": r, "kp_q23": round(KP_Q23 * s), "ki_q23": KI_Q23, "kd_q23": KD_Q23}
              for r, s in ((150.0, 1.0), (200.0, 1.0), (250.0, 6.0))]
    gainsfile.write(tmp_path / "table.json", dataclasses.replace(
        gains(KP_Q23, KI_Q23, KD_Q23), schedule={"by": "setpoint", "points": points}))
    r = run("trial", "/dev/no-such-board", str(tmp_path / "table.json"), "--model",
            str(tmp_path / "model.json"), "--from-rpm", "200")
    one_line_error(r, "refusing to try the table of", "table entry at 228.6 rpm",
                   "table entry at 250 rpm: phase margin 20.0 deg", "one model for all speeds",
                   "--force")
    assert "at 221.4 rpm" not in r.stderr


def test_each_table_entry_is_checked_with_the_gains_the_board_runs_at_its_speed():
    """`host.board.table.entries`' speeds pick exactly their entries on the board's grid
    (firmware.schedule.index), and each entry's margins are bit for bit those `trial.predict`
    gives the entry's gains as one set: the table's check and the step's are one rule."""
    from firmware.schedule import grid, index, steps
    from host.board import table, trial

    points = ((2400, KP_Q23, KI_Q23, KD_Q23), (3200, KP_Q23, KI_Q23, KD_Q23),
              (4000, 6 * KP_Q23, KI_Q23, KD_Q23))
    g = gains(KP_Q23, KI_Q23, KD_Q23)
    rows = table.entries(points)
    assert [q for _, q in rows] == grid(points) and len(rows) == 15
    rpm_q4 = tuple(pt[0] for pt in points)
    assert [index(rpm_q4, steps(3), round(rpm * 16)) for rpm, _ in rows] == list(range(15))
    checked = trial.entry_margins(paper_model(), g, points)
    for (rpm, margins), (_, q23) in zip(checked, rows, strict=True):
        assert margins == trial.predict(paper_model(), g, q23, 200.0, 210.0, 1.0)[0], rpm
    assert checked[0][1] != checked[-1][1]
