"""The modes command: what it adds to a file, and what it refuses."""

import json
import os

import h5py
import numpy as np
import pytest

from granmpi.cli import main
from granmpi.io import read_packing


@pytest.fixture
def packing_file(comm, shared_tmp):
    path = os.path.join(shared_tmp, "p.h5")
    assert main(["pack", "-n", "400", "--seed", "6", "-o", path]) == 0
    comm.Barrier()
    return path


def _dense_spectrum(path):
    with h5py.File(path, "r") as f:
        x, box = f["packing/positions"][...], f["packing/box"][...]
        contacts = f["packing/contacts"][...]
    n = len(x)
    H = np.zeros((3 * n, 3 * n))
    for i, j in contacts:
        d = x[i] - x[j]
        d -= box * np.rint(d / box)
        u = d / np.linalg.norm(d)
        b = np.outer(u, u)
        for p, q, s in ((i, i, 1), (j, j, 1), (i, j, -1), (j, i, -1)):
            H[3 * p:3 * p + 3, 3 * q:3 * q + 3] += s * b
    return np.linalg.eigh(H)


@pytest.mark.parametrize("method", ["chebyshev", "sinvert", "sinvert-checked", "sinvert-cg",
                                    "sinvert-block",
                                    "lobpcg-amg", "lobpcg", "dense"])
def test_modes_adds_modes_and_elastic(comm, packing_file, method):
    code = main(["modes", packing_file, "--nev", "8", "--method", method, "--store-vectors"])
    assert code == 0
    values, vectors = _dense_spectrum(packing_file)
    with h5py.File(packing_file, "r") as f:
        g = f["modes"]
        assert g.attrs["method"] == method and g.attrs["n_converged"] == 8
        assert np.allclose(g["eigenvalues"][...], values[3:11], rtol=1e-8)
        assert g["residuals"].shape == (8,) and g["residuals"][...].max() < 1e-8
        V = g["eigenvectors"][...]
        assert V.shape == (8, 3 * f["packing/positions"].shape[0])
        assert np.abs(V @ V.T - np.eye(8)).max() < 1e-8
        settings = json.loads(g.attrs["settings"])
        assert settings["n_requested"] == 8
        if method in ("sinvert-block", "lobpcg-amg"):  # the work is recorded
            assert settings["start"] == "plane waves" and settings["h_products"] >= 8
            assert settings["pc_applications"] > 0 and settings["tol"] == 1e-9
        if method == "chebyshev":  # the filter and its work, nothing factored
            assert settings["st_type"] == "chebyshev" and settings["degree"] >= 1
            assert 0 < settings["cut"] < settings["upper"]
            assert settings["h_products"] >= settings["filter_columns"] * settings["degree"]
            assert settings["factored"] is False and settings["check"]["ran"] is False
        if method == "sinvert-checked":  # the block Krylov-Schur's work and the check's
            assert settings["solves"] > 0 and settings["block_size"] == 8
            check = settings["check"]  # 8 modes: no 8 within 1e-3 of one another
            assert check["missed"] is False and check["ran"] is False
            assert check["solves"] == 0 and check["largest_cluster"] < 8
        e = f["elastic"].attrs
        for key in ("bulk_modulus", "shear_modulus", "c_L", "c_T", "density"):
            assert e[key] > 0
        assert e["c_L"] > e["c_T"]
        assert "packing" in f  # the packing is still there


def test_modes_refusals_leave_the_file_alone(comm, packing_file, capsys):
    with open(packing_file, "rb") as f:
        before = f.read()
    comm.Barrier()
    for argv, word in ((["--nev", "0"], "--nev"), (["--nev", "x"], "--nev"),
                       (["--nev", "all", "--method", "sinvert"], "dense"),
                       (["--tol", "2"], "--tol")):
        assert main(["modes", packing_file, *argv]) == 2
        err = capsys.readouterr().err
        assert comm.rank > 0 or word in err
    assert main(["modes", packing_file, "--nevv", "3"]) == 2  # typo: an argparse error
    assert main(["modes", os.path.join(os.path.dirname(packing_file), "none.h5")]) == 2
    comm.Barrier()
    with open(packing_file, "rb") as f:
        assert f.read() == before
    assert main(["modes", packing_file, "--nev", "4", "--no-elastic"]) == 0
    assert main(["modes", packing_file, "--nev", "4"]) == 2  # /modes exists
    assert main(["modes", packing_file, "--nev", "5", "--force"]) == 0
    with h5py.File(packing_file, "r") as f:
        assert f["modes/eigenvalues"].shape == (5,) and "eigenvectors" not in f["modes"]


