"""Elastic moduli and sound speeds of the contact network: the unstressed H's moduli from
symmetric strains, H's or the stressed K's sound speeds from the wave tensor.

For a homogeneous strain eps (symmetric 3x3) every contact c = (i, j) of
length r_c and normal n_c is stretched affinely by ``b_c = r_c n_c . eps . n_c``.
With particle displacements u the energy of the unstressed network is
``E(u) = k/2 |A u + b|^2`` (A the compatibility matrix, H = k A^T A). The
affine (Born) energy is ``k/2 |b|^2``; relaxing the particles (Lemaitre and
Maloney, J. Stat. Phys. 123, 415, 2006) lowers it by ``1/2 Xi . H^+ Xi`` with
``Xi = k A^T b``, found with one CG solve on the singular but consistent system
``H x = Xi`` (translation null space attached, GAMG preconditioner).

The bulk modulus comes from eps = I/3 (``E/V = K (tr eps)^2 / 2``); the shear
modulus is the average over the five orthonormal traceless strains (three
simple and two pure shears, each with ``eps : eps = 1/2``, ``E/V = G eps:eps``).
That average is the trace of the elastic tensor on the deviatoric subspace,
so it does not depend on the orientation of the strain axes. Sound speeds:
``c_T = sqrt(G/rho)``, ``c_L = sqrt((K + 4G/3)/rho)`` with ``rho = N m / V``.

Sound speeds of any Hessian (:func:`wave_speeds`). The stressed K (blocks
``K_c = k n n^T - (f_c / r_c)(I - n n^T)``, ``f_c = k (sigma - r_c)``) is not
rotation invariant: its quadratic form depends on the whole displacement
gradient F (3 x 3, ``F_ij = du_i / dx_j``), not on sym(F) alone, so it is
probed with F, not with symmetric strains. Under the homogeneous gradient F
the contact c = (i, j) with separation ``r_c n_c = x_i - x_j`` (minimum image)
gets the relative displacement ``d_c = r_c F n_c`` and, with particle
displacements u, the energy is ``E(u) = 1/2 sum_c (u_i - u_j + d_c)^T K_c
(u_i - u_j + d_c)``: the affine energy ``1/2 sum_c d_c^T K_c d_c`` plus
``u . Xi + 1/2 u^T K u`` with the force field ``Xi_i = sum_c (+-) K_c d_c``
(+ on i, - on j). Relaxing u (the minimum, on the complement of the
translations, where K is positive definite at force balance) lowers the
energy by ``1/2 Xi^T K^+ Xi``. Over the basis ``F = e_a e_b^T`` (a the
displacement component, b the gradient direction) this is a 9 x 9 form,
``E(F) / V = 1/2 A_{ab,cd} F_ab F_cd``, ``A = (W_affine - M) / V`` with
``W_affine[ab, cd] = sum_c r_c^2 n_b n_d (K_c)_ac`` and ``M[ab, cd] = Xi_ab .
K^+ Xi_cd`` (nine CG solves x_ab = K^+ Xi_ab; M is taken as ``Xi_ab . x_cd +
Xi_cd . x_ab - x_ab . K x_cd``, symmetric and with an error quadratic in the
solves' errors). K's 9 x 9 form is not positive semi-definite: a rigid
rotation W relaxes nothing (its force field is W times the net force, zero)
and costs the prestress term ``V W_ab W_ad sigma_bd``, negative for the
repulsive (compressive) virial stress; the acoustic tensor below, of the
rank-one gradients ``e q^T``, is positive definite.

A plane wave ``u = e exp(i q.x)`` of long wavelength has
``rho omega^2 = q^2 e^T Q(q^) e`` with the acoustic (wave) tensor
``Q_ac(q^) = A_{ab,cd} q^_b q^_d``. Its isotropic part, the average over the
directions q^ of the unit sphere, defines the sound speeds: the longitudinal
``rho c_L^2 = <q^_a q^_b q^_c q^_d> A_{ab,cd}`` and, since ``tr Q`` is the sum
of one longitudinal and two transverse branches, ``rho (c_L^2 + 2 c_T^2) =
<tr Q> = <q^_b q^_d> A_{ab,ad}``. With ``<q^_b q^_d> = delta_bd / 3`` and
``<q^_a q^_b q^_c q^_d> = (delta_ab delta_cd + delta_ac delta_bd + delta_ad
delta_bc) / 15``:

- ``rho c_L^2 = (A_{aa,cc} + A_{ab,ab} + A_{ab,ba}) / 15`` (sums over repeated
  letters),
- ``rho (c_L^2 + 2 c_T^2) = A_{ab,ab} / 3``, so
  ``rho c_T^2 = (A_{ab,ab} / 3 - rho c_L^2) / 2``.

For the unstressed H, A is the elastic tensor C (A depends on sym(F) only, so
``A_{ab,ba} = A_{ab,ab} = C_abab``), and these are ``(C_aacc + 2 C_abab) / 15
= K + 4G/3`` and ``(3 C_abab - C_aacc) / 30 = G`` with the bulk modulus ``K =
C_aacc / 9`` of eps = I/3 and the shear modulus G of the five-strain average
above (the trace of C on the deviatoric subspace over 10, ``(C_abab -
C_aacc / 3) / 10``): :func:`wave_speeds` of H gives the c_L and c_T of
:func:`elastic_moduli` (to the CG tolerance).
"""

