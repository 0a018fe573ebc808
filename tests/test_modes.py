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

from conftest import gather_rows, hessian_system

NEV = 12

system = hessian_system(300, seed=3)


@pytest.mark.parametrize("method", ["chebyshev", "sinvert", "sinvert-checked", "sinvert-cg",
                                    "sinvert-block", "sinvert-block-pw", "lobpcg-amg-pw",
                                    "lobpcg", "davidson", "dense"])
def test_eigenpairs_against_lapack(comm, system, method):
    """-pw: granmpi's block LOBPCG from plane waves; without: from its deterministic block
    (chebyshev always has the positions: its filter's cut comes from plane waves)."""
    p, H, dense = system
    ref = np.linalg.eigvalsh(dense)
    start = (dict(positions=p.positions, box=p.box)
             if method.endswith("-pw") or method == "chebyshev" else {})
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
        for method in ("dense", "sinvert", "sinvert-checked", "sinvert-block", "lobpcg-amg",
                       "chebyshev"):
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
    """dense up to 3N = 3000; to BLOCK_AUTO the checked block Krylov-Schur (CHOLMOD; a
    redundant factor on several ranks); Krylov-Schur shift-and-invert to 600000, then
    linear memory."""
    from granmpi.modes import BLOCK_AUTO, default_method

    sizes = (3000, 3001, BLOCK_AUTO, BLOCK_AUTO + 1, 600_000, 600_001)
    assert [default_method(n) for n in sizes] == \
        ["dense", "sinvert-checked", "sinvert-checked", "sinvert", "sinvert", "sinvert-cg"]
    for ranks in (2, 3):
        assert [default_method(n, ranks) for n in sizes] == \
            ["dense", "sinvert-checked", "sinvert-checked", "sinvert", "sinvert", "sinvert-cg"]
    # with the positions, the Chebyshev filter for up to 3N / 600 modes, at any size
    assert [default_method(n, 2, nev=50, positions=True) for n in sizes] == \
        ["dense", "sinvert-checked", "chebyshev", "chebyshev", "chebyshev", "chebyshev"]
    assert default_method(48_000, 1, nev=80, positions=True) == "chebyshev"
    assert default_method(48_000, 1, nev=81, positions=True) == "sinvert-checked"
    assert default_method(48_000, 1, nev=50, positions=False) == "sinvert-checked"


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
@pytest.mark.parametrize("method", ["sinvert-block", "lobpcg-amg", "sinvert-checked",
                                    "chebyshev"])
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


@pytest.mark.invariance
@pytest.mark.parametrize("method", ["sinvert-block", "lobpcg-amg"])
@pytest.mark.parametrize("start", ["plane waves", "deterministic"])
def test_crystal_with_shells_cut_anywhere_against_lapack(comm, method, start):
    """FCC, whose modes are exactly plane waves: for nev that cut a shell (30, 60) or end
    one where the guard columns cut the next (82), the eigenvalues equal LAPACK's and every
    stored residual meets the tolerance. Before: the unperturbed plane-wave start was an
    invariant subspace (zero iterations, the lowest of its waves returned: 17 % too high at
    nev 30), and the last Rayleigh-Ritz, over the guard columns and after an SVQB that
    rotates at random, mixed converged and unconverged copies of a shell
    (ConvergenceError)."""
    p = _fcc(comm, 4)
    H = assemble_hessian(p)
    serial_H = assemble_hessian(_fcc(MPI.COMM_SELF, 4))
    where = dict(positions=p.positions, box=p.box) if start == "plane waves" else {}
    try:
        ref = np.linalg.eigvalsh(to_dense(serial_H))[3:]
        shells = _shells(ref)
        ends = np.cumsum([len(s) for s in shells])
        assert 30 not in ends and 60 not in ends and 82 in ends  # two cuts, one end
        for nev in (30, 60, 82):
            modes = lowest_modes(comm, H, nev, method=method, **where)
            assert modes.settings["start"] == start
            assert np.allclose(modes.eigenvalues, ref[:nev], rtol=1e-9, atol=0), nev
            assert np.all(modes.residuals <= 1e-9 * modes.eigenvalues * (1 + 1e-6)), nev
    finally:
        H.destroy()
        serial_H.destroy()


