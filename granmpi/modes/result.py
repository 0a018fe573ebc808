"""What the eigensolvers return and what they refuse.

:class:`Modes` holds the eigenpairs (this rank's rows of the eigenvectors) and
``settings``, the record of how they were computed that ``granmpi modes``
stores as the attributes of ``/modes``. A Hessian with zero modes beyond the
three translations (rattlers left in, a floppy cluster) has no soft modes to
return: it is refused with :class:`FloppyError`, and for the stressed K,
which is positive semi-definite only at a true minimum, with the error of
:func:`not_at_minimum`.
"""

from dataclasses import dataclass, field

import numpy as np
from petsc4py import PETSc

from ..errors import GranmpiError
from .constants import PREFIX

__all__ = ["Modes", "FloppyError", "not_at_minimum", "floppy_error", "refuse_zero_modes",
           "zero_threshold", "prefixed_options"]


class FloppyError(GranmpiError):
    """The Hessian has zero modes beyond the three translations."""


@dataclass
class Modes:
    """Eigenpairs of H: this rank's rows of the eigenvectors, (K, 3 n_own)."""

    eigenvalues: np.ndarray
    residuals: np.ndarray
    vectors: np.ndarray
    method: str
    settings: dict = field(default_factory=dict)


def not_at_minimum(what, max_force):
    """The error for a stressed K that is not positive semi-definite, naming the largest force."""
    force = float("nan") if max_force is None else max_force
    return FloppyError(
        f"{what}: K is positive semi-definite only at a true minimum, and this packing's "
        f"largest force is {force:.3e} k sigma; minimise it again (granmpi pack --from ... "
        "--relax) or use the unstressed H")


def floppy_error(count, threshold):
    """The error for ``count`` zero modes beyond the translations."""
    return FloppyError(
        f"the Hessian has {count} zero modes (eigenvalues below {threshold:.2e}) beyond the "
        "three translations: rattlers left in, or a floppy cluster; remove rattlers "
        "(granmpi pack --min-contacts 4) or use another packing")


def refuse_zero_modes(values, threshold):
    """Raise :class:`FloppyError` if any of ``values`` (the translations deflated) is a
    zero mode, below ``threshold``."""
    n_zero = int(np.sum(values < threshold))
    if n_zero:
        raise floppy_error(n_zero, threshold)


def zero_threshold(H, zero_tol):
    """Eigenvalues below this count as zero modes: zero_tol times the largest diagonal."""
    diag = H.getDiagonal()
    scale = diag.max()[1]
    diag.destroy()
    return zero_tol * scale


def prefixed_options():
    """The PETSc options under granmpi's prefix, for ``settings["options"]``."""
    opts = PETSc.Options().getAll()
    return {k: v for k, v in opts.items() if k.startswith(PREFIX)}
