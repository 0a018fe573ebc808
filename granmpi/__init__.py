"""granmpi: noisy vibrations of jammed granular packings, distributed with PETSc and MPI.

Reproduces and extends Koyama, Oyama, Mizuno and Ikeda, "Enhanced collective
vibrations in granular materials". Everything distributed takes its MPI
communicator as the first argument.
"""

import os as _os

# Debian ships h5py built twice; this selects the MPI build (it works on one
# process too), so collective HDF5 I/O is always available.
_os.environ.setdefault("H5PY_ALWAYS_USE_MPI", "1")

__version__ = "0.1.0"

__all__ = ["__version__"]
