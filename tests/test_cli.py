"""The pack command: results, files and every bad input.

Each bad input must give exit status 2, a message naming the problem, and no
output file (an existing file is left as it was).
"""

import os
import subprocess
import sys

import numpy as np
import pytest

from granmpi.cli import main
from granmpi.io.importers import write_extxyz, write_lammps_data
from granmpi.io import read_packing

from conftest import gather_rows

ENV = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
           OMP_NUM_THREADS="1")


def _fails(comm, capsys, argv, words, out):
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2
    comm.Barrier()
    assert not os.path.exists(out)
    assert not [f for f in os.listdir(os.path.dirname(out)) if ".tmp-" in f]
    if comm.rank == 0:
        for word in words:
            assert word in err, err


@pytest.mark.parametrize("args,words", [
    (["-n", "100", "--phi", "0"], ["--phi"]),
    (["-n", "100", "--phi", "1"], ["--phi"]),
    (["-n", "100", "--phi=-0.3"], ["--phi"]),
    (["-n", "100", "--phi", "nan"], ["--phi"]),
    (["-n", "10"], ["too small for the box"]),
    (["-n", "1"], ["-n"]),
    (["-n", "100", "--ftol=-1e-13"], ["--ftol"]),
    (["-n", "100", "--ftol", "inf"], ["--ftol"]),
    (["-n", "100", "--diameter", "nan"], ["--diameter"]),
    (["-n", "100", "--mass", "0"], ["--mass"]),
    (["-n", "100", "--spring-constant=-1"], ["--spring-constant"]),
    (["-n", "100", "--min-contacts=-2"], ["--min-contacts"]),
    (["-n", "100", "--seed=-1"], ["--seed"]),
    (["-n", "100", "--max-iter", "0"], ["--max-iter"]),
    (["--phi", "0.7"], ["-n N"]),
    (["-n", "100", "--relax"], ["--relax"]),
])
def test_bad_parameters(comm, capsys, shared_tmp, args, words):
    out = os.path.join(shared_tmp, "p.h5")
    _fails(comm, capsys, ["pack", *args, "-o", out], words, out)


def test_below_jamming_is_refused(comm, capsys, shared_tmp):
    out = os.path.join(shared_tmp, "p.h5")
    _fails(comm, capsys, ["pack", "-n", "300", "--phi", "0.5", "-o", out], ["below jamming"], out)


def test_existing_file_is_not_overwritten_without_force(comm, capsys, shared_tmp):
    out = os.path.join(shared_tmp, "p.h5")
    if comm.rank == 0:
        with open(out, "w") as f:
            f.write("precious")
    comm.Barrier()
    assert main(["pack", "-n", "200", "-o", out]) == 2
    assert "--force" in capsys.readouterr().err or comm.rank > 0
    with open(out) as f:
        assert f.read() == "precious"
    comm.Barrier()
    assert main(["pack", "-n", "200", "-o", out, "--force"]) == 0
    p = read_packing(comm, out)
    assert p.n == p.attrs["n_initial"] - p.attrs["n_rattlers"]


def test_pack_writes_the_schema(comm, shared_tmp):
    import h5py

    out = os.path.join(shared_tmp, "p.h5")
    assert main(["pack", "-n", "300", "--seed", "4", "-o", out]) == 0
    comm.Barrier()
    with h5py.File(out, "r") as f:
        assert f.attrs["schema"] == "granmpi" and f.attrs["schema_version"] == 1
        assert f.attrs["n_ranks"] == comm.size
        assert "pack -n 300" in f.attrs["command"]
        for key in ("granmpi_version", "git_hash", "petsc4py_version", "slepc4py_version",
                    "mpi_library"):
            assert f.attrs[key]
        g = f["packing"]
        assert g["positions"].dtype == np.float64 and g["positions"].shape[1] == 3
        c = g["contacts"][...]
        assert c.dtype == np.int64 and np.all(c[:, 0] < c[:, 1])
        assert np.all(np.diff(c[:, 0]) >= 0)
        for key in ("phi", "diameter", "spring_constant", "mass", "seed", "n_initial",
                    "n_rattlers", "max_force", "energy_per_particle", "pressure", "z", "q6"):
            assert key in g.attrs, key
        assert g.attrs["seed"] == 4 and g.attrs["phi"] == 0.74
        assert g.attrs["z"] == pytest.approx(2 * len(c) / g["positions"].shape[0])


def _exported(comm, shared_tmp, name):
    out = os.path.join(shared_tmp, "made.h5")
    if not os.path.exists(out):
        assert main(["pack", "-n", "300", "--seed", "8", "-o", out]) == 0
    comm.Barrier()
    return read_packing(comm, out), os.path.join(shared_tmp, name)


