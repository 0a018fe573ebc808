"""The paper's predictions, and ours, in one place (units sigma, m, k).

For a mode l of H (stiffness lambda_l) damped by gamma_l (a mode of Gamma too
when Gamma commutes with H), ``m x'' + gamma x' + lambda x = f`` with white
noise ``<f(t) f(s)> = 2 B delta(t - s)`` has the stationary kinetic energy
``K = m <x'^2> / 2 = B / (2 gamma)``, whatever lambda. The models give
gamma_l = eta_s (Stokes), eta_n lambda_l / k (normal), or their sum (mixed).

Relaxation. The mode's amplitude decays as exp(-r t) with the slowest root
of ``m s^2 - gamma s + lambda = 0``: ``r = gamma / (2m)`` when underdamped,
``gamma / (2m) - sqrt(gamma^2 / (4 m^2) - lambda / m)`` when overdamped. Its
energy (a square) relaxes over ``tau = 1 / (2 r)``: ``m / gamma`` when
underdamped, which is ``m k / (eta_n lambda)`` in the normal model and
``m / eta_s`` in the Stokes model (the paper's times), and longer than that
for overdamped soft modes (``gamma / lambda`` when gamma^2 >> 4 m lambda).

DPD-VV bias. One DPD-VV step of one mode maps the state x_n = (u_n, v_n,
f_n), f_n the random force drawn at step n (used in the next step's first
half-kick), linearly to ``x_{n+1} = M x_n + b xi_{n+1}`` with xi a standard
normal number and ``f = sqrt(2 B / dt) xi``. Its stationary covariance solves
the discrete Lyapunov equation ``S = M S M^T + b b^T``; ``m S_vv / 2`` is the
K_l that a long DPD-VV run at that dt converges to, exactly.
"""

import math

import numpy as np

from .errors import InputError
from .params import ETA, default

__all__ = ["mode_damping", "kinetic_energy", "kinetic_energy_felt", "relaxation_time",
           "sv_stokes", "sv_low_q",
           "dpdvv_step_matrices", "dpdvv_covariance", "dpdvv_kinetic_energy"]

_B = default("B")  # the paper's noise strength, the spec's default


def mode_damping(model, eigenvalues, eta_s=ETA, eta_n=ETA, spring_constant=1.0):
    """gamma_l of each mode for the commuting models (stokes, normal, mixed)."""
    lam = np.asarray(eigenvalues, dtype=np.float64)
    if model == "stokes":
        return np.full_like(lam, eta_s)
    if model == "normal":
        return eta_n * lam / spring_constant
    if model == "mixed":
        return eta_s + eta_n * lam / spring_constant
    raise InputError(f"no per-mode damping for the {model!r} model: Gamma does not commute with H")


def kinetic_energy(model, eigenvalues, B=_B, eta_s=ETA, eta_n=ETA, spring_constant=1.0):
    """The stationary K_l = B / (2 gamma_l) of each mode (continuous time)."""
    return B / (2.0 * mode_damping(model, eigenvalues, eta_s, eta_n, spring_constant))


def kinetic_energy_felt(gammas, B=_B):
    """K_l = B / (2 gamma_l) with gamma_l = e_l^T Gamma e_l, the damping mode l feels.

    Exact when Gamma commutes with the operator of the dynamics (gamma_l is then its
    eigenvalue); for the stressed K under contact damping it is the law of isolated modes
    (couplings e_l^T Gamma e_m neglected), which the exact steady state tests.
    """
    return B / (2.0 * np.asarray(gammas, dtype=np.float64))


def relaxation_time(eigenvalues, gammas, mass=1.0):
    """Energy relaxation time 1 / (2 r) of each mode (see the module doc); inf if undamped."""
    lam = np.asarray(eigenvalues, dtype=np.float64)
    gam = np.broadcast_to(np.asarray(gammas, dtype=np.float64), lam.shape)
    half = gam / (2.0 * mass)
    disc = half * half - lam / mass
    rate = np.where(disc > 0, half - np.sqrt(np.maximum(disc, 0.0)), half)
    # the overdamped root loses digits when lambda << gamma^2 / m: use lambda / gamma there
    small = (disc > 0) & (lam * mass < 1e-6 * gam * gam)
    rate = np.where(small, lam / np.where(gam > 0, gam, 1.0), rate)
    with np.errstate(divide="ignore"):
        return np.where(rate > 0, 0.5 / rate, math.inf)


def sv_stokes(B=_B, mass=1.0, eta_s=ETA):
    """S_v(q) of the Stokes model: flat, 3 B / (m eta_s)."""
    return 3.0 * B / (mass * eta_s)


def sv_low_q(q, c_L, c_T, B=_B, mass=1.0, eta_n=ETA, spring_constant=1.0):
    """The paper's low-q S_v(q) of the normal model: B k / (m^2 eta_n q^2) (1/c_L^2 + 2/c_T^2)."""
    q = np.asarray(q, dtype=np.float64)
    return (B * spring_constant / (mass**2 * eta_n * q * q)
            * (1.0 / c_L**2 + 2.0 / c_T**2))


def dpdvv_step_matrices(lam, gamma, mass, dt, B):
    """(M, b) of one DPD-VV step of one mode, for the state (u, v, f) (see the module doc)."""
    h = dt / (2.0 * mass)
    a = math.sqrt(2.0 * B / dt)
    # first half-kick and drift: v' = v + h (f - lam u - gamma v), u1 = u + dt v'
    vp = np.array([-h * lam, 1.0 - h * gamma, h])
    u1 = np.array([1.0, 0.0, 0.0]) + dt * vp
    # second half-kick with the new force f1 = a xi: v1 = v' + h (f1 - lam u1 - gamma v')
    v1 = vp - h * lam * u1 - h * gamma * vp
    M = np.array([u1, v1, [0.0, 0.0, 0.0]])
    b = np.array([0.0, h * a, a])
    return M, b


def dpdvv_covariance(lam, gamma, mass, dt, B):
    """Stationary covariance (3 x 3) of (u, v, f) of one mode under DPD-VV."""
    import scipy.linalg

    M, b = dpdvv_step_matrices(lam, gamma, mass, dt, B)
    if np.max(np.abs(np.linalg.eigvals(M))) >= 1.0:
        raise InputError(f"DPD-VV is unstable for lambda = {lam:g}, gamma = {gamma:g}, "
                         f"dt = {dt:g}: no stationary state")
    return scipy.linalg.solve_discrete_lyapunov(M, np.outer(b, b))


def dpdvv_kinetic_energy(eigenvalues, gammas, mass, dt, B):
    """K_l = m <v^2> / 2 that DPD-VV at time step dt converges to, for each mode."""
    lam = np.atleast_1d(np.asarray(eigenvalues, dtype=np.float64))
    gam = np.broadcast_to(np.asarray(gammas, dtype=np.float64), lam.shape)
    return np.array([0.5 * mass * dpdvv_covariance(eig, g, mass, dt, B)[1, 1]
                     for eig, g in zip(lam, gam)])
