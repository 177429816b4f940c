"""docs/tuning.md's reliability tables are bench/results.json's: a `python -m bench tune` that
changes a number fails here until `python -m bench.bench_tune docs` writes the page again."""

from __future__ import annotations

import json
import pathlib

import pytest

from bench import bench_tune

ROOT = pathlib.Path(__file__).resolve().parent.parent
TUNE = json.loads((ROOT / "bench" / "results.json").read_text()).get("tune", {})
DOCS = (ROOT / "docs" / "tuning.md").read_text()
FIRST = next(iter(bench_tune.PLANTS))


@pytest.mark.parametrize("begin, end, _", bench_tune.TABLES)
def test_the_page_has_each_table_once_between_its_markers(begin, end, _):
    assert DOCS.count(begin) == 1 and DOCS.count(end) == 1
    assert DOCS.index(begin) < DOCS.index(end)


@pytest.mark.skipif(f"{FIRST}_firefly_evaluations_max" not in TUNE,
                    reason="bench/results.json's tune section predates the reliability table: "
                           "run `python -m bench tune`")
def test_docs_tuning_quotes_the_bench():
    table = bench_tune.docs_table(TUNE)
    assert f"{bench_tune.DOCS_BEGIN}\n{table}\n{bench_tune.DOCS_END}" in DOCS, (
        "docs/tuning.md's reliability table is not bench/results.json's: run "
        "`python -m bench.bench_tune docs`")


@pytest.mark.skipif(f"{FIRST}_ride_firefly_evaluations_max" not in TUNE,
                    reason="bench/results.json's tune section predates the ride's comparison "
                           "with scipy DE: run `python -m bench tune`")
def test_docs_tuning_quotes_the_benchs_ride_table():
    table = bench_tune.ride_docs_table(TUNE)
    assert f"{bench_tune.RIDE_BEGIN}\n{table}\n{bench_tune.RIDE_END}" in DOCS, (
        "docs/tuning.md's ride reliability table is not bench/results.json's: run "
        "`python -m bench.bench_tune docs`")
