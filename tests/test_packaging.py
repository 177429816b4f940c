"""The distribution ships every package of the tree: pyproject lists them by hand."""

import pathlib
import sys

import pytest
from setuptools import find_packages

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    tomllib = pytest.importorskip("tomli")

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_pyproject_lists_every_package_under_host_hil_sim_and_firmware():
    listed = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    found = find_packages(str(ROOT), include=["host", "host.*", "hil_sim", "hil_sim.*",
                                              "firmware", "firmware.*"])
    assert sorted(listed) == sorted(found)
