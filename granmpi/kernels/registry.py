"""The one convention for a compiled loop and its numpy twin.

A kernel is a loop written for numba (:func:`kernel` compiles it, cached and
without the GIL) and a numpy function of the same arguments, its *twin*,
that computes the same result: with ``bitwise=True`` (the rule) the same
floating-point operations in the same order, so the results agree bit for
bit; ``bitwise=False`` marks a kernel whose twin agrees only to a stated
tolerance (the kernel's docstring says why). :data:`KERNELS` maps each
kernel's name to its :class:`Kernel`, and ``tests/test_kernels.py`` runs
every one against its twin.

One switch picks the implementation: ``GRANMPI_JIT=0`` in the environment
(or numba not importable) runs every twin, and numba is then not imported;
:func:`numba_enabled` says which is in use. Inside :func:`numpy_twins` (for
tests that compare whole computations) every kernel runs its twin too.
Helpers called only from compiled loops take :func:`compiled` instead: they
have no twin of their own.
"""

import contextlib
import os

try:
    if os.environ.get("GRANMPI_JIT", "1") == "0":
        raise ImportError("disabled by GRANMPI_JIT=0")
    import numba
except ImportError:
    numba = None

__all__ = ["Kernel", "KERNELS", "kernel", "compiled", "numba_enabled", "numpy_twins"]

_STATE = {"numba": numba is not None}

#: name -> :class:`Kernel`, every kernel of the package
KERNELS = {}


def numba_enabled():
    """True when the compiled loops run, False when the numpy twins do."""
    return _STATE["numba"]


@contextlib.contextmanager
def numpy_twins():
    """Run every kernel's numpy twin inside the ``with`` block."""
    before = _STATE["numba"]
    _STATE["numba"] = False
    try:
        yield
    finally:
        _STATE["numba"] = before


def compiled(fn=None, **options):
    """``fn`` compiled with numba (cached, no GIL, and ``options``), or ``fn`` itself
    without numba: for helpers that compiled loops call. As ``@compiled`` or
    ``@compiled(error_model="numpy")``."""
    if fn is None:
        return lambda f: compiled(f, **options)
    if numba is None:
        return fn
    return numba.njit(cache=True, nogil=True, **options)(fn)


class Kernel:
    """A compiled loop and its numpy twin; calling it runs the one in use.

    ``loop``: the Python source of the loop; ``compiled``: it compiled, or None
    without numba (a compiled loop that calls this kernel calls ``compiled``);
    ``twin``: the numpy function; ``bitwise``: whether the two agree bit for bit.
    """

    def __init__(self, loop, twin, bitwise, options):
        self.name = loop.__name__.lstrip("_")
        self.loop, self.twin, self.bitwise = loop, twin, bool(bitwise)
        self.compiled = compiled(loop, **options) if numba is not None else None
        self.__doc__ = loop.__doc__

    def __call__(self, *args):
        if _STATE["numba"]:
            return self.compiled(*args)
        return self.twin(*args)

    def __repr__(self):
        return f"<kernel {self.name}{'' if self.bitwise else ' (not bitwise)'}>"


def kernel(twin, bitwise=True, **options):
    """Register the decorated loop with its numpy ``twin`` (same arguments, same
    result) as a :class:`Kernel`; ``options`` go to numba."""
    def register(loop):
        if loop.__name__.lstrip("_") in KERNELS:
            raise ValueError(f"kernel {loop.__name__} is registered twice")
        k = Kernel(loop, twin, bitwise, options)
        KERNELS[k.name] = k
        return k
    return register