@pytest.mark.parametrize("divisor", [1.0, 1e-4])
def test_checked_krylov_schur_meets_tol_in_the_true_residual(comm, system, monkeypatch,
                                                            divisor):
    """sinvert-checked's --tol is the largest ||H e - lambda e|| / lambda, as for the block
    methods. Its block Krylov-Schur stops on the true residual from its Krylov
    decomposition (divisor 1: nothing is left above tol, the dense residuals agree); with
    it held far looser than tol (divisor 1e-4: a test at 1e-5) every pair starts above
    tol, the pairs are refined with the same factor, and after that all meet it and equal
    LAPACK's to 1e-9."""
    from granmpi.modes import checked

    p, H, dense = system
    ref = np.linalg.eigvalsh(dense)[3:3 + 40]
    monkeypatch.setattr(checked, "KRYLOV_TOL_DIVISOR", divisor)
    modes = lowest_modes(comm, H, 40, method="sinvert-checked")
    refine = modes.settings["refine"]
    assert modes.settings["tol"] == 1e-9 and modes.settings["krylov_schur_tol"] == 1e-9 / divisor
    assert np.allclose(modes.eigenvalues, ref, rtol=1e-9, atol=0)
    e = gather_rows(comm, modes.vectors.T)
    true = np.linalg.norm(dense @ e - e * modes.eigenvalues, axis=0)
    assert np.all(true <= 1e-9 * modes.eigenvalues * (1 + 1e-6))
    if divisor < 1:
        assert refine["pairs_above"] > 0 and refine["converged"] and refine["solves"] > 0
    else:
        assert refine["pairs_above"] == 0 and refine["solves"] == 0  # nothing to do


def test_checked_refinement_that_stops_short_is_a_convergence_error(comm, system,
                                                                   monkeypatch):
    """With the Krylov solve held at 1e-5 and the refinement given no iterations, no
    pair above --tol gets there: sinvert-checked raises ConvergenceError naming --max-it,
    and keeps only the leading pairs within tol, not pairs that miss the promised
    residual."""
    from granmpi.modes import checked

    p, H, dense = system
    monkeypatch.setattr(checked, "KRYLOV_TOL_DIVISOR", 1e-4)
    monkeypatch.setattr(checked, "BLOCK_MAX_IT", 0)
    with pytest.raises(ConvergenceError, match="--max-it") as caught:
        lowest_modes(comm, H, 20, method="sinvert-checked")
    modes = caught.value.modes
    refine = modes.settings["refine"]
    assert refine["converged"] is False and refine["iterations"] == 0
    assert 0 < refine["pairs_above"] and len(modes.eigenvalues) < 20
    kept = len(modes.eigenvalues)
    assert np.all(modes.residuals <= 1e-9 * modes.eigenvalues * (1 + 1e-6))
    assert np.allclose(modes.eigenvalues, np.linalg.eigvalsh(dense)[3:3 + kept], rtol=1e-9)


@pytest.mark.parametrize("phi", [0.645, 0.66])
def test_near_jamming_block_methods_against_lapack(comm, phi):
    """The near-jamming packings of docs/reliability.md (N = 400, z near 6, tiny
    lambda_min): the block methods' and the checked block Krylov-Schur's eigenvalues
    equal LAPACK's to 1e-8 and the stored
    residuals are the dense ||H e - lambda e||."""
    p = make_packing(comm, 400, phi, seed=11)
    H = assemble_hessian(p)
    try:
        dense = to_dense(H)
        ref = np.linalg.eigvalsh(dense)
        for method in ("sinvert-block", "lobpcg-amg", "sinvert-checked", "chebyshev"):
            modes = lowest_modes(comm, H, 8, method=method, positions=p.positions, box=p.box)
            assert np.allclose(modes.eigenvalues, ref[3:11], rtol=1e-8, atol=1e-12)
            e = gather_rows(comm, modes.vectors.T)
            true = np.linalg.norm(dense @ e - e * modes.eigenvalues, axis=0)
            assert np.allclose(modes.residuals, true, rtol=1e-6, atol=1e-14)
            assert np.all(modes.residuals <= 1e-9 * modes.eigenvalues * (1 + 1e-6))
    finally:
        H.destroy()