import numpy as np

from .errors import ConvergenceError
from .operators import (cg_solver, compatibility_matrix, contact_geometry, incidences,
                        prestress_stiffness)
from .parallel import exact_sum

__all__ = ["shear_strains", "BULK_STRAIN", "strain_energies", "elastic_moduli", "wave_tensor",
           "isotropic_wave_moduli", "wave_speeds", "STRESSED_ELASTIC"]

BULK_STRAIN = np.eye(3) / 3.0
PREFIX = "granmpi_moduli_"


def shear_strains(rotation=None):
    """Five orthonormal traceless strains (eps:eps = 1/2), optionally rotated."""
    e = np.eye(3)
    out = [0.5 * (np.outer(e[a], e[b]) + np.outer(e[b], e[a])) for a, b in ((0, 1), (0, 2), (1, 2))]
    out.append(0.5 * np.diag([1.0, -1.0, 0.0]))
    out.append(np.diag([1.0, 1.0, -2.0]) / (2.0 * np.sqrt(3.0)))
    if rotation is not None:
        out = [rotation @ s @ rotation.T for s in out]
    return out


def strain_energies(packing, hessian, strains, rtol=1e-10):
    """Affine and relaxed energies of the network under each strain (collective).

    Returns (affine, relaxed, iterations): arrays over ``strains``.
    """
    k = packing.attrs["spring_constant"]
    _, _, n, r = contact_geometry(packing)
    A = compatibility_matrix(packing)
    ksp = cg_solver(hessian, PREFIX, rtol, max_it=10_000)
    b, xi = A.createVecs()  # b: contacts (columns of A^T), xi: particles
    b, xi = xi, b
    x = hessian.createVecRight()
    affine, relaxed, its = [], [], []
    comm = packing.comm
    try:
        for eps in strains:
            stretch = r * np.einsum("ca,ab,cb->c", n, eps, n)
            b.setArray(stretch)
            A.multTranspose(b, xi)
            xi.scale(k)
            x.set(0.0)
            ksp.solve(xi, x)
            if ksp.getConvergedReason() <= 0:
                raise ConvergenceError(
                    f"the non-affine CG solve did not converge (reason {ksp.getConvergedReason()}, "
                    f"{ksp.getIterationNumber()} iterations, rtol {rtol:g}); try "
                    f"-{PREFIX}pc_type hypre or a looser rtol")
            e_aff = 0.5 * k * exact_sum(comm, stretch * stretch)[0]
            affine.append(e_aff)
            relaxed.append(e_aff - 0.5 * xi.dot(x))
            its.append(ksp.getIterationNumber())
    finally:
        for obj in (ksp, A, b, xi, x):
            obj.destroy()
    return np.array(affine), np.array(relaxed), np.array(its)


