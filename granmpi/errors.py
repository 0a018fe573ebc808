"""Exceptions that granmpi raises for problems a user can fix."""

__all__ = ["GranmpiError", "InputError", "ConvergenceError"]


class GranmpiError(Exception):
    """Base class of every error granmpi reports to the user."""


class InputError(GranmpiError, ValueError):
    """Bad input: a parameter, a file or a combination that cannot be used.

    The message names the offending parameter or file and what is wrong.
    """


class ConvergenceError(GranmpiError, RuntimeError):
    """A solver or minimiser did not reach its stated tolerance."""
