"""The alignment order parameter Psi_i: how far each particle moves with its contacts.

``Psi_i = (1/N_i) sum_{j in contact with i} vhat_i . vhat_j`` (the paper's
eq. op_v), vhat = v / |v| and 0 for v = 0 (a zero velocity contributes 0;
Psi_i = 0 for a particle without contacts): 1 for a uniform motion, about 0
for random directions. It is a local, per-particle measure, where K_l and
S_v are global ones.

- :class:`PsiCalculator`: Psi_i of one velocity, one product with the
  contact Laplacian (collective);
- :class:`PsiObservable`: the protocol observable 'psi': the time average
  per particle, the histogram of the instantaneous values
  (:data:`PSI_HISTOGRAM_EDGES`) and the mean over particles as a series.
"""

import numpy as np

from ..operators import Destroyable, contact_laplacian
from ..parallel import exact_sum
from .protocol import Observable, local_entries
from .statistics import BlockAverage

__all__ = ["PsiCalculator", "PsiObservable", "PSI_HISTOGRAM_EDGES"]

# the distribution of the instantaneous Psi_i, which lies in [-1, 1]: counts in equal bins
PSI_HISTOGRAM_EDGES = np.linspace(-1.0, 1.0, 41)


class PsiCalculator(Destroyable):
    """Psi_i of this rank's particles: one product with the contact Laplacian L (collective).

    With vhat_i = v_i / |v_i| (0 for v_i = 0), ``Psi_i = (N_i |vhat_i|^2 -
    vhat_i . (L vhat)_i) / N_i`` (:func:`~granmpi.operators.contact_laplacian`);
    ``contact_counts`` (N_i) is read from L's diagonal. Destroy it (or use ``with``).
    """

    OWNED = ("_y", "_x", "laplacian")

    def __init__(self, packing):
        self.laplacian = contact_laplacian(packing)
        self._x, self._y = self.laplacian.createVecs()
        self.laplacian.getDiagonal(self._y)
        self.contact_counts = np.rint(self._y.getArray(readonly=True)[0::3]).astype(np.int64)

    def sample(self, v):
        """(n_own,) Psi_i; v a Vec in the layout of H (or this rank's 3 n_own entries)."""
        vi = local_entries(v).reshape(-1, 3)
        norm = np.sqrt((vi * vi).sum(axis=1))
        moving = norm > 0
        vhat = np.zeros_like(vi)
        vhat[moving] = vi[moving] / norm[moving, None]
        self._x.setArray(vhat.ravel())
        self.laplacian.mult(self._x, self._y)
        lv = self._y.getArray(readonly=True).reshape(-1, 3)
        count = self.contact_counts
        psi = np.zeros(len(vi))
        has = count > 0
        psi[has] = (count[has] * (vhat[has] * vhat[has]).sum(axis=1)
                    - (vhat[has] * lv[has]).sum(axis=1)) / count[has]
        return psi


class PsiObservable(Observable):
    """Psi_i (:class:`PsiCalculator`): its time average per particle, the histogram of the
    instantaneous values, and the mean over particles as a series."""

    name = "psi"
    ROWS = {"psi_sum": "particles"}

    def __init__(self, setup):
        p = setup.packing
        self.every, self.comm, self.n = setup.every[2], setup.comm, p.n
        self.align = PsiCalculator(p)
        self.psi_sum = np.zeros(len(p.positions))
        # every particle's instantaneous Psi_i at every Psi sample, counted (all ranks)
        self.hist = np.zeros(len(PSI_HISTOGRAM_EDGES) - 1, dtype=np.int64)
        self.blocks = {"psi_mean": BlockAverage(())}

    @property
    def count(self):
        """Psi samples so far."""
        return self.blocks["psi_mean"].count

    def sample(self, now):
        psi = self.align.sample(now.v)
        self.psi_sum += psi
        local = np.histogram(np.clip(psi, -1.0, 1.0), PSI_HISTOGRAM_EDGES)[0]
        self.hist += self.comm.allreduce(local.astype(np.int64))
        self.blocks["psi_mean"].add(np.array(float(exact_sum(self.comm, psi)[0]) / self.n))

    def state(self):
        data, rows = super().state()
        data["psi_hist"] = self.hist.copy()
        rows["psi_sum"] = self.psi_sum
        return data, rows

    def restore(self, data, rows):
        super().restore(data, rows)
        self.hist = np.asarray(data["psi_hist"], dtype=np.int64).copy()
        self.psi_sum = np.asarray(rows["psi_sum"], dtype=np.float64).copy()

    def result(self):
        r = self.blocks["psi_mean"].result()
        data = dict(psi_hist=self.hist.copy(), psi_hist_edges=PSI_HISTOGRAM_EDGES)
        attrs = dict(psi_mean=float(r["mean"]), psi_mean_err=float(r["err"]),
                     n_psi_samples=self.count)
        return data, attrs, dict(psi=(self.psi_sum / max(self.count, 1), self.n))

    def destroy(self):
        self.align.destroy()
