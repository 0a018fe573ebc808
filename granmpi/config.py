"""The configs of the packing, md and sample stages, generated from :data:`granmpi.params.SPEC`.

Each class is a frozen dataclass whose fields, order, defaults and checks
are its stage's parameters in the spec (:func:`granmpi.params.config`): a
config is checked field by field when it is made, whether by the command
line (:func:`granmpi.params.config_from_args`), a job file
(:func:`granmpi.params.config_from_job`) or a library call, with the same
messages. The methods here check only what involves several fields
(``check()``, which the stages call). ``ModesConfig`` is made the same way
in :mod:`granmpi.modes`.

No PETSc or MPI import: the command line and job files make configs before
PETSc starts.
"""

from .errors import InputError
from .params import config

__all__ = ["PackConfig", "MDConfig", "ExactConfig"]


@config
class PackConfig:
    """How to make (``n``, ``phi``, ``seed``) or import (``source``, ``box``, ``relax``) a
    packing, and the contact model."""

    def check(self):
        if self.source:
            if self.n is not None:
                raise InputError("-n and --from exclude each other: an import brings its own N")
        else:
            if self.n is None:
                raise InputError("give -n N (the number of spheres) or --from FILE")
            if self.box or self.relax:
                raise InputError("--box and --relax apply only to --from imports")
        return self


@config
class MDConfig:
    """Parameters of an md run; defaults are the paper's (units sigma, m, k).

    ``remove_mean_force`` None: remove the net random force where the
    translations are undamped; ``petsc_options``: the run's PETSc options as
    JSON text, recorded in its results.
    """

    def check(self):
        for name, needed in (("sample_every", True), ("sv_every", "sv" in self.observe),
                             ("psi_every", "psi" in self.observe)):
            value = getattr(self, name)
            if needed and value > self.steps:
                raise InputError(f"--{name.replace('_', '-')} must lie in [1, --steps = "
                                 f"{self.steps}], got {value}")
        if self.quench_every and self.dynamics != "nonlinear":
            raise InputError("--quench-every counts hops of the nonlinear run: it needs "
                             "--dynamics nonlinear")
        if self.quench_every > self.steps:
            raise InputError(f"--quench-every must lie in [0, --steps = {self.steps}], got "
                             f"{self.quench_every}")
        if self.model == "stokes" and self.eta_s == 0 or self.model == "normal" and \
                self.eta_n == 0 or self.model == "tangential" and self.eta_t == 0:
            raise InputError(f"the {self.model} model needs a positive damping coefficient")
        return self


@config
class ExactConfig:
    """Parameters of an exact-sampling run; defaults are the paper's.

    ``expected_sv``: all groups, the exact 'shells', the 'lowest' shell or
    'none'; ``hessian_model`` 'stressed': K with the prestress;
    ``petsc_options``: JSON text, recorded.
    """

    def check(self):
        return self
