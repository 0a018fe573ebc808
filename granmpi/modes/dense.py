"""``dense``: every mode, by LAPACK on the gathered matrix.

``numpy.linalg.eigh`` (LAPACK syevd) of H gathered on every rank: exact and
complete, the only method for ``--nev all`` (Fig. 1 of the paper), and
``auto``'s choice for small systems (3N <= ``DENSE_AUTO``), where it is the
fastest. :func:`granmpi.operators.to_dense` refuses matrices above its limit
(3N <= 30000).
"""

import numpy as np

from ..operators import to_dense
from .result import Modes, floppy_error

__all__ = ["dense_modes"]


def dense_modes(comm, H, nev, threshold):
    """The nev lowest pairs of H above the three translations (its three lowest)."""
    dense = to_dense(H)
    values, vectors = np.linalg.eigh(dense)
    n_zero = int(np.sum(values < threshold))
    if n_zero > 3:
        raise floppy_error(n_zero - 3, threshold)
    lo, hi = H.getOwnershipRange()
    return Modes(values[3:3 + nev].copy(), None, np.ascontiguousarray(vectors[lo:hi, 3:3 + nev].T),
                 "dense", dict(solver="LAPACK syevd (numpy.linalg.eigh)"))