def elastic_moduli(packing, hessian, rtol=1e-10):
    """Bulk and shear moduli, their affine parts, and the sound speeds (collective)."""
    volume = float(np.prod(packing.box))
    strains = [BULK_STRAIN] + shear_strains()
    affine, relaxed, its = strain_energies(packing, hessian, strains, rtol)
    moduli = 2.0 * relaxed / volume  # K: (tr eps)^2 = 1; G: eps:eps = 1/2
    born = 2.0 * affine / volume
    density = packing.n * packing.attrs["mass"] / volume
    K, G = moduli[0], moduli[1:].mean()
    return dict(
        bulk_modulus=float(K), shear_modulus=float(G),
        bulk_modulus_affine=float(born[0]), shear_modulus_affine=float(born[1:].mean()),
        shear_components=moduli[1:].copy(),
        c_T=float(np.sqrt(G / density)), c_L=float(np.sqrt((K + 4.0 * G / 3.0) / density)),
        density=float(density), cg_rtol=float(rtol), cg_iterations=its,
    )


WAVE_PREFIX = "granmpi_wave_"
# the keys of wave_speeds that the modes stage writes to /elastic (suffixed _stressed) for K
STRESSED_ELASTIC = ("c_L", "c_T", "rho_c_L2", "rho_c_T2", "cg_rtol", "cg_iterations")


def _contact_blocks(packing):
    """This rank's incidences (p, the owned particle, sorted by (p, q)): the unit
    vectors n' = (x_p - x_q) / r, the distances r and the blocks K_c of the stressed
    Hessian's form, ``k n n^T - k (sigma - r) / r (I - n n^T)`` (collective)."""
    k, sigma = packing.attrs["spring_constant"], packing.attrs["diameter"]
    p, q, n, r = incidences(packing)
    n = np.where((p < q)[:, None], n, -n)  # n is (x_i - x_j) / r with i < j
    nn = n[:, :, None] * n[:, None, :]
    return p, q, n, r, nn, k, sigma