def test_non_convergence_keeps_what_converged(comm, packing_file, capsys):
    code = main(["modes", packing_file, "--nev", "30", "--method", "lobpcg", "--max-it", "3"])
    assert code == 2
    assert comm.rank > 0 or "converged" in capsys.readouterr().err
    with h5py.File(packing_file, "r") as f:
        g = f["modes"]
        assert g.attrs["n_requested"] == 30 and g.attrs["n_converged"] < 30
        assert g["eigenvalues"].shape == (g.attrs["n_converged"],)
    assert read_packing(comm, packing_file).n > 0
    # the failed command still folds what it stored: no generation file is left beside it
    folder, name = os.path.split(packing_file)
    assert not [n for n in os.listdir(folder) if n.startswith(name + ".grp-")]


def test_floppy_packing_is_refused(comm, shared_tmp, capsys):
    path = os.path.join(shared_tmp, "floppy.h5")
    assert main(["pack", "-n", "300", "--phi", "0.66", "--seed", "2", "--min-contacts", "0",
                 "-o", path]) == 0
    assert main(["modes", path, "--nev", "5", "--method", "sinvert"]) == 2
    assert comm.rank > 0 or "zero modes" in capsys.readouterr().err
    comm.Barrier()
    with h5py.File(path, "r") as f:
        assert "modes" not in f


def test_petsc_options_on_the_command_line(comm, packing_file):
    from petsc4py import PETSc

    try:
        assert main(["modes", packing_file, "--nev", "4", "--method", "sinvert", "--no-elastic",
                     "-granmpi_st_pc_type", "lu", "-granmpi_eps_tol", "1e-11"]) == 0
    finally:
        opts = PETSc.Options()
        for name in ("granmpi_st_pc_type", "granmpi_eps_tol", "options_left"):
            if opts.hasName(name):
                opts.delValue(name)
    with h5py.File(packing_file, "r") as f:
        settings = json.loads(f["modes"].attrs["settings"])
    assert settings["pc_type"] == "lu" and settings["tol"] == 1e-11
    assert settings["options"]["granmpi_st_pc_type"] == "lu"


def test_misspelt_petsc_option_is_named_at_exit(comm, packing_file):
    """PETSc options nothing used (a typo) are listed when granmpi exits."""
    import subprocess
    import sys

    if comm.Get_size() > 1:
        pytest.skip("runs its own serial granmpi process")
    cmd = [sys.executable, "-m", "granmpi", "modes", packing_file, "--nev", "4", "--method",
           "sinvert", "--no-elastic", "--force"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    typo = subprocess.run(cmd + ["-granmpi_eps_tpyo", "1e-11"], env=env, capture_output=True,
                          text=True)
    assert typo.returncode == 0
    assert "Option left: name:-granmpi_eps_tpyo" in typo.stdout + typo.stderr
    used = subprocess.run(cmd + ["-granmpi_eps_tol", "1e-11"], env=env, capture_output=True,
                          text=True)
    assert used.returncode == 0 and "Option left" not in used.stdout + used.stderr


def test_tol_option_reaches_the_block_solver(comm, packing_file):
    """--tol is the block solver's bound on ||H e - lambda e|| / lambda; the stored true
    residuals (against the dense spectrum's eigenvalues) meet it."""
    assert main(["modes", packing_file, "--nev", "10", "--method", "sinvert-block", "--tol",
                 "1e-6", "--no-elastic"]) == 0
    values, _ = _dense_spectrum(packing_file)
    with h5py.File(packing_file, "r") as f:
        settings = json.loads(f["modes"].attrs["settings"])
        got, res = f["modes/eigenvalues"][...], f["modes/residuals"][...]
    assert settings["tol"] == 1e-6
    assert np.all(res <= 1e-6 * got * (1 + 1e-6))
    assert np.allclose(got, values[3:13], rtol=1e-8)  # eigenvalues: second order in the residual
