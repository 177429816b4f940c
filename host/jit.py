"""numba's ``njit`` when it is installed, the plain Python function when it is not.

The tuner's inner loops (`host.tuning.closedloop`, `host.tuning.discrete`) are written once, as
scalar code that is valid Python and valid numba.  Compiled, a firefly run takes a fraction of a
second; as plain Python (`plain`) the same code gives the same numbers, some hundred times
slower: `host.tuning.closedloop`'s reference driver run so is the benchmark's baseline.

Integer semantics match: numba's int64 ``>>`` floors and ``&`` is two's complement on
negatives, as Python ints do, and the firmware keeps every value inside +-2**30.
"""

from __future__ import annotations

import types

try:
    import numba
except ImportError:  # pragma: no cover - exercised only where numba is missing
    numba = None

COMPILED = numba is not None


def kernel(fn):
    """``numba.njit(cache=True)`` (compiled once, cached in __pycache__), or ``fn`` itself."""
    return numba.njit(cache=True)(fn) if COMPILED else fn


def plain(fn):
    """The plain Python function behind a `kernel`, calling the plain versions of the kernels
    it calls (the same code without numba, for the benchmark's baseline and the tests)."""
    py = getattr(fn, "py_func", fn)
    if not COMPILED:
        return py
    env = dict(py.__globals__)  # a copy: the module keeps its compiled kernels
    for name, value in list(env.items()):
        if isinstance(value, numba.core.dispatcher.Dispatcher):
            env[name] = _rebind(value.py_func, env)
    return _rebind(py, env)


def _rebind(py, env: dict):
    return types.FunctionType(py.__code__, env, py.__name__, py.__defaults__, py.__closure__)