@pytest.mark.parametrize("method", ["sinvert-block", "lobpcg-amg", "sinvert", "sinvert-checked",
                                    "chebyshev", "lobpcg", "dense"])
def test_an_estimate_is_logged_early_and_changes_nothing(comm, system, method):
    """With a logger each method logs its wall-time estimate (set-up timed, then the first
    iteration times the expected count) before it finishes; the eigenpairs are bitwise
    those computed without one (for sinvert on several ranks, where MUMPS itself is not
    bitwise reproducible from one run to the next, and for lobpcg-amg and SLEPc's lobpcg
    on 3 or more, where GAMG's set-up is not: two set-ups differ by about 1e-14 relative,
    as close as two runs without one)."""
    import re

    from granmpi.log import get_logger

    from loglines import LogLines

    p, H, _ = system
    logger = get_logger(comm)
    where = dict(positions=p.positions, box=p.box)
    plain = lowest_modes(comm, H, NEV, method=method, **where)
    with LogLines(logger) as lines:
        logged = lowest_modes(comm, H, NEV, method=method, logger=logger, **where)
    if ((method in ("sinvert", "sinvert-checked") and comm.size > 1)
            or (method in ("lobpcg-amg", "lobpcg") and comm.size > 2)):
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
                         "sinvert-checked": 3, "chebyshev": 3, "lobpcg": 20000}[method]


def test_checked_krylov_schur_falls_back_when_copies_are_missed(comm, monkeypatch):
    """FCC, nev = 24 (the lowest shell, 24-fold, whole): plain Krylov-Schur misses copies
    of it (shown on one rank, CHOLMOD), and so does sinvert-checked's block Krylov-Schur with
    its 8 columns; sinvert-checked's check sees the miss, falls back to
    sinvert-block with the same factor and returns LAPACK's shell, on one rank ('auto'
    there, once above DENSE_AUTO) and on this rank count."""
    import granmpi.modes

    nev = 24
    p = _fcc(comm, 4)
    H = assemble_hessian(p)
    serial_H = assemble_hessian(_fcc(MPI.COMM_SELF, 4))
    try:
        values, vectors = np.linalg.eigh(to_dense(serial_H))
        ref, shell = values[3:3 + nev], vectors[:, 3:3 + nev]
        plain = lowest_modes(MPI.COMM_SELF, serial_H, nev, method="sinvert")
        monkeypatch.setattr(granmpi.modes, "DENSE_AUTO", 0)
        auto = lowest_modes(MPI.COMM_SELF, serial_H, nev)
        here = lowest_modes(comm, H, nev, method="sinvert-checked")
        got = [auto.vectors.T, gather_rows(comm, here.vectors.T)]
    finally:
        H.destroy()
        serial_H.destroy()
    assert len(_shells(ref)) == 1  # one exactly degenerate shell, requested whole
    # the test means something: Krylov-Schur alone returns true eigenpairs, not the lowest
    assert np.sum(np.abs(plain.eigenvalues - ref) > 1e-8 * ref) > 0
    assert plain.residuals.max() < 1e-8 * ref[-1]
    assert auto.method == "sinvert-checked"
    check = auto.settings["check"]
    assert check["missed"] and check["below"] >= 1 and check["fallback"] == "sinvert-block"
    # the block Krylov-Schur's nev-th pair lay beyond the shell: the miss was real
    assert check["lowest_ritz"] < check["bound"] < check["lambda_nev"]
    assert check["lambda_nev"] > ref[-1] * (1 + 1e-6)
    assert auto.settings["fallback"]["pc_applications"] > 0
    check = here.settings["check"]  # the same block space on this rank count: the same miss
    assert check["ran"] and check["missed"] and check["fallback"] == "sinvert-block"
    for run, V in zip((auto, here), got):
        assert np.allclose(run.eigenvalues, ref, rtol=1e-9, atol=0)
        assert np.all(run.residuals <= 1e-9 * run.eigenvalues * (1 + 1e-6))
        assert np.abs(shell @ (shell.T @ V) - V).max() < 1e-6  # every copy: LAPACK's shell
        assert np.abs(V.T @ V - np.eye(nev)).max() < 1e-8


