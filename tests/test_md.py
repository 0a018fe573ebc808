"""``granmpi md`` against analytic results, dense references, and itself interrupted.

Physics references are written here: the stationary K_l = B / (2 gamma_l) of
a mode of H damped by gamma_l (Stokes gamma = eta_s, normal gamma = eta_n
lambda_l / k) and S_v(q) = 3 B / (m eta_s) in the Stokes model (independent
velocities), with the eigenpairs from dense LAPACK on the gathered Hessian.
The DPD-VV bias at the dt used (omega_max dt < 0.1) is far below the error
bars. Error bars are checked too: chi^2 per mode near 1, so that neither a
wrong mean nor a wrong error bar passes.
"""

import os
import shutil
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from mpi4py import MPI

from granmpi.cli import main
from granmpi.errors import InputError
from granmpi.log import get_logger
from granmpi.dynamics import EXIT_INTERRUPTED, MDConfig, checkpoint_path, run_md

from conftest import copy_shared, stored_packing

COMM = MPI.COMM_WORLD
N, SEED = 64, 3


@pytest.fixture(scope="module")
def folder(module_tmp):
    return module_tmp


@pytest.fixture(scope="module")
def base(folder):
    """A small packing with every mode stored (dense LAPACK): (path, eigenvalues)."""
    return stored_packing(folder, "base.h5", N, SEED)


def _copy(base, folder, name):
    return copy_shared(base[0], folder, name)


def _read(path, group):
    with h5py.File(path, "r") as f:
        g = f[group]
        return {k: g[k][()] for k in g}, dict(g.attrs)


def _chi2(values, errors, expected):
    return float(np.mean(((values - expected) / errors) ** 2))


LOG = get_logger(COMM)


def test_stokes_equipartition_and_flat_sv(base, folder):
    path = _copy(base, folder, "stokes.h5")
    cfg = MDConfig(model="stokes", eta_s=0.5, steps=100_000, sample_every=10, sv_every=100,
                   psi_every=100, q_max=6.0, sv_shells=6)
    out = run_md(COMM, path, cfg, LOG)
    data, attrs = out["data"], out["attrs"]
    expected = cfg.B / (2 * cfg.eta_s)
    k, err = data["kinetic_energy"], data["kinetic_energy_err"]
    assert len(k) == len(base[1])
    assert np.all(np.isfinite(err)) and np.all(err > 0)
    chi2 = _chi2(k, err, expected)
    assert 0.5 < chi2 < 1.8, chi2
    # modes are independent in the Stokes model: the mean over modes is sharp
    mean, mean_err = k.mean(), np.sqrt(np.sum(err**2)) / len(k)
    assert abs(mean - expected) < 4 * mean_err and mean_err < 0.03 * expected
    sv_expected = 3 * cfg.B / cfg.eta_s
    assert len(data["sv"]) >= 6
    assert 0.3 < _chi2(data["sv"], data["sv_err"], sv_expected) < 2.5
    assert abs(attrs["kinetic_energy_per_particle"] - 1.5 * cfg.B / cfg.eta_s) < \
        4 * attrs["kinetic_energy_per_particle_err"]
    on_disk, disk_attrs = _read(path, "results/stokes/md")
    assert np.array_equal(on_disk["kinetic_energy"], k)
    assert disk_attrs["model"] == "stokes" and disk_attrs["equilibrated"]
    assert on_disk["psi"].shape == (len(h5py.File(path, "r")["packing/positions"]),)
    assert not os.path.exists(checkpoint_path(path, "stokes"))


def test_normal_model_kinetic_energy_and_centre_of_mass(base, folder):
    path = _copy(base, folder, "normal.h5")
    eta_n, dt = 1.0, 0.01
    cfg = MDConfig(model="normal", eta_n=eta_n, dt=dt, steps=60_000, sample_every=10,
                   observe=("modes", "energy"))
    out = run_md(COMM, path, cfg, LOG)
    data, attrs = out["data"], out["attrs"]
    lam = base[1]
    expected = cfg.B / (2 * eta_n * lam)  # k = 1
    tau = 1.0 / (eta_n * lam)  # m k / (eta_n lambda), underdamped here (lambda < 4 / eta^2)
    assert np.allclose(data["kinetic_energy_relaxation_time"][lam < 3], tau[lam < 3])
    well = tau < cfg.steps * dt / 50  # modes sampled over at least 50 relaxation times
    assert well.sum() > 0.8 * len(lam)
    chi2 = _chi2(data["kinetic_energy"][well], data["kinetic_energy_err"][well],
                 expected[well])
    assert 0.5 < chi2 < 1.8, chi2
    ratio = data["kinetic_energy"] / expected
    assert abs(np.mean(ratio[well]) - 1) < 0.05
    # equipartition is violated: soft modes carry more energy (the paper's point)
    assert data["kinetic_energy"][:5].mean() > 5 * data["kinetic_energy"][-5:].mean()
    v_scale = np.sqrt(2 * attrs["kinetic_energy_per_particle"])
    assert attrs["center_of_mass_velocity"] < 1e-12 * v_scale
    assert attrs["center_of_mass_displacement"] < 1e-10 * v_scale


