"""The lowest non-zero vibrational modes of the Hessian, with SLEPc.

``lowest_modes(comm, H, nev)`` returns the ``nev`` smallest eigenvalues
lambda_l of H above the three uniform translations, which are deflated (SLEPc
keeps its search space orthogonal to them), never returned as soft modes.
Methods:

- ``sinvert``: Krylov-Schur on (H - sigma I)^-1 with a small negative target
  sigma (so H - sigma I is positive definite despite the zero modes) and a
  sparse Cholesky factorisation, MUMPS when PETSc has it. Fast, memory grows
  faster than N; the default up to 3N = 600000.
- ``sinvert-cg``: the same Krylov-Schur on (H - sigma I)^-1, each solve by
  CG preconditioned by algebraic multigrid (GAMG; its default near-null space
  for block size 3 is the three translations) to a relative residual of
  ``INNER_RTOL`` instead of a factorisation: memory linear in N; the default
  beyond 3N = 600000. At N = 8000 (100 modes, 2 ranks) 3 times slower than
  ``sinvert`` with MUMPS, at half its memory, and 6 times faster than
  ``lobpcg``.
- ``lobpcg``: LOBPCG preconditioned by GAMG; memory linear in N.
- ``davidson``: generalised Davidson with the same preconditioner.
- ``dense``: LAPACK on the gathered matrix (3N <= 30000): every mode, for
  Fig. 1 of the paper.

Every object carries the options prefix ``granmpi_`` so ``-granmpi_eps_type``,
``-granmpi_st_type``, ``-granmpi_st_ksp_type``, ``-granmpi_st_pc_type`` or
``-granmpi_eps_tol`` on the command line override the defaults set here
(``setFromOptions`` comes last). Residuals ``||H e - lambda e||`` are
recomputed for every returned pair. A Hessian with more zero modes than the
translations (rattlers left in, a floppy cluster) is an error, not a list of
soft modes.
"""

from dataclasses import dataclass, field

import numpy as np
from petsc4py import PETSc

from .errors import ConvergenceError, GranmpiError, InputError

__all__ = ["METHODS", "Modes", "FloppyError", "lowest_modes", "default_method"]

METHODS = ("auto", "sinvert", "sinvert-cg", "lobpcg", "davidson", "dense")
DENSE_AUTO = 3000       # dofs up to which 'auto' takes the dense path
SINVERT_AUTO = 600_000  # dofs up to which 'auto' takes shift-and-invert
PREFIX = "granmpi_"
INNER_RTOL = 1e-12      # CG tolerance of the sinvert-cg solves (residuals ~ 1e-11 at tol 1e-10)


class FloppyError(GranmpiError):
    """The Hessian has zero modes beyond the three translations."""


@dataclass
class Modes:
    """Eigenpairs of H: this rank's rows of the eigenvectors, (K, 3 n_own)."""

    eigenvalues: np.ndarray
    residuals: np.ndarray
    vectors: np.ndarray
    method: str
    settings: dict = field(default_factory=dict)


def default_method(n_dofs):
    if n_dofs <= DENSE_AUTO:
        return "dense"
    return "sinvert" if n_dofs <= SINVERT_AUTO else "sinvert-cg"


def _residuals(H, values, vectors):
    """True residuals ||H e - lambda e|| of local eigenvector rows (collective)."""
    x, y = H.createVecs()
    res = np.empty(len(values))
    for i, (lam, e) in enumerate(zip(values, vectors)):
        x.setArray(e)
        H.mult(x, y)
        y.axpy(-lam, x)
        res[i] = y.norm()
    x.destroy()
    y.destroy()
    return res


def _zero_threshold(H, zero_tol):
    """Eigenvalues below this count as zero modes: zero_tol times the largest diagonal."""
    diag = H.getDiagonal()
    scale = diag.max()[1]
    diag.destroy()
    return zero_tol * scale


def lowest_modes(comm, H, nev, method="auto", tol=1e-10, max_it=None, zero_tol=1e-9,
                 keep_vectors=True):
    """The ``nev`` lowest non-translation eigenpairs of the symmetric H (collective).

    ``nev`` may be ``"all"`` with the dense method. Raises :class:`FloppyError`
    for extra zero modes, and :class:`ConvergenceError` (carrying the converged
    :class:`Modes` as ``exc.modes``) when fewer than ``nev`` pairs converge.
    """
    n_dofs = H.getSize()[0]
    if method not in METHODS:
        raise InputError(f"--method must be one of {', '.join(METHODS)}, got {method!r}")
    if method == "auto":
        method = default_method(n_dofs)
    if nev == "all":
        if method != "dense":
            raise InputError("--nev all needs the dense method")
        nev = n_dofs - 3
    if not isinstance(nev, (int, np.integer)) or not 1 <= nev <= n_dofs - 3:
        raise InputError(f"--nev must be between 1 and 3N - 3 = {n_dofs - 3}, got {nev!r}")
    threshold = _zero_threshold(H, zero_tol)
    if method == "dense":
        modes = _dense(comm, H, nev, threshold)
    else:
        modes = _slepc(comm, H, nev, method, tol, max_it, threshold)
    modes.residuals = _residuals(H, modes.eigenvalues, modes.vectors)
    modes.settings.update(zero_threshold=threshold, n_requested=int(nev))
    if not keep_vectors:
        modes.vectors = np.zeros((len(modes.eigenvalues), 0))
    if len(modes.eigenvalues) < nev:
        exc = ConvergenceError(
            f"{method}: only {len(modes.eigenvalues)} of {nev} eigenpairs converged to "
            f"tol {tol:g}; raise -granmpi_eps_max_it or change -granmpi_eps_type")
        exc.modes = modes
        raise exc
    return modes