def test_checked_krylov_schur_keeps_its_pairs_on_a_jammed_packing(comm, system, monkeypatch):
    """A jammed packing has no exact degeneracy: no 8 of its eigenvalues lie within 1e-3 of
    one another, so the block Krylov-Schur (8 columns) cannot have missed a copy and the
    check is not run; forced to run, it passes and nothing falls back. The eigenpairs are
    LAPACK's either way; 'auto' above DENSE_AUTO takes this path on any rank count."""
    import granmpi.modes
    from granmpi.modes import checked, constants

    p, H, dense = system
    ref = np.linalg.eigvalsh(dense)
    modes = lowest_modes(comm, H, NEV, method="sinvert-checked")
    check = modes.settings["check"]
    assert check["ran"] is False and check["missed"] is False and check["solves"] == 0
    assert 1 <= check["largest_cluster"] < constants.KRYLOV_BLOCK
    assert check["largest_cluster"] == max(
        np.sum(np.abs(modes.eigenvalues - lam) <= 1e-3 * lam) for lam in modes.eigenvalues)
    monkeypatch.setattr(checked, "CHECK_CLUSTER", np.inf)  # every pair in one cluster
    forced = lowest_modes(comm, H, NEV, method="sinvert-checked")
    monkeypatch.setattr(granmpi.modes, "DENSE_AUTO", 0)
    auto = lowest_modes(comm, H, NEV)
    assert auto.method == "sinvert-checked"
    check = forced.settings["check"]
    assert check["ran"] and check["missed"] is False and check["fallback"] is None
    assert "fallback" not in forced.settings
    assert (check["block"], check["steps"]) == (constants.CHECK_BLOCK, constants.CHECK_STEPS)
    assert check["solves"] == check["block"] * check["steps"]
    # Ritz values of the complement bound its eigenvalues (lambda_{nev+1} on) from above
    assert check["lowest_ritz"] >= ref[3 + NEV] * (1 - 1e-9)
    for run in (modes, forced):
        assert np.allclose(run.eigenvalues, ref[3:3 + NEV], rtol=1e-8, atol=0)
        V = gather_rows(comm, run.vectors.T)
        true = np.linalg.norm(dense @ V - V * run.eigenvalues, axis=0)
        assert np.allclose(run.residuals, true, rtol=1e-6, atol=1e-14)
        assert run.residuals.max() < 1e-8 * ref[-1]


def _dense_operators(comm, H, dense):
    """The check's block products with H and with (H - sigma I)^-1, by dense numpy."""
    from granmpi.modes.result import zero_threshold
    from granmpi.modes.shift_invert import shift_target

    lo, hi = H.getOwnershipRange()
    sigma = shift_target(zero_threshold(H, 1e-9))
    inverse = np.linalg.inv(dense - sigma * np.eye(len(dense)))
    return [lambda x, m=m: (m @ gather_rows(comm, x))[lo:hi] for m in (dense, inverse)]


