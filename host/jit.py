"""The loop kernels of the tuner and the identifier: numba-compiled where that pays, plain
Python where it does not, to the same bits.

A kernel (`kernel`) is scalar code valid in Python and in numba.  Calling it runs numba's
``njit(cache=True)`` version, importing numba and compiling it (or loading its cache) on the
first call, not at import.  `plain` is the same code as Python, calling the plain versions
of the kernels it calls (the benchmark's baseline, the tests).  `call` picks one for a
batch: plain Python on Python numbers (`call_plain`) while the plain work done in the
process stays within what numba's import and cache load cost (`PLAIN_BUDGET`), compiled
after, so ``host tune --method zn`` and a prediction never load numba and a search does.

Integers match: numba's int64 ``>>`` floors and ``&`` is two's complement on negatives, as
Python ints do, and the firmware keeps every value inside +-2**30.  Floats match on Python
numbers, not on numpy's scalars (numpy divides complex numbers its own way), so
`call_plain` hands a plain kernel lists; and the kernels raise to integer powers by
multiplying, as numba does (``x ** 2`` is ``x * x``, ``x ** -n`` is ``1 / x**n`` by
squaring; CPython calls ``pow()``).
"""

from __future__ import annotations

import importlib.util
import sys
import types
from typing import Any

import numpy as np

COMPILED = importlib.util.find_spec("numba") is not None
PLAIN_BUDGET = 120_000  # inner steps (candidates x periods or grid points) of plain Python
_plain_work = 0


class Kernel:
    """A function that numba compiles on its first call (``njit(cache=True)``, cached in
    __pycache__), or that runs as itself where numba is not installed.

    ``py_func`` is the Python function; other attributes (``stats``, ``signatures``) are the
    compiled dispatcher's.
    """

    def __init__(self, fn):
        self.py_func = fn
        self.__name__ = fn.__name__
        self.__doc__ = fn.__doc__
        self._compiled = None
        self._plain = None

    def __call__(self, *args: Any) -> Any:
        return self.dispatcher()(*args) if COMPILED else self.plain()(*args)

    def dispatcher(self):
        """numba's dispatcher, built on first use from the function with its callees compiled."""
        if self._compiled is None:
            import numba

            self._compiled = numba.njit(cache=True)(self._rebound(Kernel.dispatcher))
        return self._compiled

    def plain(self):
        """The Python function, calling the plain versions of the kernels it calls."""
        if self._plain is None:
            self._plain = self._rebound(Kernel.plain)
        return self._plain

    def _rebound(self, version):
        """``py_func`` on a copy of its module's globals in which each kernel it calls is
        ``version`` of it (the module keeps its kernels)."""
        py = self.py_func
        env = dict(py.__globals__)
        for name in _global_names(py.__code__):
            value = env.get(name)
            if isinstance(value, Kernel) and value is not self:
                env[name] = version(value)
        return types.FunctionType(py.__code__, env, py.__name__, py.__defaults__,
                                  py.__closure__)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.dispatcher(), name)


def _global_names(code: types.CodeType) -> set[str]:
    """The names ``code`` and the code nested in it may look up."""
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _global_names(const)
    return names


def kernel(fn) -> Kernel:
    """``fn`` as a `Kernel`."""
    return Kernel(fn)


def plain(fn):
    """The plain Python function behind a `Kernel` (``fn`` itself when it is not one)."""
    return fn.plain() if isinstance(fn, Kernel) else fn


def compiled(work: int) -> bool:
    """Whether a batch of ``work`` inner steps runs compiled: numba is installed, and it is
    loaded already or the plain work so far with this batch exceeds `PLAIN_BUDGET`."""
    global _plain_work
    if not COMPILED:
        return False
    if "numba" in sys.modules or _plain_work + work > PLAIN_BUDGET:
        return True
    _plain_work += work
    return False


def call(fn: Kernel, work: int, *args: Any) -> None:
    """Run the kernel ``fn`` on ``args`` (numpy arrays, the outputs among them, and numbers)
    compiled, or as `call_plain`, as `compiled` decides for ``work``."""
    if compiled(work):
        fn(*args)
    else:
        call_plain(fn, *args)


def call_plain(fn: Kernel, *args: Any) -> None:
    """Run ``fn`` as plain Python to the compiled code's bits: each 1-D array is passed as a
    list of Python numbers and written back after; arrays of more dimensions are passed as
    they are (the kernels read them as real numbers, which numpy's scalars compute as Python
    does)."""
    lists = [a.tolist() if isinstance(a, np.ndarray) and a.ndim == 1 else a for a in args]
    plain(fn)(*lists)
    for a, v in zip(args, lists, strict=True):
        if v is not a:
            a[:] = v
