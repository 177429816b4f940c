"""A continuous transfer function's poles and zeros: what an identified estimate
(host.identify) and model.json's model (host.files.modelfile) share."""

from __future__ import annotations

import numpy as np


class PolesZeros:
    """Poles and zeros (rad/s) of a transfer function held as ``num`` and ``den``,
    coefficients of s, highest power first."""

    num: tuple[float, ...] | np.ndarray
    den: tuple[float, ...] | np.ndarray

    @property
    def poles(self) -> np.ndarray:
        return np.roots(self.den)

    @property
    def zeros(self) -> np.ndarray:
        return np.roots(self.num) if len(self.num) > 1 else np.array([], complex)