def _small(model="stokes", **kw):
    base = dict(model=model, steps=2000, equil=300, sample_every=10, sv_every=50,
                psi_every=50, q_max=3.0, snapshot_every=500)
    base.update(kw)
    return MDConfig(**base)


def _results_equal(a, b):
    (da, aa), (db, ab) = a, b
    assert sorted(da) == sorted(db)
    for key in da:
        assert np.array_equal(da[key], db[key], equal_nan=True), key
    for key in set(aa) | set(ab):
        if key in ("wall_seconds", "command", "snapshots"):
            continue
        va, vb = aa[key], ab[key]
        same = (np.array_equal(va, vb, equal_nan=True) if isinstance(va, (float, np.floating))
                else np.all(va == vb))
        assert same, (key, va, vb)


@pytest.mark.parametrize("model", ["stokes", "normal", "tangential"])
def test_interrupted_and_resumed_equals_uninterrupted(base, folder, model):
    cfg = _small(model)
    whole = _copy(base, folder, f"whole-{model}.h5")
    run_md(COMM, whole, cfg, LOG)
    parts = _copy(base, folder, f"parts-{model}.h5")
    assert run_md(COMM, parts, cfg, LOG, stop_at=170) is None  # during equilibration
    assert os.path.exists(checkpoint_path(parts, model))
    with h5py.File(parts, "r") as f:
        assert "results" not in f
    assert run_md(COMM, parts, cfg, LOG, resume=True, stop_at=1234) is None  # production
    run_md(COMM, parts, cfg, LOG, resume=True)
    _results_equal(_read(whole, f"results/{model}/md"), _read(parts, f"results/{model}/md"))
    snaps = [p.replace(".h5", f".{model}-md.snapshots.h5") for p in (whole, parts)]
    with h5py.File(snaps[0], "r") as a, h5py.File(snaps[1], "r") as b:
        assert a.attrs["n_written"] == b.attrs["n_written"] == 4
        assert np.array_equal(a["velocity"][()], b["velocity"][()])
        assert np.array_equal(a["psi"][()], b["psi"][()])
        assert np.array_equal(a["step"][()], 300 + 500 * np.arange(1, 5))
        assert np.abs(a["velocity"][()]).min(axis=(1, 2)).shape == (4,)


def test_resume_refuses_other_parameters_and_a_missing_checkpoint(base, folder):
    path = _copy(base, folder, "refuse.h5")
    with pytest.raises(InputError, match="no checkpoint"):
        run_md(COMM, path, _small(), LOG, resume=True)
    assert run_md(COMM, path, _small(), LOG, stop_at=400) is None
    with pytest.raises(InputError, match="seed = 0 there, 5 here"):
        run_md(COMM, path, _small(seed=5), LOG, resume=True)
    with pytest.raises(InputError, match="checkpoint of an earlier run exists"):
        run_md(COMM, path, _small(), LOG)


@pytest.mark.invariance
def test_same_results_on_any_rank_count(base, folder):
    cfg = _small("normal", snapshot_every=0, eta_n=0.5)
    path = _copy(base, folder, "ranks.h5")
    run_md(COMM, path, cfg, LOG)
    world = _read(path, "results/normal/md")
    alone = os.path.join(folder, f"alone-{COMM.Get_rank()}.h5")
    shutil.copyfile(base[0], alone)
    run_md(MPI.COMM_SELF, alone, cfg, LOG)
    serial = _read(alone, "results/normal/md")
    for key, value in world[0].items():
        assert np.allclose(value, serial[0][key], rtol=1e-8, atol=1e-14, equal_nan=True), key
    assert np.isclose(world[1]["kinetic_energy_per_particle"],
                      serial[1]["kinetic_energy_per_particle"], rtol=1e-8)


def test_unstable_dt_is_refused_with_the_limit(base, folder, capsys):
    path = _copy(base, folder, "unstable.h5")
    assert main(["md", path, "--model", "stokes", "--dt", "1.0", "--steps", "1000"]) == 2
    err = capsys.readouterr().err
    if COMM.Get_rank() == 0:  # errors are printed once
        assert "above the stability limit" in err and "use dt <=" in err
    with h5py.File(path, "r") as f:
        assert "results" not in f


def test_stable_but_inaccurate_dt_warns(base, folder, capsys):
    path = _copy(base, folder, "coarse.h5")
    assert main(["md", path, "--model", "stokes", "--dt", "0.2", "--steps", "200",
                 "--equil", "10", "--observe", "energy"]) == 0
    err = capsys.readouterr().err
    if COMM.Get_rank() == 0:
        assert "stable (limit" in err and "but inaccurate" in err
    with h5py.File(path, "r") as f:
        assert f["results/stokes/md"].attrs["omega_max_dt"] > 0.5
        assert "but inaccurate" in f["results/stokes/md"].attrs["warnings"]  # kept in the file