def wave_tensor(packing, hessian, rtol=1e-10, max_it=50_000):
    """The 9 x 9 affine and relaxed forms ``W[ab, cd]`` of the displacement gradients
    ``F = e_a e_b^T`` under ``hessian`` (H or the stressed K; see the module doc), with
    ``E(F) = 1/2 F . W F`` summed over the box (collective).

    Which form is used follows the matrix's ``granmpi_stressed`` attribute (set by
    :func:`~granmpi.operators.assemble_hessian`). Returns (affine, relaxed,
    iterations), iterations the nine CG solves'. Raises ConvergenceError if a
    solve does not converge.
    """
    stressed = bool(hessian.getAttr("granmpi_stressed"))
    p, q, n, r, nn, k, sigma = _contact_blocks(packing)
    transverse = prestress_stiffness(r, k, sigma) if stressed else np.zeros_like(r)
    blocks = k * nn + transverse[:, None, None] * (np.eye(3) - nn)
    # K_c d_c for F = e_a e_b^T, d_c = r n'_b e_a: r n'_b (K_c)[:, a], per incidence (m, 3, a, b)
    force = r[:, None, None, None] * blocks[:, :, :, None] * n[:, None, None, :]
    lo, n_own = packing.offset, len(packing.positions)
    xi_rows = np.zeros((n_own, 3, 3, 3))
    np.add.at(xi_rows, p - lo, force)  # sequential, in partner order: rank independent
    xi_rows = xi_rows.reshape(3 * n_own, 9)
    del force
    once = p < q  # each contact once, on the rank of its first particle
    # W_affine[ab, cd] = sum_c r^2 n_b n_d (K_c)_ac
    terms = (r[once, None, None, None, None] ** 2 * blocks[once][:, :, None, :, None]
             * n[once][:, None, :, None, None] * n[once][:, None, None, None, :])
    affine = exact_sum(packing.comm, terms.reshape(-1, 81)).reshape(9, 9)
    del terms
    ksp = cg_solver(hessian, WAVE_PREFIX, rtol, max_it=max_it)
    xs, xis, its = [], [], []
    kx = hessian.createVecRight()
    try:
        for col in range(9):
            xi = hessian.createVecRight()
            xi.setArray(np.ascontiguousarray(xi_rows[:, col]))
            x = hessian.createVecRight()
            xis.append(xi)
            xs.append(x)
            x.set(0.0)
            ksp.solve(xi, x)
            reason = ksp.getConvergedReason()
            if reason <= 0:
                raise ConvergenceError(
                    f"the non-affine CG solve on the {'stressed ' if stressed else ''}Hessian "
                    f"for F = e_{col // 3} e_{col % 3}^T did not converge (reason {reason}, "
                    f"{ksp.getIterationNumber()} iterations, rtol {rtol:g}, max_it {max_it}); "
                    f"try -{WAVE_PREFIX}pc_type hypre, a larger max_it or a looser rtol "
                    "(a negative eigenvalue of K, away from force balance, also stops CG)")
            its.append(ksp.getIterationNumber())
        relaxation = np.zeros((9, 9))
        for a in range(9):
            hessian.mult(xs[a], kx)
            for b in range(a, 9):
                value = xis[a].dot(xs[b]) + xis[b].dot(xs[a]) - kx.dot(xs[b])
                relaxation[a, b] = relaxation[b, a] = value
    finally:
        for obj in [ksp, kx] + xs + xis:
            obj.destroy()
    return affine, affine - relaxation, np.array(its)


def isotropic_wave_moduli(form):
    """(rho c_L^2, rho c_T^2) of a 9 x 9 wave form ``A[ab, cd]`` per volume: the
    directional averages of the module doc, ``(A_aacc + A_abab + A_abba) / 15`` and
    ``(A_abab / 3 - rho c_L^2) / 2``."""
    A = np.asarray(form, dtype=np.float64).reshape(3, 3, 3, 3)
    trace = np.einsum("abab->", A)
    longitudinal = (np.einsum("aacc->", A) + trace + np.einsum("abba->", A)) / 15.0
    return float(longitudinal), float((trace / 3.0 - longitudinal) / 2.0)


def wave_speeds(packing, hessian, rtol=1e-10, max_it=50_000):
    """Isotropic sound speeds of ``hessian`` (H or the stressed K) from its relaxed wave
    tensor (module doc; collective).

    dict(c_L, c_T, rho_c_L2, rho_c_T2 (rho c^2), rho_c_L2_affine, rho_c_T2_affine,
    density, wave_tensor (9 x 9 relaxed A per volume), cg_rtol, cg_iterations (9,),
    stressed).
    """
    volume = float(np.prod(packing.box))
    affine, relaxed, its = wave_tensor(packing, hessian, rtol, max_it)
    density = packing.n * packing.attrs["mass"] / volume
    long_, trans = isotropic_wave_moduli(relaxed / volume)
    long_aff, trans_aff = isotropic_wave_moduli(affine / volume)
    if long_ <= 0 or trans <= 0:
        raise ConvergenceError(
            f"the relaxed wave tensor has rho c_L^2 = {long_:.6g}, rho c_T^2 = {trans:.6g}: "
            "not positive (the network is not rigid under this Hessian)")
    return dict(
        c_L=float(np.sqrt(long_ / density)), c_T=float(np.sqrt(trans / density)),
        rho_c_L2=long_, rho_c_T2=trans, rho_c_L2_affine=long_aff, rho_c_T2_affine=trans_aff,
        density=float(density), wave_tensor=relaxed / volume, cg_rtol=float(rtol),
        cg_iterations=its, stressed=bool(hessian.getAttr("granmpi_stressed")),
    )
