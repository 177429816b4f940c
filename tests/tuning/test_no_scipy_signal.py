"""The tuner without scipy.signal, python-control and scipy.optimize (a fast `host tune`):
`discretise` gives the very bits scipy.signal's tf2ss, cont2discrete (zoh) and ss2tf give,
`continuous_ultimate` the gain margin python-control's `margin` finds, `brent.brentq` the root
scipy.optimize.brentq finds."""

import numpy as np
import pytest

from host.tuning import discrete


def _plants(count: int, seed: int):
    """Random strictly proper plants, orders 1..5, numerators up to one degree short, with
    stable, unstable and integrating poles, scaled as the model files hold them (rpm/duty)."""
    rng = np.random.default_rng(seed)
    for _ in range(count):
        order = int(rng.integers(1, 6))
        poles = rng.normal(0.0, 30.0, order)
        den = np.poly(poles) * rng.uniform(0.1, 10.0)
        if rng.random() < 0.2:
            den[-1] = 0.0  # an integrator
        num = rng.normal(0.0, 300.0, int(rng.integers(1, order + 1)))
        yield num, den


def _scipy_discretise(num, den, rate_hz):
    from scipy import signal

    a, b, c, d = signal.tf2ss(np.trim_zeros(num, "f"), np.trim_zeros(den, "f"))
    ad, bd, cd, _, _ = signal.cont2discrete((a, b, c, d), 1.0 / rate_hz, method="zoh")
    num_z, den_z = signal.ss2tf(ad, bd, cd, np.zeros((1, 1)))
    return ad, bd, cd, num_z[0], den_z


@pytest.mark.parametrize("rate_hz", [200.0, 1000.0, 37.5])
def test_discretise_is_scipy_signal_to_the_bit(rate_hz):
    for num, den in _plants(150, seed=int(rate_hz)):
        plant = discrete.discretise(num, den, rate_hz)
        want = _scipy_discretise(num, den, rate_hz)
        got = (plant.a, plant.b, plant.c, plant.num_z, plant.den_z)
        for name, g, w in zip(("A", "B", "C", "num", "den"), got, want, strict=True):
            assert g.shape == w.shape and np.array_equal(g, w), (name, num, den)


def test_discretise_keeps_scipy_signal_out():
    import subprocess
    import sys

    from tests.hosttools import ROOT

    code = ("import sys\nfrom host.tuning import discrete\n"
            "discrete.discretise([40.0], [1.0, 2.0, 3.0], 200.0)\n"
            "print('scipy.signal' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    assert out.strip() == "False"


def _control_margin(num, den):
    import control

    gm, _, w180, _ = control.margin(control.tf(np.asarray(num, float), np.asarray(den, float)))
    return gm, w180


def test_continuous_ultimate_is_python_controls_margin():
    from host.tuning import zn

    finite = 0
    for seed in range(3):
        for num, den in _plants(120, seed=100 + seed):
            got = zn._gain_margin(np.asarray(num, float), np.asarray(den, float))
            want = _control_margin(num, den)
            for g, w in zip(got, want, strict=True):
                assert (np.isnan(g) and np.isnan(w)) or g == w, (num, den, got, want)
            ult = zn.continuous_ultimate(num, den)
            finite += ult.finite
            if ult.finite:
                assert ult.ku == want[0] and ult.w180_rad_s == want[1]
    assert finite > 50  # the plants reach -180 deg often enough to test the crossing


def test_the_zn_tuner_imports_no_scipy_signal_control_or_optimize():
    import subprocess
    import sys

    from tests.hosttools import ROOT

    code = ("import sys\nfrom host.tuning import zn, discrete\n"
            "zn.continuous_ultimate([40.0], [1.0, 2.0, 3.0, 1.0])\n"
            "zn.discrete_ultimate(discrete.discretise([40.0], [1.0, 2.0], 200.0), 1)\n"
            "print(sorted({'scipy.signal', 'control', 'scipy.optimize'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                         text=True, check=True).stdout
    assert out.strip() == "[]"


def test_brentq_is_scipys_to_the_bit():
    from scipy import optimize

    from host.tuning import brent

    rng = np.random.default_rng(5)
    roots = 0
    for _ in range(600):
        c, r = rng.normal(size=4), rng.uniform(-1.0, 1.0)

        def f(x, c=c, r=r):
            return ((x - r) * (c[0] + c[1] * x * x) + c[2] * np.sin(3 * (x - r)) * (x - r)
                    + c[3] * (x - r) ** 3)

        a, b = -1.0 - rng.random(), 1.0 + rng.random()
        for xtol in (1e-12 * b, 2e-12, 1e-6):
            try:
                want = optimize.brentq(f, a, b, xtol=xtol)
            except ValueError:
                with pytest.raises(ValueError):
                    brent.brentq(f, a, b, xtol)
                continue
            assert brent.brentq(f, a, b, xtol) == want, (c, r, a, b, xtol)
            roots += 1
    assert roots > 1000


def test_discrete_ultimate_is_the_same_bits_as_with_scipys_brentq(monkeypatch):
    from scipy import optimize

    from host.tuning import brent, zn

    for num, den in _plants(60, seed=9):
        plant = discrete.discretise(num, den, 200.0)
        for delay in (1, 2):
            try:
                ours = zn.discrete_ultimate(plant, delay)
            except ValueError:
                continue
            with monkeypatch.context() as m:
                m.setattr(brent, "brentq", lambda f, a, b, xtol: optimize.brentq(f, a, b,
                                                                                 xtol=xtol))
                theirs = zn.discrete_ultimate(plant, delay)
            assert ours == theirs or (ours.ku == theirs.ku == np.inf)  # every field: ==
