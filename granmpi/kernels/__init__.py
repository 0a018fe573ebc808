"""The compiled inner loops, each with a numpy twin, by what they compute.

- :mod:`~granmpi.kernels.pairs`: Verlet pair lists through cells, image shifts;
- :mod:`~granmpi.kernels.incidence`: the own rows of D^T, the halo's sends;
- :mod:`~granmpi.kernels.forces`: harmonic pair forces (fused and three-pass);
- :mod:`~granmpi.kernels.fire`: FIRE's per-particle sums and move;
- :mod:`~granmpi.kernels.reductions`: column maxima, exact integer sums;
- :mod:`~granmpi.kernels.hessian`: rows of the matrix-free contact Hessian;
- :mod:`~granmpi.kernels.nonlinear`: eq. 1's contact forces, dashpots and kicks;
- :mod:`~granmpi.kernels.noise`: the random force's Box-Muller transform.

Every kernel follows one convention (:mod:`~granmpi.kernels.registry`): a loop
compiled with numba and a numpy twin of the same arguments, registered in
:data:`KERNELS` with whether the two agree bit for bit; ``GRANMPI_JIT=0`` runs
every twin (:func:`numba_enabled` says which run). A packing is bitwise the
same with or without numba, and on any number of ranks.
"""

from .fire import fire_move, fire_terms, fire_terms_max
from .forces import THREE_PASS_MAX_PAIRS, pair_forces, pair_scratch, separations
from .hessian import contact_product
from .incidence import halo_sends, incidence_csr
from .noise import box_muller
from .nonlinear import ActivePairs, contact_forces, kick, kick_drift, recorded_forces
from .pairs import image_shifts, pair_list
from .reductions import column_absmax, scaled_int_sum
from .registry import KERNELS, Kernel, compiled, kernel, numba_enabled, numpy_twins

__all__ = ["KERNELS", "Kernel", "kernel", "compiled", "numba_enabled", "numpy_twins",
           "pair_list", "image_shifts", "incidence_csr", "halo_sends", "separations",
           "pair_forces", "pair_scratch", "THREE_PASS_MAX_PAIRS", "fire_terms",
           "fire_terms_max", "fire_move", "column_absmax", "scaled_int_sum",
           "contact_product", "ActivePairs", "contact_forces", "recorded_forces", "kick",
           "kick_drift", "box_muller"]
