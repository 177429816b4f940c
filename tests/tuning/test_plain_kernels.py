"""The analysis kernels as plain Python (`host.jit.call_plain`, what a small batch runs)
give the compiled kernels' bits, on the loops a tuning run scores."""

import numpy as np
import pytest

from host import jit
from host.tuning import discrete, engine, loopconfig
from host.tuning.loopconfig import LoopConfig

PLANTS = {
    "second order": ([400.0], np.polymul([0.5, 1], [0.05, 1])),
    "the paper's, in rpm": ([300 * 8.86, 300 * 0.9537], [1.0, 1.069, 5.199, 0.5215]),
}
N = 200


def _controller(seed: int) -> discrete.ControllerTf:
    rng = np.random.default_rng(seed)
    q = np.rint(rng.uniform(0, 1, (N, 3)) * [0.05, 2.0, 0.004] * 2**23).astype(np.int64)
    q[:3] = [[q[0, 0], 0, q[0, 2]], [0, q[1, 1], 0], [q[2, 0], q[2, 1], 0]]  # no I, P or D
    return loopconfig.swarm_gains(q[:, 0], q[:, 1], q[:, 2], LoopConfig()).controller_tf()


def _both(kernel, *args):
    """``kernel``'s outputs (the arrays among ``args``, copied) compiled and as plain Python."""
    out = []
    for run in (kernel, lambda *a: jit.call_plain(kernel, *a)):
        copies = [a.copy() if isinstance(a, np.ndarray) else a for a in args]
        run(*copies)
        out.append([c for c in copies if isinstance(c, np.ndarray)])
    return out


@pytest.mark.parametrize("name", PLANTS)
@pytest.mark.parametrize("delay", (0, 1, 3))
def test_margins_noise_and_stability_as_plain_python_are_the_compiled_bits(name, delay):
    plant = discrete.discretise(*PLANTS[name], 200)
    ctl = _controller(delay)
    parts = discrete._loop_parts(plant, delay, ctl.a)
    empty = [np.full(N, np.nan) for _ in range(3)]
    compiled, plain = _both(discrete._margins_kernel, parts.g_p, parts.g_i, parts.g_d, ctl.kp,
                            ctl.ki_dt, ctl.b, *empty)
    for a, b in zip(compiled[-3:], plain[-3:], strict=True):
        assert np.array_equal(a, b)  # gm, pm, ms (ms squared |1 + L| as CPython's pow did)
    f_i, f_d, g = discrete._noise_parts(plant, delay, ctl.a)
    compiled, plain = _both(discrete._noise_kernel, f_i, f_d, g, ctl.kp, ctl.ki_dt, ctl.b,
                            np.empty(N))
    assert np.array_equal(compiled[-1], plain[-1])  # numpy's scalars divide differently
    char = (parts.char[0][None, :] + ctl.kp[:, None] * parts.char[1]
            + ctl.ki_dt[:, None] * parts.char[2] + ctl.b[:, None] * parts.char[3])
    compiled, plain = _both(discrete._schur_cohn, np.ascontiguousarray(char),
                            np.asarray(ctl.ki_dt == 0), np.zeros(N, dtype=np.bool_))
    assert np.array_equal(compiled[-1], plain[-1]) and 0 < compiled[-1].sum() < N


def test_the_stability_test_scales_by_numbas_own_powers():
    # rho ** -i as numba computes it: 1 / rho**i by squaring, which CPython's pow() is not
    width = 40
    compiled = [1.0 / discrete._power(discrete._RHO, i) for i in range(width)]
    plain = [1.0 / jit.plain(discrete._power)(discrete._RHO, i) for i in range(width)]
    assert compiled == plain
    assert compiled != [discrete._RHO ** -i for i in range(width)]


def test_the_hill_figures_as_plain_python_are_the_compiled_bits():
    rng = np.random.default_rng(4)
    rpm = 150.0 - rng.uniform(0.5, 8.0, 6) * np.exp(-np.arange(500)[:, None] / 40.0)
    rpm = np.ascontiguousarray(rpm + rng.normal(0.0, 0.05, rpm.shape))
    for measure in (True, False):
        compiled, plain = _both(engine._hill_kernel, rpm, 150.0, 2.0, measure, np.zeros(6),
                                np.zeros(6), np.full(6, -1, dtype=np.int64))
        for a, b in zip(compiled, plain, strict=True):
            assert np.array_equal(a, b)


def test_no_kernel_that_runs_as_plain_python_raises_to_a_power():
    # numba's x ** 2 is x * x and its x ** -n squares; CPython's pow() differs in the last bit
    import ast
    import inspect

    from host.tuning import closedloop, kernels

    assert closedloop.kernels is kernels
    for module in (kernels, discrete, engine):
        for name, value in vars(module).items():
            if isinstance(value, jit.Kernel) and value.py_func.__module__ == module.__name__:
                tree = ast.parse(inspect.getsource(value.py_func))
                powers = [ast.unparse(n) for n in ast.walk(tree)
                          if isinstance(n, ast.BinOp) and isinstance(n.op, ast.Pow)]
                assert powers == [], (module.__name__, name)
