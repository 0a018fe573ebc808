"""Hard cases: what granmpi does at the edges (docs/reliability.md has the table).

Each test states the correct behaviour and checks it against an independent
reference: the stability map of one DPD-VV mode written here, the linearity
of the equations in sqrt(B), and the zero modes of a dense Hessian.
"""

import os

import h5py
import numpy as np
import pytest
from mpi4py import MPI

from granmpi.dynamics import Integrator, stability_limit
from granmpi.errors import InputError
from granmpi.exact import ExactConfig, run_exact
from granmpi.io import write_packing
from granmpi.log import get_logger
from granmpi.dynamics import MDConfig, run_md
from granmpi.modes import FloppyError, lowest_modes
from granmpi.operators import (assemble_hessian, damping_operator, destroying, floppiness,
                               to_dense)
from granmpi.packing import make_packing

from conftest import copy_shared, stored_packing

COMM = MPI.COMM_WORLD
LOG = get_logger(COMM)


@pytest.fixture(scope="module")
def folder(module_tmp):
    return module_tmp


@pytest.fixture(scope="module")
def packing():
    return make_packing(COMM, 60, 0.74, seed=2)


@pytest.fixture(scope="module")
def stored(folder):
    return stored_packing(folder, "base.h5", 60, 2)[0]


def _copy(src, folder, name):
    return copy_shared(src, folder, name)


def _spectral_radius(lam, gamma, dt, m=1.0):
    """Largest |eigenvalue| of one DPD-VV step of one mode, built from the five steps."""
    h = dt / (2 * m)
    cols = []
    for u, v in ((1.0, 0.0), (0.0, 1.0)):
        v = v + h * (-lam * u - gamma * v)
        u = u + dt * v
        v = v + h * (-lam * u - gamma * v)  # F^D with the half-step v (step 3)
        cols.append((u, v))
    # step 5 recomputes F^D with the new v: the map on (u, v) is linear; its F^D input
    # at the next step is -gamma v, already what the half-kick above uses
    return np.abs(np.linalg.eigvals(np.array(cols).T)).max()


@pytest.mark.parametrize("eta_n", [5.0, 20.0])
def test_strong_damping_limit_accounts_for_damping(packing, eta_n):
    """High modes overdamped: 0.9 of the computed limit is stable, 1.1 refused."""
    with destroying(assemble_hessian(packing)) as H:
        lam = np.linalg.eigvalsh(to_dense(H))[3:]  # the translations: no dynamics to test
        with damping_operator("normal", H, packing, eta_n=eta_n) as damping:
            limit = stability_limit(H, damping, 1.0)
            undamped = 2.0 / np.sqrt(lam.max())
            assert limit < undamped  # the damping lowers the limit here
            radius = max(_spectral_radius(eig, eta_n * eig, 0.9 * limit) for eig in lam)
            assert radius <= 1.0 + 1e-12
            assert max(_spectral_radius(eig, eta_n * eig, 1.1 * limit) for eig in lam) > 1.0
            with Integrator(H, damping, 1.0, 0.9 * limit, 1e-4, 1, packing.offset,
                            len(packing.positions), limit=limit) as integ:
                integ.run(2000)
                v = integ.v.getArray()
                assert np.all(np.isfinite(v))
                assert COMM.allreduce(float(np.abs(v).max()), op=MPI.MAX) < 1.0
            with pytest.raises(InputError, match="above the stability limit"):
                Integrator(H, damping, 1.0, 1.1 * limit, 1e-4, 1, packing.offset,
                           len(packing.positions), limit=limit)


@pytest.mark.parametrize("method", ["exact", "md"])
def test_observables_scale_linearly_with_B(stored, folder, method):
    """u and v are linear in sqrt(B) from a zero start with the same noise: K_l, S_v, the
    energies scale as B (to rounding) over ten decades, Psi does not change, and the
    contact-opening check fires only where contacts would open."""
    results = {}
    for B in (1e-12, 1e-7, 1e-2):
        path = _copy(stored, folder, f"{method}-{B}.h5")
        if method == "exact":
            out = run_exact(COMM, path, ExactConfig(model="normal", B=B, samples=20,
                                                    q_max=4.0, expected_sv="shells"), LOG)
        else:
            out = run_md(COMM, path, MDConfig(model="normal", B=B, steps=1000, equil=100,
                                              sv_every=100, psi_every=100, q_max=4.0), LOG)
        with h5py.File(path, "r") as f:
            out["psi"] = f[f"results/normal/{method}/psi"][()]
        results[B] = out
    base = results[1e-12]["data"]
    for B, out in results.items():
        d, a = out["data"], out["attrs"]
        for key in ("kinetic_energy", "sv"):
            assert np.allclose(d[key] / B, base[key] / 1e-12, rtol=1e-9), (key, B)
        assert np.isclose(a["kinetic_energy_per_particle"] / B,
                          results[1e-12]["attrs"]["kinetic_energy_per_particle"] / 1e-12,
                          rtol=1e-9)
        assert np.allclose(out["psi"], results[1e-12]["psi"], atol=1e-9)
        ratio = a["max_normal_displacement_over_overlap"]
        assert np.isclose(ratio / np.sqrt(B), results[1e-12]["attrs"][
            "max_normal_displacement_over_overlap"] / 1e-6, rtol=1e-6)
        assert (a["contacts_opened_fraction"] > 0) == (ratio > 1.0)
    assert results[1e-12]["attrs"]["contacts_opened_fraction"] == 0.0
    assert results[1e-2]["attrs"]["contacts_opened_fraction"] > 0.05


