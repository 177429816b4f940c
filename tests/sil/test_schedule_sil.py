"""A gain table by speed on the emulated board (the real firmware on a pty), driven with the
host commands a user types: ``host push`` of a 3-point table, the gains the board runs at and
between its points (each step's run log records them) against firmware/schedule.py's grid, a
table tried and kept, and an unstable table tried and reverted by the board, which restores the
table that ran before it whole."""

from __future__ import annotations

import json

import pytest
from hosttools import host, paper_model, sim, table_file

from firmware.fixedpoint_host import rpm_to_q4
from firmware.schedule import grid, index, steps
from host.files import modelfile
from host.files.runlog import read_run

SPEED = 4
KP, KI, KD = 244409, 114790, 41133  # the paper demo's firefly set (test_paper_step)
RPMS = (150.0, 200.0, 250.0)


def _table_file(path, scale: tuple[float, float, float], kp_scale: float = 1.0) -> tuple:
    """A gains file whose schedule has the firefly set scaled by ``scale`` at RPMS (and every
    kp by ``kp_scale``); its board points."""
    return table_file(path, (KP, KI, KD), RPMS, scale, kp_scale)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    out = tmp_path_factory.mktemp("schedule")
    modelfile.write_model(out / "model.json", paper_model())
    tables = {"first": _table_file(out / "first.json", (0.8, 1.0, 1.15)),
              "second": _table_file(out / "second.json", (0.9, 1.05, 1.1)),
              "wild": _table_file(out / "wild.json", (1.0, 1.0, 1.0), kp_scale=12.0)}
    return out, tables


@pytest.fixture(scope="module")
def port():
    with sim("--plant", "paper", "--fresh", "--speed", str(SPEED)) as path:
        yield path


def _status(port) -> dict:
    r = host("status", port, "--json")
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def _board_points(st: dict) -> tuple:
    return tuple((rpm_to_q4(pt["rpm"]), pt["kp_q23"], pt["ki_q23"], pt["kd_q23"])
                 for pt in st["schedule"]["points"])


def test_a_pushed_table_runs_the_grid_entry_of_each_held_speed(port, files):
    out, tables = files
    table = tables["first"]
    r = host("push", port, str(out / "first.json"))
    assert r.returncode == 0, r.stderr
    assert "a table of 3 points by setpoint, verified" in r.stdout
    st = _status(port)
    assert _board_points(st) == table and st["schedule"]["entry"] is None  # idle: staged
    g = grid(table)
    rpm_q4 = tuple(pt[0] for pt in table)
    for r0 in (150.0, 175.0, 230.0, 120.0):  # at, between and below the points
        log = out / f"hold{r0:g}.csv"
        r = host("step", port, "--from-rpm", f"{r0:g}", "--rpm", f"{r0 + 5:g}", "--seconds",
                 "0.5", "-o", str(log), timeout=120)
        assert r.returncode == 0, r.stderr
        meta = read_run(log).meta  # the gains the board ran while it held r0
        ran = tuple(int(meta[k]) for k in ("kp_q23", "ki_q23", "kd_q23"))
        assert ran == g[index(rpm_q4, steps(3), rpm_to_q4(r0))], r0
        assert meta["gain_table"] == " ".join(":".join(map(str, pt)) for pt in table)
    assert "3 points at 150, 200, 250 rpm, by setpoint" in host("status", port).stdout


def test_a_table_tried_and_kept_then_a_wild_one_reverted_restores_it_whole(port, files):
    out, tables = files
    r = host("trial", port, str(out / "second.json"), "--model", str(out / "model.json"),
             "--from-rpm", "200", "-o", str(out / "second.csv"), "--json", timeout=180)
    assert r.returncode == 0, r.stderr
    result = json.loads(r.stdout)
    assert result["kept"] is True and result["table"] == [list(pt) for pt in tables["second"]]
    assert _board_points(_status(port)) == tables["second"]
    r = host("trial", port, str(out / "wild.json"), "--force", "--from-rpm", "200", "-o",
             str(out / "wild.csv"), "--json", timeout=180)
    assert r.returncode == 3, r.stderr
    result = json.loads(r.stdout)
    assert result["kept"] is False and result["by"] == "board", result
    st = _status(port)
    assert _board_points(st) == tables["second"]  # the table before the trial, whole
    print(f"\n[schedule] wild table reverted by the board: {result['why']}")
