"""tests/conftest.py's LONG_FIRST names test files that exist: a file renamed without it would
silently go back to starting wherever collection puts it."""

from pathlib import Path

from conftest import LONG_FIRST

TESTS = Path(__file__).resolve().parent


def test_every_long_first_name_is_one_test_file_outside_the_firmware_tests():
    for name in LONG_FIRST:
        found = [p for p in TESTS.rglob(name) if p.parent.name != "firmware"]
        assert len(found) == 1, (name, found)
