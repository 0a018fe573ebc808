"""Independent dense references shared by the tests: contacts by brute force over all
pairs of the gathered positions, dense operators from their contact blocks, and the
five DPD-VV steps written out with dense matrices."""

import numpy as np

from granmpi.noise import normal_forces


def brute_force_contacts(x, box, sigma):
    """Every overlapping pair of the positions ``x`` in the periodic ``box``:
    (i, j, unit normals n, distances r, n n^T per pair)."""
    d = x[:, None, :] - x[None, :, :]
    d -= box * np.rint(d / box)
    r = np.sqrt((d * d).sum(-1))
    i, j = np.nonzero(np.triu(r < sigma, 1))
    r = r[i, j]
    n = d[i, j] / r[:, None]
    return i, j, n, r, n[:, :, None] * n[:, None, :]


def dense_operator(n, i, j, blocks):
    """Dense 3N x 3N operator with off-diagonal blocks ``blocks`` (X_ij = X_ji^T) and the
    diagonal X_ii = -sum_j X_ij, so that every row sums to 0."""
    m = np.zeros((n, 3, n, 3))
    m[i, :, j, :] = blocks
    m[j, :, i, :] = blocks.transpose(0, 2, 1)
    diag = np.zeros((n, 3, 3))
    np.subtract.at(diag, i, blocks)
    np.subtract.at(diag, j, blocks.transpose(0, 2, 1))
    m[np.arange(n), :, np.arange(n), :] = diag
    return m.reshape(3 * n, 3 * n)


def dpdvv_reference(stiffness, gamma, u, v, n_steps, dt, mass, B, seed, remove_mean):
    """``n_steps`` DPD-VV steps of m u'' + gamma u' + stiffness u = F^R, dense: the five
    steps of granmpi.dynamics.integrator, with the random forces of granmpi.noise (mean removed when
    ``remove_mean``). Returns (u, v)."""
    n = len(stiffness) // 3
    amplitude, h = np.sqrt(2 * B / dt), dt / (2 * mass)

    def random_force(j):
        z = normal_forces(seed, j, np.arange(n))
        if remove_mean:
            z = z - z.mean(axis=0)
        return amplitude * z.ravel()

    f_c, f_d, f_r = -stiffness @ u, -gamma @ v, random_force(0)
    for step in range(n_steps):
        v = v + h * (f_c + f_d + f_r)                       # 1
        u = u + dt * v                                      # 2
        f_c, f_r, f_d = -stiffness @ u, random_force(step + 1), -gamma @ v  # 3
        v = v + h * (f_c + f_d + f_r)                       # 4
        f_d = -gamma @ v                                    # 5
    return u, v
