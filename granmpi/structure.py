"""Structural measures of a packing: the global Steinhardt bond order Q6."""

import numpy as np
from scipy.special import sph_harm

from .parallel import exact_sum

__all__ = ["q6_global"]


def q6_global(comm, bonds):
    """Global bond-orientational order Q6 over all bonds (rank-independent).

    ``bonds`` are this rank's bond vectors (each bond on exactly one rank).
    Q6 = sqrt(4 pi / 13 sum_m |<Y_6m>|^2), the average over every bond of the
    packing. An FCC crystal has Q6 = 0.575; a random packing of Nb bonds has
    Q6 of order Nb^(-1/2).
    """
    bonds = np.asarray(bonds, dtype=np.float64).reshape(-1, 3)
    r = np.sqrt((bonds * bonds).sum(axis=1))
    polar = np.arccos(np.clip(bonds[:, 2] / np.where(r > 0, r, 1.0), -1.0, 1.0))
    azimuth = np.arctan2(bonds[:, 1], bonds[:, 0])
    cols = [np.ones(len(bonds))]
    for m in range(7):
        y = sph_harm(m, 6, azimuth, polar)
        cols += [y.real, y.imag]
    sums = exact_sum(comm, np.stack(cols, axis=1))
    n_bonds = sums[0]
    if n_bonds == 0:
        return float("nan")
    mean = sums[1:].reshape(7, 2) / n_bonds
    power = mean[:, 0] ** 2 + mean[:, 1] ** 2
    total = power[0] + 2.0 * power[1:].sum()  # m < 0 mirror m > 0
    return float(np.sqrt(4.0 * np.pi / 13.0 * total))