@pytest.mark.parametrize("name", ["conf.extxyz", "conf.data"])
def test_import_round_trip(comm, shared_tmp, name):
    made, src = _exported(comm, shared_tmp, name)
    x = gather_rows(comm, made.positions)
    if comm.rank == 0:
        (write_extxyz if name.endswith("xyz") else write_lammps_data)(src, x, made.box)
    comm.Barrier()
    out = os.path.join(shared_tmp, "imported.h5")
    assert main(["pack", "--from", src, "-o", out, "--force"]) == 0
    again = read_packing(comm, out)
    assert again.n == made.n and again.attrs["n_rattlers"] == 0
    assert np.abs(gather_rows(comm, again.positions) - x).max() < 1e-12
    assert np.array_equal(gather_rows(comm, again.contacts), gather_rows(comm, made.contacts))


def test_import_npy_with_relax(comm, shared_tmp):
    made, src = _exported(comm, shared_tmp, "conf.npy")
    x = gather_rows(comm, made.positions)
    rng = np.random.default_rng(0)
    if comm.rank == 0:
        np.save(src, x + rng.uniform(-0.02, 0.02, x.shape) + made.box)  # shaken, out of box
    comm.Barrier()
    out = os.path.join(shared_tmp, "relaxed.h5")
    box = [str(v) for v in made.box]
    code = main(["pack", "--from", src, "--box", *box, "-o", out, "--relax"])
    assert code == 2  # shifted outside the box: refused
    if comm.rank == 0:
        np.save(src, (x + rng.uniform(-0.02, 0.02, x.shape)) % made.box)
    comm.Barrier()
    assert main(["pack", "--from", src, "--box", *box, "-o", out, "--relax"]) == 0
    p = read_packing(comm, out)
    assert p.attrs["max_force"] < 1e-13 and p.attrs["relaxed"]
    assert p.attrs["minimization_iterations"] > 0


def test_bad_imports(comm, capsys, shared_tmp):
    out = os.path.join(shared_tmp, "p.h5")
    bad_xyz = os.path.join(shared_tmp, "bad.xyz")
    outside = os.path.join(shared_tmp, "outside.npy")
    overlap = os.path.join(shared_tmp, "overlap.npy")
    if comm.rank == 0:
        with open(bad_xyz, "w") as f:
            f.write('3\nLattice="5 0 0 0 5 0 0 0 5"\nA 1 1 1\nA 2 two 2\nA 3 3 3\n')
        x = np.random.default_rng(1).random((100, 3)) * 8.0
        np.save(outside, np.vstack([x, [[9.0, 1.0, 1.0]]]))
        np.save(overlap, np.vstack([x, x[:1] + 0.1]))
    comm.Barrier()
    _fails(comm, capsys, ["pack", "--from", bad_xyz, "-o", out], ["bad.xyz", "line"], out)
    _fails(comm, capsys, ["pack", "--from", outside, "--box", "8", "-o", out], ["outside"], out)
    _fails(comm, capsys, ["pack", "--from", overlap, "--box", "8", "-o", out], ["overlap"], out)
    _fails(comm, capsys, ["pack", "--from", overlap, "-o", out], ["--box"], out)
    _fails(comm, capsys, ["pack", "--from", os.path.join(shared_tmp, "none.xyz"), "-o", out],
           ["none.xyz"], out)
    _fails(comm, capsys, ["pack", "-n", "100", "--from", bad_xyz, "-o", out], ["-n"], out)


@pytest.mark.serial_only
def test_console_script_help_and_version(tmp_path):
    for argv in (["--version"], ["--help"], ["pack", "--help"]):
        r = subprocess.run([sys.executable, "-m", "granmpi", *argv], capture_output=True,
                           text=True, env=ENV)
        assert r.returncode == 0 and ("granmpi" in r.stdout)
    r = subprocess.run([sys.executable, "-m", "granmpi", "pack", "-n", "100", "--phi", "2",
                        "-o", str(tmp_path / "x.h5")], capture_output=True, text=True, env=ENV)
    assert r.returncode == 2 and "--phi" in r.stderr and not (tmp_path / "x.h5").exists()


@pytest.mark.serial_only
def test_more_ranks_than_domains(tmp_path):
    out = tmp_path / "x.h5"
    r = subprocess.run(["mpirun", "--oversubscribe", "-n", "9", sys.executable, "-m", "granmpi",
                        "pack", "-n", "25", "-o", str(out)], capture_output=True, text=True,
                       env=ENV, timeout=120)
    assert r.returncode != 0 and "more than this domain can be split into" in r.stderr
    assert not out.exists()
