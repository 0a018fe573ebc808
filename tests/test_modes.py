"""SLEPc eigenmodes against dense LAPACK, and the physics of the lowest modes."""

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from granmpi.elastic import elastic_moduli
from granmpi.errors import ConvergenceError, InputError
from granmpi.modes import FloppyError, lowest_modes
from granmpi.operators import assemble_hessian, to_dense
from granmpi.packing import make_packing

from conftest import gather_rows

NEV = 12


@pytest.fixture(scope="module")
def system():
    p = make_packing(MPI.COMM_WORLD, 300, 0.74, seed=3)
    H = assemble_hessian(p)
    dense = to_dense(H)
    yield p, H, dense
    H.destroy()


@pytest.mark.parametrize("method", ["sinvert", "sinvert-cg", "sinvert-block", "sinvert-block-pw",
                                    "lobpcg-amg-pw", "lobpcg", "davidson", "dense"])
def test_eigenpairs_against_lapack(comm, system, method):
    """-pw: granmpi's block LOBPCG from plane waves; without: from its deterministic block."""
    p, H, dense = system
    ref = np.linalg.eigvalsh(dense)
    start = dict(positions=p.positions, box=p.box) if method.endswith("-pw") else {}
    method = method.removesuffix("-pw")
    modes = lowest_modes(comm, H, NEV, method=method, **start)
    assert np.allclose(modes.eigenvalues, ref[3:3 + NEV], rtol=1e-8, atol=0)
    assert modes.residuals.max() < 1e-8 * ref[-1]
    # true residuals, recomputed here from the gathered vectors
    V = gather_rows(comm, modes.vectors.T)  # (3N, K)
    assert np.abs(dense @ V - V * modes.eigenvalues).max() < 1e-8 * ref[-1]
    assert np.abs(V.T @ V - np.eye(NEV)).max() < 1e-8  # orthonormal
    translations = np.kron(np.ones((p.n, 1)), np.eye(3)) / np.sqrt(p.n)
    assert np.abs(translations.T @ V).max() < 1e-8  # translations deflated


def test_dense_path_returns_every_mode(comm, system):
    p, H, dense = system
    modes = lowest_modes(comm, H, "all", method="dense")
    assert len(modes.eigenvalues) == 3 * p.n - 3
    assert np.allclose(modes.eigenvalues, np.linalg.eigvalsh(dense)[3:], rtol=1e-10)


@pytest.mark.invariance
def test_same_eigenvalues_on_any_rank_count(comm, system):
    p, H, _ = system
    serial_p = make_packing(MPI.COMM_SELF, 300, 0.74, seed=3)
    serial_H = assemble_hessian(serial_p)
    ref = lowest_modes(MPI.COMM_SELF, serial_H, NEV, method="sinvert").eigenvalues
    serial_H.destroy()
    got = lowest_modes(comm, H, NEV, method="sinvert").eigenvalues
    assert np.allclose(got, ref, rtol=1e-9, atol=0)


def test_extra_zero_modes_are_refused(comm):
    """Rattlers left in (min_contacts=0 near jamming) give extra zero modes."""
    p = make_packing(comm, 300, 0.66, seed=2, min_contacts=0)
    H = assemble_hessian(p)
    try:
        for method in ("dense", "sinvert", "sinvert-block", "lobpcg-amg"):
            with pytest.raises(FloppyError, match="zero modes"):
                lowest_modes(comm, H, 6, method=method, positions=p.positions, box=p.box)
    finally:
        H.destroy()


def test_bad_requests_and_non_convergence(comm, system):
    _, H, _ = system
    for kwargs, word in ((dict(nev=0), "--nev"), (dict(nev=10**6), "--nev"),
                         (dict(nev=5, method="magic"), "--method"),
                         (dict(nev="all", method="sinvert"), "dense")):
        with pytest.raises(InputError, match=word):
            lowest_modes(comm, H, **kwargs)
    with pytest.raises(ConvergenceError, match="converged") as info:
        lowest_modes(comm, H, 20, method="lobpcg", max_it=3)
    kept = info.value.modes
    assert len(kept.eigenvalues) < 20 and len(kept.residuals) == len(kept.eigenvalues)
    with pytest.raises(ConvergenceError, match="--max-it") as info:
        lowest_modes(comm, H, 20, method="sinvert-block", max_it=1)
    kept = info.value.modes
    assert len(kept.eigenvalues) < 20 and len(kept.residuals) == len(kept.eigenvalues)


