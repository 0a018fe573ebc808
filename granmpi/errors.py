"""Exceptions that granmpi raises for problems a user can fix."""

import math
import numbers

__all__ = ["GranmpiError", "InputError", "ConvergenceError", "check_number", "check_integer"]


class GranmpiError(Exception):
    """Base class of every error granmpi reports to the user."""


class InputError(GranmpiError, ValueError):
    """Bad input: a parameter, a file or a combination that cannot be used.

    The message names the offending parameter or file and what is wrong.
    """


class ConvergenceError(GranmpiError, RuntimeError):
    """A solver or minimiser did not reach its stated tolerance."""


def check_number(name, value, positive=True, allow_inf=False):
    """``value`` as a float if it is a finite real (> 0, or >= 0 with ``positive`` False;
    +inf too with ``allow_inf``), else an :class:`InputError` naming ``name``."""
    ok = (isinstance(value, numbers.Real) and not isinstance(value, bool)
          and (math.isfinite(value) or (allow_inf and value == math.inf))
          and (value > 0 if positive else value >= 0))
    if not ok:
        kind = "positive" if positive else "non-negative"
        raise InputError(f"{name} must be a {kind} finite number, got {value!r}")
    return float(value)


def check_integer(name, value, lo, hi=None):
    """``value`` as an int if it is an integer in [lo, hi) (hi None: no upper bound), else
    an :class:`InputError` naming ``name``."""
    if (not isinstance(value, numbers.Integral) or isinstance(value, bool) or value < lo
            or (hi is not None and value >= hi)):
        bounds = f">= {lo}" if hi is None else f"in [{lo}, {hi})"
        raise InputError(f"{name} must be an integer {bounds}, got {value!r}")
    return int(value)
