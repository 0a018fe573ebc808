"""granmpi export: XDMF read back with meshio, extended XYZ and LAMMPS dump with ASE.

Every value read back by those readers is compared with the HDF5 datasets
read here with h5py (and the contact counts recounted from /packing/contacts).
The export runs on rank 0; under mpirun every rank calls it (collective).
"""

import os

import h5py
import numpy as np
import pytest

from granmpi.errors import InputError
from granmpi.io.export import export_file

from conftest import COMM, copy_shared, stored_packing

meshio = pytest.importorskip("meshio", reason="scripts/setup.sh installs meshio")
ase_io = pytest.importorskip("ase.io", reason="scripts/setup.sh installs ase")

MODES = [0, 7]


@pytest.fixture(scope="module")
def result(module_tmp):
    """A packing with every mode stored and an exact run with its snapshot."""
    from granmpi.exact import ExactConfig, run_exact
    from granmpi.log import get_logger

    path, _ = stored_packing(module_tmp, "e.h5", 150, seed=2)
    run_exact(COMM, path, ExactConfig(model="normal", samples=3, snapshot=True,
                                      observe=("energy", "psi")), get_logger(COMM))
    return path


def _reference(path):
    with h5py.File(path, "r") as f:
        n = f["packing/positions"].shape[0]
        g = f["results/normal/exact"]
        return dict(
            positions=f["packing/positions"][()], box=f["packing/box"][()],
            contacts=np.bincount(f["packing/contacts"][()].ravel(), minlength=n),
            normal_exact_psi_average=g["psi"][()],
            normal_exact_psi_instantaneous=g["psi_snapshot"][()],
            normal_exact_velocity=g["velocity_snapshot"][()],
            **{f"mode_{m}": f["modes/eigenvectors"][m].reshape(n, 3) for m in MODES})


def _fields(ref):
    return {k: v for k, v in ref.items() if k not in ("positions", "box")}


def test_xdmf_in_place_read_back_with_meshio(result, shared_tmp):
    path = copy_shared(result, shared_tmp, "x.h5")
    out = export_file(COMM, path, "xdmf", modes=MODES)
    assert out == os.path.join(shared_tmp, "x.xdmf")
    if COMM.rank == 0:
        ref = _reference(path)
        mesh = meshio.read(out)
        assert np.array_equal(mesh.points, ref["positions"])
        assert mesh.cells[0].type == "vertex" and len(mesh.cells[0].data) == len(ref["positions"])
        fields = _fields(ref)
        assert sorted(mesh.point_data) == sorted(fields)
        for name, values in fields.items():
            assert np.array_equal(np.asarray(mesh.point_data[name]).reshape(values.shape),
                                  values), name
        text = open(out).read()
        # the stored datasets are read from the HDF5 file in place, not copied
        assert "x.h5:/packing/positions" in text
        assert "x.h5:/results/normal/exact/velocity_snapshot" in text
        assert "x.h5:/results/normal/exact/psi" in text
    COMM.Barrier()


def test_extxyz_read_back_with_ase(result, shared_tmp):
    path = copy_shared(result, shared_tmp, "z.h5")
    out = export_file(COMM, path, "extxyz", modes=MODES, results=["normal/exact"])
    if COMM.rank == 0:
        ref = _reference(path)
        atoms = ase_io.read(out, format="extxyz", parallel=False)  # rank 0 alone
        assert np.array_equal(atoms.positions, ref["positions"])
        assert np.array_equal(atoms.cell.lengths(), ref["box"]) and atoms.pbc.all()
        for name, values in _fields(ref).items():
            assert np.array_equal(atoms.arrays[name].reshape(values.shape), values), name
        assert atoms.arrays["contacts"].dtype.kind == "i"
    COMM.Barrier()


def test_lammps_dump_read_back_with_ase(result, shared_tmp):
    path = copy_shared(result, shared_tmp, "d.h5")
    out = export_file(COMM, path, "lammps-dump", modes=[7], out=os.path.join(shared_tmp, "d.txt"))
    if COMM.rank == 0:
        ref = _reference(path)
        atoms = ase_io.read(out, format="lammps-dump-text", parallel=False)
        assert np.allclose(atoms.positions, ref["positions"], rtol=0, atol=1e-12)
        assert np.allclose(atoms.cell.lengths(), ref["box"], rtol=0, atol=1e-12)
        with open(out) as f:
            lines = f.read().splitlines()
        header = lines[8].split()[2:]
        table = np.loadtxt(lines[9:])
        col = {name: table[:, i] for i, name in enumerate(header)}
        assert np.array_equal(col["id"], np.arange(1, len(ref["positions"]) + 1))
        assert np.array_equal(col["contacts"], ref["contacts"])
        assert np.array_equal(col["normal_exact_psi_average"], ref["normal_exact_psi_average"])
        got = np.column_stack([col[f"mode_7_{c}"] for c in "xyz"])
        assert np.array_equal(got, ref["mode_7"])
        assert np.array_equal(np.column_stack([col[f"normal_exact_velocity_{c}"] for c in "xyz"]),
                              ref["normal_exact_velocity"])
    COMM.Barrier()


def test_missing_fields_and_modes_are_refused_with_no_output(result, shared_tmp):
    from granmpi.cli import main

    path = copy_shared(result, shared_tmp, "m.h5")
    out = os.path.join(shared_tmp, "m.xdmf")
    with pytest.raises(InputError, match=r"--mode 5000: .*m\.h5 stores modes 0 to \d+"):
        export_file(COMM, path, "xdmf", modes=[0, 5000])
    with pytest.raises(InputError, match=r"no /results/stokes/md \(it has: normal/exact\)"):
        export_file(COMM, path, "extxyz", results=["stokes/md"])
    if COMM.rank == 0:
        with h5py.File(os.path.join(shared_tmp, "novec.h5"), "w") as f, \
                h5py.File(path, "r") as src:
            for k, v in src.attrs.items():
                f.attrs[k] = v
            src.copy("packing", f, expand_external=True)
    COMM.Barrier()
    with pytest.raises(InputError, match="has no stored eigenvectors"):
        export_file(COMM, os.path.join(shared_tmp, "novec.h5"), "xdmf", modes=[0])
    assert not [n for n in os.listdir(shared_tmp) if n.endswith((".xdmf", ".extxyz", ".dump"))
                or ".tmp-" in n]
    COMM.Barrier()  # every rank has looked before rank 0 writes again
    # the command line: exit status 2, then 0, then a refusal to overwrite
    assert main(["export", path, "--mode", "5000"]) == 2
    assert not os.path.exists(out)
    COMM.Barrier()
    assert main(["export", path, "--mode", "3"]) == 0 and os.path.exists(out)
    assert main(["export", path]) == 2
    assert main(["export", path, "--force", "--format", "extxyz"]) == 0
