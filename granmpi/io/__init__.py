"""granmpi's files: the HDF5 result files, their storage, and the files it reads and writes.

Modules by concept:

- ``schema``: the names and versions of result files, checkpoints and snapshot
  files, their checks, :func:`~granmpi.io.schema.open_result` and the one walker
  of result groups (h5py and numpy only, no MPI);
- ``generations``: generation files, consolidation, writers' temporaries (h5py
  only, no MPI);
- ``hdf5``: provenance, atomic collective writes, packings, modes, result groups
  and checkpoints (MPI);
- ``importers``: configurations read from extended XYZ, LAMMPS data and ``.npy``;
- ``export``: viewer files (XDMF, extended XYZ, LAMMPS dump).

``from granmpi.io import write_packing`` works for every name in a module's
``__all__``: a module is imported when one of its names is first asked for,
so that ``granmpi.io.schema`` and the analysis scripts never import MPI.
"""

import importlib

# the MPI-free modules first, so that asking for one of their names never imports MPI
MODULES = ("schema", "generations", "importers", "export", "hdf5")


def __getattr__(name):
    if name.startswith("__"):
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    if name in MODULES:  # ``from granmpi.io import schema``
        return importlib.import_module(f"{__name__}.{name}")
    for module in MODULES:
        found = importlib.import_module(f"{__name__}.{module}")
        if name in found.__all__:
            return getattr(found, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
