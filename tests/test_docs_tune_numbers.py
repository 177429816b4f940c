"""docs/tuning.md's reliability table is bench/results.json's: a `python -m bench tune` that
changes a number fails here until `python -m bench.bench_tune docs` writes the page again."""

from __future__ import annotations

import json
import pathlib

import pytest

from bench import bench_tune

ROOT = pathlib.Path(__file__).resolve().parent.parent
TUNE = json.loads((ROOT / "bench" / "results.json").read_text()).get("tune", {})
DOCS = (ROOT / "docs" / "tuning.md").read_text()


def test_the_page_has_one_table_between_its_markers():
    assert DOCS.count(bench_tune.DOCS_BEGIN) == 1 and DOCS.count(bench_tune.DOCS_END) == 1
    assert DOCS.index(bench_tune.DOCS_BEGIN) < DOCS.index(bench_tune.DOCS_END)


@pytest.mark.skipif(f"{next(iter(bench_tune.PLANTS))}_firefly_evaluations_max" not in TUNE,
                    reason="bench/results.json's tune section predates the reliability table: "
                           "run `python -m bench tune`")
def test_docs_tuning_quotes_the_bench():
    table = bench_tune.docs_table(TUNE)
    assert f"{bench_tune.DOCS_BEGIN}\n{table}\n{bench_tune.DOCS_END}" in DOCS, (
        "docs/tuning.md's reliability table is not bench/results.json's: run "
        "`python -m bench.bench_tune docs`")