@pytest.mark.parametrize("case", ["jammed", "jammed-drop", "fcc-top-cut", "fcc-drop"])
def test_missed_copy_check_against_lapack_vectors(comm, system, case):
    """The check alone, on LAPACK's eigenvectors as the 'returned' set: complete (also
    with a shell cut at the top: copies AT lambda_nev are no miss) it passes; with
    copies taken out below lambda_nev it fails, and counts them."""
    from granmpi.modes.blocks import translation_columns
    from granmpi.modes.checked import missed_copy_check

    if case.startswith("fcc"):
        H = assemble_hessian(_fcc(comm, 4))
        dense = to_dense(H)
        nev, drop = 30, [0, 1, 2] if case == "fcc-drop" else []  # 24 + 6 of 16 at 1.0
    else:
        _, H, dense = system
        nev, drop = NEV, [NEV - 4] if case == "jammed-drop" else []
    try:
        values, vectors = np.linalg.eigh(dense)
        keep = np.setdiff1d(np.arange(3, 3 + nev), np.array(drop, dtype=int) + 3)
        lo, hi = H.getOwnershipRange()
        apply_h, apply_t = _dense_operators(comm, H, dense)
        check = missed_copy_check(comm, H, apply_h, apply_t, values[keep],
                                  np.ascontiguousarray(vectors[lo:hi, keep].T),
                                  translation_columns(H))
    finally:
        if case.startswith("fcc"):
            H.destroy()
    assert check["lambda_nev"] == values[2 + nev]
    assert check["missed"] == bool(drop)
    assert check["below"] == len(drop)  # the copies at lambda_1 = 0.586 are all seen
    if drop:
        assert abs(check["lowest_ritz"] / values[3 + drop[0]] - 1) < 1e-3
    else:
        assert check["lowest_ritz"] >= check["bound"]
        assert check["lowest_ritz"] >= values[3 + nev] * (1 - 1e-9)


def test_chebyshev_bounds_and_work_on_a_jammed_packing(comm, system):
    """chebyshev's filter: its upper end bounds lambda_max and its cut bounds
    lambda_ceil(1.6 nev) from above (LAPACK), with every returned eigenvalue below the
    cut; on a jammed packing the missed-copy check does not run, so nothing is factored
    and every product is counted; without positions it is refused by name."""
    from granmpi.modes.constants import CHEBYSHEV_CUT_AT

    p, H, dense = system
    ref = np.linalg.eigvalsh(dense)
    modes = lowest_modes(comm, H, NEV, method="chebyshev", positions=p.positions, box=p.box)
    st = modes.settings
    assert st["upper"] >= ref[-1] and st["upper"] < 1.1 * ref[-1]
    assert st["cut"] >= ref[3 + int(np.ceil(CHEBYSHEV_CUT_AT * NEV)) - 1] > modes.eigenvalues[-1]
    assert st["degree"] == int(np.ceil(2.0 * np.sqrt(st["upper"] / st["cut"])))
    assert st["check"]["ran"] is False and st["factored"] is False
    assert st["h_products"] >= st["filter_columns"] * st["degree"] + st["setup_products"]
    assert np.allclose(modes.eigenvalues, ref[3:3 + NEV], rtol=1e-8, atol=0)
    with pytest.raises(InputError, match="positions"):
        lowest_modes(comm, H, NEV, method="chebyshev")
    # stopped short by --max-it: ConvergenceError naming it, the converged pairs kept,
    # and no fall-back (which would factor H - sigma I)
    with pytest.raises(ConvergenceError, match="--max-it") as exc:
        lowest_modes(comm, H, NEV, method="chebyshev", tol=1e-15, max_it=1,
                     positions=p.positions, box=p.box)
    short = exc.value.modes
    assert len(short.eigenvalues) < NEV and short.settings["factored"] is False
    assert short.settings["check"]["ran"] is False and "fallback" not in short.settings


def test_chebyshev_check_factors_and_falls_back_on_a_crystal(comm):
    """FCC, nev = 24 (one 24-fold shell): the filtered block Krylov space (8 columns) holds
    8 copies of it, the check runs (factoring H - sigma I then), sees the miss and falls
    back to sinvert-block, which returns LAPACK's shell."""
    nev = 24
    p = _fcc(comm, 4)
    H = assemble_hessian(p)
    try:
        values, vectors = np.linalg.eigh(to_dense(H))
        modes = lowest_modes(comm, H, nev, method="chebyshev", positions=p.positions,
                             box=p.box)
        V = gather_rows(comm, modes.vectors.T)
    finally:
        H.destroy()
    ref, shell = values[3:3 + nev], vectors[:, 3:3 + nev]
    check = modes.settings["check"]
    assert check["ran"] and check["missed"] and check["fallback"] == "sinvert-block"
    assert modes.settings["factored"] is True
    assert np.allclose(modes.eigenvalues, ref, rtol=1e-9, atol=0)
    assert np.abs(shell @ (shell.T @ V) - V).max() < 1e-6