def test_rattler_left_in_is_found_and_refused(folder):
    """min_contacts = 0 keeps rattlers: modes, md and the sampler say so instead of running."""
    loose = make_packing(COMM, 150, 0.645, seed=3, min_contacts=0)
    low, clusters = floppiness(loose)
    assert low > 0
    path = os.path.join(folder, "loose.h5")
    write_packing(COMM, path, loose)
    with destroying(assemble_hessian(loose)) as H:
        lam = np.linalg.eigvalsh(to_dense(H))
        zero = int((lam < 1e-9 * lam.max()).sum())
        assert zero > 3  # the independent count: more zero modes than the translations
        with pytest.raises(FloppyError, match=str(zero - 3)):
            lowest_modes(COMM, H, "all", method="dense")
    with pytest.raises(InputError, match="fewer than 4 contacts"):
        run_exact(COMM, path, ExactConfig(model="normal", samples=2, observe=("energy",)),
                  LOG)
    with pytest.raises(InputError, match="rigid contact network"):
        run_md(COMM, path, MDConfig(model="normal", steps=100, equil=10,
                                    observe=("energy",)), LOG)
    with h5py.File(path, "r") as f:
        assert "results" not in f


def test_rigid_packing_passes_the_check(packing):
    assert floppiness(packing) == (0, 1)


