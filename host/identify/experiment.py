"""A simulated identification experiment: the one the accuracy figures are measured on.

Used by the tests and `bench identify`.
"""

from __future__ import annotations

import numpy as np

PAPER_NUM = np.array([8.86, 0.9537])  #: the paper's G(s), rpm per unit duty
PAPER_DEN = np.array([1.0, 1.069, 5.199, 0.5215])


def prbs_run(seed: int, fs_hz: float = 200.0, duration_s: float = 60.0, clock_s: float = 4.0,
             bits: int = 4, snr_db: float = 40.0, num: np.ndarray = PAPER_NUM,
             den: np.ndarray = PAPER_DEN, duty0: float = 0.5,
             amplitude: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A simulated identification experiment, the one the accuracy figures are measured on.

    A maximal-length PRBS of ``bits`` bits on a ``clock_s`` clock (by default one period = 15
    clocks of 4 s = 60 s), ``duty0 +- amplitude``, drives num/den (ZOH), at rest at duty0 at
    t = 0; white output noise ``snr_db`` below the output's variance.

    Returns
    -------
    (t_s, duty, rpm) : ndarray
    """
    from scipy import signal  # here only: `host identify` itself needs no scipy.signal

    rng = np.random.default_rng(seed)
    samples = int(round(duration_s * fs_hz))
    state = rng.integers(0, 2, bits)
    state[0] = 1
    seq = signal.max_len_seq(bits, state=state)[0]
    hold = int(round(clock_s * fs_hz))
    reps = samples // (len(seq) * hold) + 1
    duty = duty0 + amplitude * (2.0 * np.repeat(np.tile(seq, reps), hold)[:samples] - 1)
    t_s = np.arange(samples) / fs_hz
    clean = signal.lsim((num, den), duty - duty0, t_s, interp=False)[1] + duty0 * num[-1] / den[-1]
    noise = rng.standard_normal(samples) * np.std(clean) * 10 ** (-snr_db / 20)
    return t_s, duty, clean + noise
