"""Gains survive power cuts: the emulator kills the firmware at many points inside a save.

Each cut lands a swept wall-clock delay after the T message whose service runs the save
(tests/sil_safety.py has the mechanics); after the reboot the board must run the old gains or
the new ones, with the store flag clear, never a corrupt set.  `python -m bench safety` runs
>= 100 cuts; this runs a sample, and shows that the sweep catches a store that writes in place.
"""

from __future__ import annotations

import shutil

from sil_safety import power_cut_sweep

from hil_sim import board_folder

N_CUTS_CI = 10

# A store that overwrites gains.bin in place, in two writes: the window the
# write-tmp-then-rename design closes, held open 20 ms (time.sleep_us) to be hit for sure.
IN_PLACE_SAVE = '''
    def save(self, kp_q23, ki_q23, kd_q23):
        import time
        record = pack_record(kp_q23, ki_q23, kd_q23)
        with open(self.path, "wb") as f:
            f.write(record[:9])
            f.flush()
            time.sleep_us(20_000)
            f.write(record[9:])
        self.gains = (kp_q23, ki_q23, kd_q23)
        self.saves += 1

    def _unused_save(self'''


def test_power_cuts_during_a_save_leave_the_old_or_the_new_gains():
    counts = power_cut_sweep(N_CUTS_CI)
    assert counts["corrupt"] == 0, counts
    assert counts["old"] + counts["new"] == N_CUTS_CI
    assert counts["boots"] == N_CUTS_CI + 1


def test_the_sweep_catches_a_store_that_writes_in_place(tmp_path):
    fw = tmp_path / "firmware"
    shutil.copytree(board_folder.FIRMWARE_SRC, fw,
                    ignore=shutil.ignore_patterns("__pycache__"))
    store = fw / "store.py"
    text = store.read_text()
    store.write_text(text.replace("\n    def save(self", IN_PLACE_SAVE, 1))
    board = tmp_path / "board"
    board_folder.flash(board, fw)
    counts = power_cut_sweep(N_CUTS_CI, max_delay_s=25e-3, board_dir=board, flash=False)
    assert counts["corrupt"] > 0, counts