@pytest.mark.serial_only
def test_a_fault_on_one_rank_ends_every_rank(stored, folder):
    """An exception on rank 1 only, mid-run: every rank ends, non-zero, with its message."""
    import subprocess
    import sys
    import time

    path = _copy(stored, folder, "fault.h5")
    env = dict(os.environ, GRANMPI_INJECT_FAULT="md-loop:1", OMP_NUM_THREADS="1",
               OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    start = time.time()
    r = subprocess.run(["mpirun", "--oversubscribe", "-n", "2", sys.executable, "-m", "granmpi",
                        "md", path, "--model", "stokes", "--steps", "100000", "--equil", "10"],
                       env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode != 0
    assert time.time() - start < 60
    assert "rank 1 of 2 failed" in r.stderr and "fault injected at md-loop" in r.stderr
    with h5py.File(path, "r") as f:
        assert "results" not in f  # nothing half-written


@pytest.mark.serial_only
def test_sigkill_at_many_points_leaves_the_file_intact(stored, folder):
    """Kill ``granmpi sample --force`` (which rewrites its result group) at 12 moments: the
    file always opens, the packing is bitwise intact, and the result group is either the
    previous one or the new one, never a mixture."""
    import signal
    import socket
    import subprocess
    import sys
    import time

    from granmpi.io import open_result

    path = _copy(stored, folder, "kill.h5")
    cmd = [sys.executable, "-m", "granmpi", "sample", path, "--model", "stokes", "--samples",
           "40", "--observe", "modes,energy,sv", "--q-max", "4", "--force"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    assert subprocess.run(cmd, env=env, capture_output=True).returncode == 0
    with h5py.File(path, "r") as f:
        positions = f["packing/positions"][()]
        first = f["results/stokes/exact/kinetic_energy"][()]
    for delay in np.linspace(0.3, 3.0, 12):
        proc = subprocess.Popen(cmd + ["--seed", str(int(delay * 100))], env=env,
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        with open_result(path) as f:
            assert np.array_equal(f["packing/positions"][()], positions)
            g = f["results/stokes/exact"]
            k = g["kinetic_energy"][()]
            assert len(k) == len(first) and np.all(np.isfinite(k))
            assert "seed" in g.attrs and "sv_expected" in g
    # the killed writers' temporaries are cleared by the next write on this host
    beside = os.path.dirname(path)
    stale = os.path.join(beside, f"kill.h5.tmp-{socket.gethostname()}-999999999")
    open(stale, "w").close()  # no process has this PID
    assert subprocess.run(cmd, env=env, capture_output=True).returncode == 0
    assert [n for n in os.listdir(beside) if n.startswith("kill.h5.tmp-")] == []


def test_roundoff_of_sums_at_512000_particles(comm):
    """S_v and K_l sums over N = 512000 against exactly rounded (math.fsum) references."""
    import math

    from granmpi.observables import (ModeKineticEnergyCalculator, StructureFactorCalculator,
                                     WaveVectors)

    n, side = 512_000, 84.0
    rng = np.random.default_rng(9)
    x = rng.random((n, 3)) * side
    v = rng.standard_normal((n, 3)) * 1e-2 + 3e-2  # a mean, as cancellation's hard case
    lo, hi = n * comm.rank // comm.size, n * (comm.rank + 1) // comm.size
    waves = WaveVectors(np.full(3, side), 2 * np.pi * 1.01 / side, shells=1, per_bin=4)
    got = StructureFactorCalculator(comm, x[lo:hi], np.full(3, side), waves, n).sample(v[lo:hi])
    ref = []
    for g in range(len(waves.q)):
        acc = 0.0
        for nv in waves.n[waves.group == g]:
            phase = 2 * np.pi * (x @ nv) / side
            c, s = np.cos(phase), -np.sin(phase)
            for a in range(3):
                re = math.fsum(v[:, a] * c)
                im = math.fsum(v[:, a] * s)
                acc += re * re + im * im
        ref.append(acc / (n * waves.counts[g]))
    assert np.allclose(got, ref, rtol=1e-10, atol=0)
    e = rng.standard_normal((2, 3 * n))
    e /= np.linalg.norm(e, axis=1)[:, None]
    k = ModeKineticEnergyCalculator(comm, e[:, 3 * lo:3 * hi], 1.0).sample(v[lo:hi].ravel())
    exact = [0.5 * math.fsum(row * v.ravel()) ** 2 for row in e]
    assert np.allclose(k, exact, rtol=1e-10, atol=0)


@pytest.mark.parametrize("phi", [0.645, 0.66])
def test_near_jamming_chain_converges_with_true_residuals(comm, phi):
    """Close to jamming (many rattlers, z near 6, tiny lambda_min): minimisation, rattler
    removal, the SLEPc solve, the moduli's CG and the sampler's CG all converge, and the
    reported residuals are the true ||H e - lambda e|| (recomputed here densely)."""
    from granmpi.elastic import elastic_moduli
    from granmpi.sampling import ExactSampler

    from conftest import gather_rows

    packing = make_packing(comm, 400, phi, seed=11)
    a = packing.attrs
    assert a["max_force"] < 1e-13 and 6.0 < a["z"] < 7.5
    assert a["n_rattlers"] > 0 or phi > 0.65  # at 0.645 rattlers are removed
    assert floppiness(packing) == (0, 1)
    with destroying(assemble_hessian(packing)) as H:
        dense = to_dense(H)
        lam_all = np.linalg.eigvalsh(dense)
        modes = lowest_modes(comm, H, 8, method="sinvert", tol=1e-10)
        assert np.allclose(modes.eigenvalues, lam_all[3:11], rtol=1e-8, atol=1e-12)
        e = gather_rows(comm, modes.vectors.T).T
        true = np.linalg.norm(dense @ e.T - e.T * modes.eigenvalues, axis=0)
        assert np.allclose(modes.residuals, true, rtol=1e-6, atol=1e-14)
        assert modes.residuals.max() < 1e-8 * lam_all.max()
        moduli = elastic_moduli(packing, H)
        assert moduli["shear_modulus"] > 0 and moduli["bulk_modulus"] > moduli["shear_modulus"]
        with damping_operator("normal", H, packing) as damping:
            with ExactSampler(packing, H, damping, 1e-4, seed=1) as sampler:
                sampler.sample(0)
                assert max(sampler.iterations) < 200
                # u solves H u = sqrt(B k / eta_n) P z (stream 1 of sample 0): true residual
                from granmpi.noise import normal_forces

                u = gather_rows(comm, sampler.u.getArray().copy())
                z = normal_forces(1, 1, np.arange(packing.n))
                rhs = np.sqrt(1e-4 / 0.158) * (z - z.mean(axis=0)).ravel()
                assert np.linalg.norm(dense @ u - rhs) < 1e-9 * np.linalg.norm(rhs)


def test_degenerate_shells_compare_through_basis_independent_sums(comm, packing):
    """Within a (near-)degenerate group of modes single K_l depend on the basis a solver
    returns, their sum over the group does not: rotate the basis of the lowest shell of
    modes and compare, on the same velocities."""
    from granmpi.observables import ModeKineticEnergyCalculator

    with destroying(assemble_hessian(packing)) as H:
        lam, e = np.linalg.eigh(to_dense(H))
    shell = e[:, 3:9].T  # the six lowest modes: the first shell of a finite box
    rotation, _ = np.linalg.qr(np.random.default_rng(4).standard_normal((6, 6)))
    rotated = rotation @ shell
    lo, hi = 3 * packing.offset, 3 * (packing.offset + len(packing.positions))
    v = np.random.default_rng(5).standard_normal(len(e))
    a = ModeKineticEnergyCalculator(comm, shell[:, lo:hi], 1.0).sample(v[lo:hi])
    b = ModeKineticEnergyCalculator(comm, rotated[:, lo:hi], 1.0).sample(v[lo:hi])
    assert not np.allclose(a, b)  # single modes: basis-dependent
    assert np.isclose(a.sum(), b.sum(), rtol=1e-12)  # the shell's sum: not
