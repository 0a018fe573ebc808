"""The SLEPc methods: ``sinvert``, ``sinvert-cg``, ``lobpcg`` and ``davidson``.

``sinvert`` is SLEPc's Krylov-Schur on (H - sigma I)^-1 with a sparse Cholesky
factor (CHOLMOD on one rank, MUMPS on several), one solve at a time: ``auto``'s
choice between the sizes where granmpi's block methods pay and those where a
factor no longer fits (unchecked: a crystal there needs ``sinvert-checked`` by
name). ``sinvert-cg`` replaces the factor by CG preconditioned by GAMG (whose
default near-null space for block size 3 is the three translations) to a
relative residual of ``INNER_RTOL``: memory linear in N, ``auto``'s choice
beyond that. ``lobpcg`` and ``davidson`` are SLEPc's LOBPCG and generalised
Davidson preconditioned by GAMG (memory linear in N), by name only.

Every SLEPc object carries the options prefix ``granmpi_``, and
``setFromOptions`` comes last, so ``-granmpi_eps_type``, ``-granmpi_st_type``,
``-granmpi_st_ksp_type``, ``-granmpi_st_pc_type`` or ``-granmpi_eps_tol`` on the
command line override the defaults set in :func:`configure_eps`. The
translations are deflated (SLEPc keeps its search space orthogonal to them).
"""

import numpy as np
from petsc4py import PETSc
from slepc4py import SLEPc

from ..operators import translation_vectors
from .constants import INNER_RTOL, PREFIX, SINVERT_METHODS
from .estimate import IterationEstimate
from .result import Modes, prefixed_options, refuse_zero_modes
from .shift_invert import factor_package, shift_target

__all__ = ["configure_eps", "slepc_modes"]


def configure_eps(eps, method, nev, tol, max_it, threshold):
    """Set the SLEPc ``eps`` (operators given) up for ``method``, before ``setFromOptions``."""
    st = eps.getST()
    ksp = st.getKSP()
    pc = ksp.getPC()
    if method in SINVERT_METHODS:
        eps.setType(SLEPc.EPS.Type.KRYLOVSCHUR)
        st.setType(SLEPc.ST.Type.SINVERT)
        eps.setTarget(shift_target(threshold))
        eps.setWhichEigenpairs(SLEPc.EPS.Which.TARGET_MAGNITUDE)
        if method != "sinvert-cg":
            ksp.setType(PETSc.KSP.Type.PREONLY)
            pc.setType(PETSc.PC.Type.CHOLESKY)
            pc.setFactorSolverType(factor_package(eps.getComm().tompi4py()))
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


def slepc_modes(comm, H, nev, method, tol, max_it, threshold, logger=None):
    """The nev lowest pairs of H by SLEPc's EPS for ``method``, the translations deflated."""
    translations = translation_vectors(H)
    eps = SLEPc.EPS().create(comm)
    try:
        eps.setOperators(H)
        eps.setProblemType(SLEPc.EPS.ProblemType.HEP)
        eps.setOptionsPrefix(PREFIX)
        configure_eps(eps, method, nev, tol, max_it, threshold)
        eps.setDeflationSpace(translations)
        eps.setFromOptions()
        if logger:  # the set-up (factorisation) timed apart; solve() would do it first
            timer = IterationEstimate(comm, logger, method, eps.getTolerances()[1])
            timer.setup()
            eps.setUp()
            timer.ready()
            timer.iteration(0)
            eps.setMonitor(lambda eps, its, *_: timer.iteration(its))
        eps.solve()
        st = eps.getST()
        settings = dict(eps_type=eps.getType(), st_type=st.getType(),
                        ksp_type=st.getKSP().getType(), pc_type=st.getKSP().getPC().getType(),
                        tol=eps.getTolerances()[0], max_it=eps.getTolerances()[1],
                        iterations=eps.getIterationNumber(),
                        options=prefixed_options())
        n_conv = eps.getConverged()
        vr = H.createVecRight()
        pairs = []
        for i in range(n_conv):
            lam = eps.getEigenpair(i, vr).real
            pairs.append((lam, vr.getArray().copy()))
        vr.destroy()
        pairs.sort(key=lambda p: p[0])
        values = np.array([p[0] for p in pairs])
        refuse_zero_modes(values, threshold)
        values = values[:nev]
        lo, hi = H.getOwnershipRange()
        vectors = np.array([p[1] for p in pairs[:nev]]).reshape(len(values), hi - lo)
    finally:
        eps.destroy()
        for v in translations:
            v.destroy()
    return Modes(values, None, vectors, method, settings)