def _floppy(count, threshold):
    return FloppyError(
        f"the Hessian has {count} zero modes (eigenvalues below {threshold:.2e}) beyond the "
        "three translations: rattlers left in, or a floppy cluster; remove rattlers "
        "(granmpi pack --min-contacts 4) or use another packing")


def _dense(comm, H, nev, threshold):
    from .operators import to_dense

    dense = to_dense(H)
    values, vectors = np.linalg.eigh(dense)
    n_zero = int(np.sum(values < threshold))
    if n_zero > 3:
        raise _floppy(n_zero - 3, threshold)
    lo, hi = H.getOwnershipRange()
    return Modes(values[3:3 + nev].copy(), None, np.ascontiguousarray(vectors[lo:hi, 3:3 + nev].T),
                 "dense", dict(solver="LAPACK syevd (numpy.linalg.eigh)"))


def _configure(eps, method, nev, tol, max_it, threshold):
    from slepc4py import SLEPc

    st = eps.getST()
    ksp = st.getKSP()
    pc = ksp.getPC()
    if method in ("sinvert", "sinvert-cg"):
        eps.setType(SLEPc.EPS.Type.KRYLOVSCHUR)
        st.setType(SLEPc.ST.Type.SINVERT)
        eps.setTarget(-max(threshold, 1e-12) * 1e3)
        eps.setWhichEigenpairs(SLEPc.EPS.Which.TARGET_MAGNITUDE)
        if method == "sinvert":
            ksp.setType(PETSc.KSP.Type.PREONLY)
            pc.setType(PETSc.PC.Type.CHOLESKY)
            if PETSc.Sys.hasExternalPackage("mumps"):
                pc.setFactorSolverType("mumps")
        else:
            ksp.setType(PETSc.KSP.Type.CG)
            pc.setType(PETSc.PC.Type.GAMG)
            ksp.setTolerances(rtol=INNER_RTOL, atol=0.0, max_it=20_000)
    else:
        eps.setType(SLEPc.EPS.Type.LOBPCG if method == "lobpcg" else SLEPc.EPS.Type.GD)
        eps.setWhichEigenpairs(SLEPc.EPS.Which.SMALLEST_REAL)
        st.setType(SLEPc.ST.Type.PRECOND)
        ksp.setType(PETSc.KSP.Type.PREONLY)
        pc.setType(PETSc.PC.Type.GAMG)
    if method == "lobpcg":
        # a few guard vectors beyond nev: the block's last pairs converge slowly
        eps.setDimensions(nev + max(4, nev // 5))
    else:
        eps.setDimensions(nev)
    default_it = 20_000 if method in ("lobpcg", "davidson") else PETSc.DEFAULT
    eps.setTolerances(tol, max_it if max_it else default_it)


def _slepc(comm, H, nev, method, tol, max_it, threshold):
    from slepc4py import SLEPc

    from .operators import translation_vectors

    translations = translation_vectors(H)
    eps = SLEPc.EPS().create(comm)
    try:
        eps.setOperators(H)
        eps.setProblemType(SLEPc.EPS.ProblemType.HEP)
        eps.setOptionsPrefix(PREFIX)
        _configure(eps, method, nev, tol, max_it, threshold)
        eps.setDeflationSpace(translations)
        eps.setFromOptions()
        eps.solve()
        st = eps.getST()
        settings = dict(eps_type=eps.getType(), st_type=st.getType(),
                        ksp_type=st.getKSP().getType(), pc_type=st.getKSP().getPC().getType(),
                        tol=eps.getTolerances()[0], max_it=eps.getTolerances()[1],
                        iterations=eps.getIterationNumber(),
                        options=_prefixed_options())
        n_conv = eps.getConverged()
        vr = H.createVecRight()
        pairs = []
        for i in range(n_conv):
            lam = eps.getEigenpair(i, vr).real
            pairs.append((lam, vr.getArray().copy()))
        vr.destroy()
    finally:
        eps.destroy()
        for v in translations:
            v.destroy()
    pairs.sort(key=lambda p: p[0])
    values = np.array([p[0] for p in pairs])
    n_zero = int(np.sum(values < threshold))
    if n_zero:
        raise _floppy(n_zero, threshold)
    values = values[:nev]
    lo, hi = H.getOwnershipRange()
    vectors = np.array([p[1] for p in pairs[:nev]]).reshape(len(values), hi - lo)
    return Modes(values, None, vectors, method, settings)


def _prefixed_options():
    opts = PETSc.Options().getAll()
    return {k: v for k, v in opts.items() if k.startswith(PREFIX)}