@pytest.mark.parametrize("B, opens", [(1e-12, False), (1.0, True)])
def test_contact_opening_warning_fires_where_contacts_open(base, folder, capsys, B, opens):
    path = _copy(base, folder, f"loud-{B}.h5")
    assert main(["md", path, "--model", "stokes", "--B", str(B), "--steps", "500",
                 "--equil", "100", "--observe", "energy"]) == 0
    err = capsys.readouterr().err
    with h5py.File(path, "r") as f:
        a = f["results/stokes/md"].attrs
        fraction, mean, ratio = (a["contacts_opened_fraction"], a["contacts_open_fraction_mean"],
                                 a["max_normal_displacement_over_overlap"])
    # the stretch scales as sqrt(B): 1e-12 is far from opening anything
    assert (fraction > 0.01 and mean > 1e-3 and ratio > 1) if opens else \
        (fraction == 0 and mean == 0 and ratio < 1e-2)
    if COMM.Get_rank() == 0:
        assert ("the linear model is invalid" in err) == opens


def test_no_stored_vectors_stops_before_running(base, folder, capsys):
    path = _copy(base, folder, "novec.h5")
    if COMM.Get_rank() == 0:
        with h5py.File(path, "r+") as f:
            del f["modes/eigenvectors"]
    COMM.Barrier()
    before = os.path.getmtime(path)
    assert main(["md", path, "--steps", "1000"]) == 2
    assert "--store-vectors" in capsys.readouterr().err or COMM.Get_rank() > 0
    assert os.path.getmtime(path) == before


def test_assembled_and_matrix_free_hessian_give_the_same_run(base, folder):
    """--hessian assembled (the PETSc aij H) and the default contact H: equal to rounding."""
    runs = {}
    for hessian in ("contacts", "assembled"):
        path = _copy(base, folder, f"hessian-{hessian}.h5")
        assert main(["md", path, "--model", "normal", "--steps", "600", "--equil", "100",
                     "--sv-every", "200", "--psi-every", "200", "--q-max", "3",
                     "--hessian", hessian]) == 0
        runs[hessian] = _read(path, "results/normal/md")
    data, attrs = runs["contacts"]
    assert attrs["hessian"] == "contacts" and runs["assembled"][1]["hessian"] == "assembled"
    assert set(data) == set(runs["assembled"][0])
    for key, value in data.items():
        other = runs["assembled"][0][key]
        assert np.allclose(value, other, rtol=1e-9, atol=1e-14 * np.abs(other).max(),
                           equal_nan=True), key
    assert np.abs(data["kinetic_energy"]).max() > 0


@pytest.mark.parametrize("args, message", [
    (["--observe", "modes,velocity"], "--observe: unknown 'velocity'"),
    (["--hessian", "dense"], "--hessian"),
    (["--sample-every", "0"], "--sample-every"),
    (["--sv-every", "2000"], "--sv-every must lie in [1, --steps = 1000]"),
    (["--dt", "-1"], "--dt must be positive"),
    (["--model", "stokes", "--eta-s", "0"], "positive damping"),
])
def test_bad_md_input(base, folder, capsys, args, message):
    path = _copy(base, folder, "bad.h5")
    assert main(["md", path, "--steps", "1000", *args]) == 2
    assert message in capsys.readouterr().err or COMM.Get_rank() > 0


# -- real signals, in a separate process


def _spawn(path, *extra):
    cmd = [sys.executable, "-m", "granmpi", "md", path, "--model", "stokes", "--steps",
           "40000", "--equil", "1000", "--sample-every", "20", "--sv-every", "100",
           "--q-max", "3", *extra]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
                            text=True)


def _wait_for(path, timeout=60):
    start = time.time()
    while not os.path.exists(path):
        assert time.time() - start < timeout, f"{path} never appeared"
        time.sleep(0.05)


@pytest.mark.serial_only
@pytest.mark.parametrize("how", ["SIGTERM", "SIGKILL"])
def test_killed_process_resumes_to_the_uninterrupted_result(base, folder, how):
    whole = _copy(base, folder, f"sig-whole-{how}.h5")
    proc = _spawn(whole)
    assert proc.wait(timeout=600) == 0, proc.stderr.read()
    parts = _copy(base, folder, f"sig-parts-{how}.h5")
    proc = _spawn(parts, "--checkpoint-every", "0.3")
    _wait_for(checkpoint_path(parts, "stokes"))
    time.sleep(0.5)
    proc.send_signal(getattr(signal, how))
    code = proc.wait(timeout=120)
    if how == "SIGTERM":
        assert code == EXIT_INTERRUPTED, proc.stderr.read()
        assert "continue with --resume" in proc.stderr.read()
    else:
        assert code == -signal.SIGKILL
    with h5py.File(parts, "r") as f:
        assert "results" not in f
    proc = _spawn(parts, "--resume")
    assert proc.wait(timeout=600) == 0, proc.stderr.read()
    _results_equal(_read(whole, "results/stokes/md"), _read(parts, "results/stokes/md"))