def test_petsc_options_pass_through(comm, system):
    _, H, dense = system
    opts = PETSc.Options()
    opts["granmpi_st_pc_type"] = "lu"
    opts["granmpi_st_pc_factor_mat_solver_type"] = "mumps"
    try:
        modes = lowest_modes(comm, H, 4, method="sinvert")
    finally:
        del opts["granmpi_st_pc_type"]
        del opts["granmpi_st_pc_factor_mat_solver_type"]
    assert modes.settings["pc_type"] == "lu"
    assert np.allclose(modes.eigenvalues, np.linalg.eigvalsh(dense)[3:7], rtol=1e-8)


def test_lowest_shell_is_transverse_plane_waves(comm):
    """N = 8000, phi = 0.74: the first shell sits at lambda = m c_T^2 (2 pi / L)^2."""
    p = make_packing(comm, 8000, 0.74, seed=1)
    H = assemble_hessian(p)
    try:
        moduli = elastic_moduli(p, H)
        modes = lowest_modes(comm, H, 12, method="sinvert")
        V = gather_rows(comm, modes.vectors.T)
    finally:
        H.destroy()
    L = p.box[0]
    predicted = p.attrs["mass"] * moduli["c_T"] ** 2 * (2 * np.pi / L) ** 2
    # 12 transverse waves of |q| = 2 pi / L: 3 directions x 2 polarisations x (cos, sin)
    assert abs(modes.eigenvalues.mean() / predicted - 1) < 0.05
    # transverse: the displacement field is (nearly) divergence-free at that q
    x = gather_rows(comm, p.positions)
    u = V.reshape(p.n, 3, -1)
    q = 2 * np.pi / L * np.eye(3)
    phase = np.exp(1j * x @ q.T)  # (N, 3 directions)
    longitudinal = np.einsum("na,nil,ia->l", phase, u, np.eye(3))
    total = np.einsum("na,nil->l", np.abs(phase), np.abs(u) ** 2)
    assert np.all(np.abs(longitudinal) ** 2 / p.n < 0.1 * total)


def test_automatic_method_by_size():
    """dense up to 3N = 3000, block shift-and-invert to BLOCK_AUTO, MUMPS Krylov-Schur
    shift-and-invert to 600000, then linear memory."""
    from granmpi.modes import BLOCK_AUTO, default_method

    sizes = (3000, 3001, BLOCK_AUTO, BLOCK_AUTO + 1, 600_000, 600_001)
    assert [default_method(n) for n in sizes] == \
        ["dense", "sinvert-block", "sinvert-block", "sinvert", "sinvert", "sinvert-cg"]


def _fcc(comm, cells, spacing=0.98):
    """An FCC crystal of 4 cells^3 spheres, nearest neighbours at ``spacing`` < sigma = 1:
    every mode is a plane wave, and the shells are exactly degenerate by symmetry."""
    from granmpi.decomposition import ownership_range
    from granmpi.packing import Packing

    a = spacing * np.sqrt(2.0)
    base = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    g = np.arange(cells)
    cell = np.stack(np.meshgrid(g, g, g, indexing="ij"), axis=-1).reshape(-1, 1, 3)
    x = (a * (cell + base[None])).reshape(-1, 3)
    x = x[np.lexsort((x[:, 0], x[:, 1], x[:, 2]))]
    box = np.full(3, a * cells)
    d = x[:, None] - x[None]
    d -= box * np.rint(d / box)
    r = np.linalg.norm(d, axis=-1)
    i, j = np.nonzero(np.triu(r < 1.0, 1))
    lo, hi = ownership_range(len(x), comm.Get_size(), comm.Get_rank())
    mine = (i >= lo) & (i < hi)
    attrs = dict(diameter=1.0, spring_constant=1.0, mass=1.0)
    return Packing(comm, box, x[lo:hi], lo, len(x), np.stack([i[mine], j[mine]], 1), len(i),
                   attrs)


def _shells(values, gap=1e-6):
    """Index ranges of groups of equal eigenvalues (relative gaps below ``gap``)."""
    cuts = np.flatnonzero(np.diff(values) > gap * values[1:]) + 1
    return np.split(np.arange(len(values)), cuts)


@pytest.mark.invariance
@pytest.mark.parametrize("method", ["sinvert-block", "lobpcg-amg"])
def test_degenerate_shells_are_the_same_subspaces_on_any_rank_count(comm, method):
    """FCC: each exactly degenerate shell spans LAPACK's subspace, on this rank count and
    on one rank (basis-independent: the projector on the shell)."""
    p = _fcc(comm, 4)
    H = assemble_hessian(p)
    serial_p = _fcc(MPI.COMM_SELF, 4)
    serial_H = assemble_hessian(serial_p)
    try:
        values, vectors = np.linalg.eigh(to_dense(serial_H))
        shells = _shells(values[3:])
        nev = next(len(np.concatenate(shells[:i + 1])) for i in range(len(shells))
                   if len(np.concatenate(shells[:i + 1])) >= 20)
        ref = vectors[:, 3:3 + nev]
        assert len(shells[0]) > 1  # degenerate indeed
        runs = [lowest_modes(comm, H, nev, method=method, positions=p.positions, box=p.box),
                lowest_modes(MPI.COMM_SELF, serial_H, nev, method=method,
                             positions=serial_p.positions, box=serial_p.box)]
        got = [gather_rows(comm, runs[0].vectors.T), runs[1].vectors.T]
    finally:
        H.destroy()
        serial_H.destroy()
    for run, V in zip(runs, got):
        assert np.allclose(run.eigenvalues, values[3:3 + nev], rtol=1e-9, atol=0)
        for shell in shells:
            if shell[0] >= nev:
                break
            U, W = ref[:, shell], V[:, shell]
            assert np.abs(U @ (U.T @ W) - W).max() < 1e-6  # W lies in LAPACK's shell
    P0 = got[0] @ got[0].T
    assert np.abs(P0 - got[1] @ got[1].T).max() < 1e-6


@pytest.mark.parametrize("phi", [0.645, 0.66])
def test_near_jamming_block_methods_against_lapack(comm, phi):
    """The near-jamming packings of docs/reliability.md (N = 400, z near 6, tiny
    lambda_min): the block methods' eigenvalues equal LAPACK's to 1e-8 and the stored
    residuals are the dense ||H e - lambda e||."""
    p = make_packing(comm, 400, phi, seed=11)
    H = assemble_hessian(p)
    try:
        dense = to_dense(H)
        ref = np.linalg.eigvalsh(dense)
        for method in ("sinvert-block", "lobpcg-amg"):
            modes = lowest_modes(comm, H, 8, method=method, positions=p.positions, box=p.box)
            assert np.allclose(modes.eigenvalues, ref[3:11], rtol=1e-8, atol=1e-12)
            e = gather_rows(comm, modes.vectors.T)
            true = np.linalg.norm(dense @ e - e * modes.eigenvalues, axis=0)
            assert np.allclose(modes.residuals, true, rtol=1e-6, atol=1e-14)
            assert np.all(modes.residuals <= 1e-9 * modes.eigenvalues * (1 + 1e-6))
    finally:
        H.destroy()


@pytest.mark.parametrize("method", ["sinvert-block", "lobpcg-amg", "sinvert", "lobpcg",
                                    "dense"])
def test_an_estimate_is_logged_early_and_changes_nothing(comm, system, method):
    """With a logger each method logs its wall-time estimate (set-up timed, then the first
    iteration times the expected count) before it finishes; the eigenpairs are bitwise
    those computed without one (for sinvert on several ranks, where MUMPS itself is not
    bitwise reproducible from one run to the next, as close as two runs without one)."""
    import re

    from granmpi.log import get_logger

    from loglines import LogLines

    p, H, _ = system
    logger = get_logger(comm)
    where = dict(positions=p.positions, box=p.box)
    plain = lowest_modes(comm, H, NEV, method=method, **where)
    with LogLines(logger) as lines:
        logged = lowest_modes(comm, H, NEV, method=method, logger=logger, **where)
    if method == "sinvert" and comm.size > 1:
        again = lowest_modes(comm, H, NEV, method=method, **where).eigenvalues
        spread = np.abs(again - plain.eigenvalues).max()
        assert np.abs(logged.eigenvalues - plain.eigenvalues).max() <= max(4 * spread, 1e-14)
    else:
        assert np.array_equal(logged.eigenvalues, plain.eigenvalues)
        assert np.array_equal(logged.vectors, plain.vectors)
    if comm.rank == 0:
        said = [m for m in lines.lines if m.startswith(f"modes ({method}")]
        assert len(said) == 1, lines.lines
        if method == "dense":
            seconds = re.search(r"one takes about (\S+) s", said[0]).group(1)
            assert f"order {3 * p.n}" in said[0] and float(seconds) >= 0
            return
        took, word, more = re.search(r"one took (\S+) s: (about|at most) (\S+) s more",
                                     said[0]).groups()
        assert float(took) > 0 and float(more) > 0
        assert word == ("at most" if method == "lobpcg" else "about")
        count = int(re.search(r": (\d+) ", said[0]).group(1))
        assert count == {"sinvert-block": 25, "lobpcg-amg": 60, "sinvert": 3,
                         "lobpcg": 20000}[method]
