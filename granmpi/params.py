"""Every parameter of granmpi, once: the source of configs, options, job files and docs.

:data:`SPEC` lists each parameter with its type, default, help, the stages
(``pack``, ``modes``, ``md``, ``sample``, ``consolidate``) whose command-line
option it is, its
flag, its key in job files and what values it may take. From it come the
stage configs (:func:`config`: ``PackConfig``, ``MDConfig``, ``ExactConfig``
in :mod:`granmpi.config`, ``ModesConfig``), checked field by field
(:func:`check_value`) whenever one is made, the same way from the command
line (:func:`config_from_args`), a job (:func:`config_from_job`) or a library
call; the argparse options of each subcommand (:func:`add_options`); the
defaults and validation of job files (:func:`job_defaults`,
:func:`parse_job_tables`); the library's default arguments (:func:`default`);
``granmpi run --print-defaults`` (:func:`defaults_toml`) and the table of
``docs/jobs.md`` (``python -m granmpi.params docs/jobs.md`` rewrites it).

No PETSc or MPI import here: the command line builds its parser from this
module before PETSc has seen its options. The paper's damping, the damping
model names, the exit statuses and the checkpoint file name are defined here
and only here.
"""

import dataclasses
import difflib
import json
import math
import numbers
import os
import sys

from .errors import InputError

__all__ = ["ETA", "MODELS", "OBSERVABLES", "MODE_METHODS", "HESSIANS", "HESSIAN_MODELS",
           "DYNAMICS", "EXPECTED_SV", "EXPECTED_SV_DEFAULT", "EXIT_OK", "EXIT_INPUT",
           "EXIT_INTERRUPTED", "Param", "SPEC", "SECTIONS", "config", "default", "check_value",
           "check_fields",
           "add_options", "config_from_args", "config_from_job", "job_defaults",
           "parse_job_tables", "defaults_toml", "job_toml",
           "toml_value", "docs_table", "checkpoint_path", "snapshot_path", "petsc_options_json",
           "suggest"]

# ---------------------------------------------------------------- single sources

ETA = 0.158  # the paper's damping coefficients eta_s = eta_n (and eta_t here), sqrt(m k)
MODELS = ("stokes", "normal", "mixed", "tangential")  # damping models
OBSERVABLES = ("modes", "energy", "sv", "psi")
MODE_METHODS = ("auto", "chebyshev", "sinvert", "sinvert-checked", "sinvert-cg", "sinvert-block",
                "lobpcg-amg", "lobpcg", "davidson", "dense")
# the lines of --method auto (granmpi.modes.default_method; measured in docs/benchmarks): dense
# up to DENSE_AUTO dofs, chebyshev for nev <= 3N / CHEBYSHEV_AUTO_DOFS, sinvert-checked up
# to BLOCK_AUTO dofs, sinvert up to SINVERT_AUTO, then sinvert-cg
DENSE_AUTO, CHEBYSHEV_AUTO_DOFS, BLOCK_AUTO, SINVERT_AUTO = 3000, 600, 200_000, 600_000
DENSE_LIMIT = 30000  # dofs: the dense eigensolver's limit (granmpi.operators.to_dense)
# "contacts": products with H straight from the contacts (matrix-free); "assembled": PETSc aij
HESSIANS = ("contacts", "assembled")
# the paper's unstressed H (d phi/dr = 0), or the full Hessian with the prestress term
HESSIAN_MODELS = ("unstressed", "stressed")
STRESSED_METHODS = ("auto", "dense", "reduced")  # granmpi sample --stressed-method
DYNAMICS = ("linear", "nonlinear")  # m u'' + Gamma u' + H u = F^R, or eq. 1 itself
EXPECTED_SV = ("all", "shells", "lowest", "none")
EXPECTED_SV_DEFAULT = "lowest"  # 6 CG solves per wave vector: every group is opt-in

EXIT_OK = 0
EXIT_INPUT = 2        # a problem the user can fix (one line on standard error names it)
EXIT_INTERRUPTED = 3  # a stage stopped by SIGTERM/SIGUSR1 after writing its checkpoint
# (1: an unexpected failure on some rank, which aborts every rank: granmpi.parallel)

NOISE_SEED_OFFSET = 1_000_003  # a job's noise seed: its seed plus this (not the packing's stream)


def checkpoint_path(path, model, kind="md"):
    """The checkpoint of the ``kind`` ('md', 'nonlinear', 'exact') run of ``model`` on ``path``."""
    return f"{os.path.splitext(path)[0]}.{model}-{kind}.ckpt.h5"


def snapshot_path(path, model, kind="md"):
    return f"{os.path.splitext(path)[0]}.{model}-{kind}.snapshots.h5"


# ---------------------------------------------------------------- the spec

_SAME = object()


@dataclasses.dataclass(frozen=True)
class Param:
    """One parameter.

    ``stages``: the subcommands whose option it is (and, with ``field``, whose
    config dataclass has it); ``flag``: the option ('' derives ``--name-with-
    dashes``; no leading dash: a positional; None: not on the command line);
    ``toml``: 'section.key' in job files (None: not there); ``job_default``: a
    job file's default where it differs from the command line's; ``choices``
    and ``check`` (predicate, what it means): what a value may be, checked
    (:func:`check_value`) wherever a config is made and in job files;
    ``cli``: extra argparse arguments.
    """

    name: str
    type: object
    default: object
    help: str
    stages: tuple = ()
    flag: str = ""
    toml: str = None
    choices: tuple = None
    job_default: object = _SAME
    field: bool = True
    check: object = None
    cli: dict = dataclasses.field(default_factory=dict)
    shown: str = None  # the default as the command-line help shows it

    @property
    def option(self):
        return self.flag if self.flag else "--" + self.name.replace("_", "-")

    @property
    def toml_default(self):
        value = self.default if self.job_default is _SAME else self.job_default
        return list(value) if isinstance(value, tuple) else value


_POS = (lambda v: v > 0, "positive")
_NONNEG = (lambda v: v >= 0, "non-negative")
_UNIT = (lambda v: 0 < v < 1, "between 0 and 1")
_PM = ("pack", "modes")
_DYN = ("md", "sample")
_FILE_HELP = "a granmpi packing file"

SECTIONS = ("job", "packing", "modes", "physics", "observe", "md", "exact")

SPEC = (
    # -- [job]: one sample, one file
    Param("output", str, "sample_N{n}_s{seed}.h5",
          "output file; {n} and {seed} are replaced (one file per sample)", toml="job.output"),
    Param("job_seed", int, 0, "sample seed: the packing's and (offset) the noise's",
          toml="job.seed", check=_NONNEG),
    # -- granmpi pack / [packing]
    Param("n", int, None, "number of spheres before rattler removal", ("pack",), flag="-n",
          toml="packing.n", job_default=2000, check=(lambda v: v >= 2, "at least 2")),
    Param("phi", float, 0.74, "volume fraction", ("pack",), toml="packing.phi", check=_UNIT),
    Param("seed", int, 0, "random seed of the positions", ("pack",), check=_NONNEG),
    Param("source", str, "",
          "import positions from an extended XYZ (.xyz, .extxyz), a LAMMPS data file (.data, "
          ".lmp, data.*) or a .npy array (with box) instead", ("pack",), flag="--from",
          toml="packing.from", cli=dict(metavar="FILE")),
    Param("box", tuple, (), "box side (one value: a cube) or three sides, sigma, for a .npy "
          "import", ("pack",), toml="packing.box", cli=dict(nargs="+", metavar="L", type=float)),
    Param("ftol", float, 1e-13, "largest residual force on any particle, k sigma", ("pack",),
          toml="packing.ftol", check=_POS),
    Param("min_contacts", int, 4, "rattler threshold: particles with fewer contacts are "
          "removed", ("pack",), toml="packing.min_contacts", check=_NONNEG),
    Param("max_iter", int, 1_000_000, "most FIRE iterations per minimisation", ("pack",),
          check=_POS, shown="1e6"),
    Param("diameter", float, 1.0, "sphere diameter sigma", ("pack",), check=_POS),
    Param("mass", float, 1.0, "sphere mass m", ("pack",), check=_POS),
    Param("spring_constant", float, 1.0, "contact stiffness k", ("pack",), check=_POS),
    Param("relax", bool, False, "minimise an imported configuration before removing "
          "rattlers", ("pack",)),
    Param("output", str, None, "output HDF5 file", ("pack",), flag="-o", field=False,
          cli=dict(required=True, dest="output")),
    Param("force", bool, False, "overwrite an existing output file", ("pack",), field=False),
    # -- granmpi modes / [modes]
    Param("file", str, None, f"{_FILE_HELP} (updated in place, atomically)", ("modes",),
          flag="file", field=False),
    Param("nev", int, 20, "lowest non-zero modes to compute (when needed); `0`: every mode "
          f"(dense LAPACK, 3N <= {DENSE_LIMIT}), for Fig. 1", ("modes",), toml="modes.nev",
          job_default=30, check=_NONNEG,
          cli=dict(help="number of eigenpairs, or 'all' with --method dense (default 20)")),
    Param("method", str, "auto", f"eigensolver; auto: dense for 3N <= {DENSE_AUTO}, then "
          "chebyshev (granmpi's block Krylov-Schur on a Chebyshev filter of H, products only) "
          f"for nev <= 3N / {CHEBYSHEV_AUTO_DOFS}, else up to 3N = {BLOCK_AUTO} "
          "sinvert-checked (the same block Krylov-Schur on (H - sigma I)^-1, then a check for "
          "missed copies of degenerate eigenvalues that falls back to sinvert-block), sinvert "
          f"up to {SINVERT_AUTO}, then sinvert-cg", ("modes",),
          toml="modes.method", choices=MODE_METHODS),
    Param("tol", float, None, "relative tolerance: for chebyshev, sinvert-block, lobpcg-amg "
          "and sinvert-checked the largest ||H e - lambda e|| / lambda, for the other SLEPc "
          "methods SLEPc's", ("modes",),
          toml="modes.tol", check=_UNIT,
          shown="1e-9 for the block methods, chebyshev and sinvert-checked, 1e-10 for SLEPc's"),
    Param("max_it", int, None, "iteration limit: SLEPc's iterations, the block methods' "
          "iterations (500), the block Krylov-Schur restarts of chebyshev and "
          "sinvert-checked (200)", ("modes",),
          shown="the method's"),
    Param("store_vectors", bool, False, "also store the eigenvectors as /modes/eigenvectors "
          "(K, 3N)", ("modes",)),
    Param("elastic", bool, True, "skip the elastic moduli", ("modes",), flag="--no-elastic",
          cli=dict(action="store_false")),
    Param("hessian_model", str, "unstressed", "modes of the paper's unstressed H or of the "
          "full Hessian with the prestress term; the elastic moduli are the unstressed "
          "network's either way", ("modes",), toml="modes.hessian_model",
          choices=HESSIAN_MODELS),
    Param("petsc_options", dict, {}, "PETSc options of the modes stage (names without the "
          "dash, all starting granmpi_), e.g. `granmpi_st_pc_type = \"lu\"`; recorded in "
          "/modes settings", ("modes",), flag=None, toml="modes.petsc_options"),
    Param("force", bool, False, "replace existing /modes and /elastic", ("modes",),
          field=False),
    # -- granmpi md, granmpi sample / [physics], [observe], [md], [exact]
    Param("file", str, None, f"{_FILE_HELP} with /modes (granmpi modes --store-vectors for "
          "K_l); updated in place, atomically", _DYN, flag="file", field=False),
    Param("model", str, "normal", "damping model", _DYN, choices=MODELS),
    Param("models", list, [], "damping models to run with DPD-VV (empty: none)",
          toml="md.models", choices=MODELS),
    Param("dt", float, 0.005, "time step, sqrt(m/k)", ("md",), toml="md.dt", check=_POS),
    Param("steps", int, 100_000, "production steps", ("md",), toml="md.steps", check=_POS),
    Param("equil", int, -1, "equilibration steps; -1: five relaxation times", ("md",),
          toml="md.equil", check=(lambda v: v >= -1, "-1 or more")),
    Param("md_seeds", int, -1, "run the md models only for job seeds below this (DPD-VV as a "
          "check on a subset of a campaign's packings); -1: for every seed", toml="md.seeds",
          check=(lambda v: v >= -1, "-1 or more")),
    Param("models", list, ["stokes", "normal"], "damping models to sample exactly (empty: "
          "none)", toml="exact.models", choices=MODELS),
    Param("samples", int, 100, "independent samples", ("sample",), toml="exact.samples",
          check=_POS),
    Param("B", float, 1e-4, "noise strength, sigma^2 sqrt(m k^3)", _DYN, flag="--B",
          toml="physics.B", check=_NONNEG),
    Param("eta", float, None, f"sets both --eta-s and --eta-n (the paper uses one value, "
          f"{ETA})", _DYN, field=False),
    Param("eta_s", float, ETA, "Stokes drag, sqrt(m k)", _DYN, toml="physics.eta_s",
          check=_NONNEG),
    Param("eta_n", float, ETA, "normal contact damping, sqrt(m k)", _DYN,
          toml="physics.eta_n", check=_NONNEG),
    Param("eta_t", float, ETA, "tangential contact damping, sqrt(m k) (tangential model)",
          _DYN, toml="physics.eta_t", check=_NONNEG),
    Param("seed", int, 0, "noise seed", _DYN, check=(lambda v: 0 <= v < 2**64, "in [0, 2**64)")),
    Param("sample_every", int, 10, "steps between samples of K_l and energies", ("md",),
          toml="md.sample_every", check=_POS),
    Param("sv_every", int, 500, "steps between S_v samples (one costs about 100 products "
          "with H at q_max 2 pi)", ("md",), toml="md.sv_every", check=_POS),
    Param("psi_every", int, 500, "steps between Psi samples", ("md",), toml="md.psi_every",
          check=_POS),
    Param("observe", tuple, OBSERVABLES, "subset of modes, energy, sv, psi", _DYN,
          toml="observe.quantities", choices=OBSERVABLES, shown="all",
          cli=dict(help="comma-separated subset of modes,energy,sv,psi (default all)")),
    Param("q_max", float, 2.0 * math.pi, "largest |q| of S_v, 1/sigma", _DYN,
          toml="observe.q_max", check=_POS, shown="2 pi"),
    Param("sv_shells", int, 10, "exact |n|^2 shells (every vector kept)", _DYN,
          toml="observe.sv_shells", check=_POS),
    Param("sv_per_bin", int, 64, "wave vectors per bin of width 2 pi / L above them", _DYN,
          toml="observe.sv_per_bin", check=_POS),
    Param("snapshot_every", int, 0, "steps between velocity snapshots (0: none)", ("md",),
          toml="md.snapshot_every", check=_NONNEG),
    Param("snapshots", str, None, "snapshot file", ("md",), field=False,
          shown="FILE-stem.<model>-md.snapshots.h5"),
    Param("open_threshold", float, 1e-3, "warn above this fraction of opened contacts",
          ("md",), check=_NONNEG),
    Param("remove_mean_force", object, None, "keep the net random force in the "
          "normal/tangential models (the centre of mass then random-walks); default: remove "
          "it each step", ("md",), flag="--raw-noise",
          cli=dict(action="store_const", const=False)),
    Param("hessian", str, "contacts", "products with H straight from the contacts "
          "(matrix-free: faster, less memory) or with the assembled PETSc matrix", ("md",),
          choices=HESSIANS),
    Param("dynamics", list, ["linear"], "linear and/or nonlinear (eq. 1, results in "
          "/results/<model>/nonlinear): each model runs once per entry", toml="md.dynamics",
          choices=DYNAMICS, check=(lambda v: len(v) > 0, "not empty")),
    Param("hessian_model", str, "unstressed", "H of the linear dynamics: unstressed (the "
          "paper's) or stressed (with the prestress term, the exact small-B limit of eq. 1)",
          ("md",), toml="md.hessian_model", choices=HESSIAN_MODELS),
    Param("dynamics", str, "linear", "the linearised equation or the full equation of motion "
          "(eq. 1: contacts open and form; results in /results/<model>/nonlinear)", ("md",),
          choices=DYNAMICS),
    Param("rtol", float, 1e-10, "CG tolerance", ("sample",), check=_UNIT),
    Param("expected_sv", str, EXPECTED_SV_DEFAULT, "exact S_v for every group, the shells "
          "only, the lowest shell (`\"lowest\"`: what the low-q collapse check needs, 18 CG "
          "solves), or none", ("sample",), toml="exact.expected_sv", choices=EXPECTED_SV),
    Param("snapshot", bool, False, "store the last sample's velocities and instantaneous "
          "Psi_i (`velocity_snapshot`, `psi_snapshot`: the paper's Fig. 2)", ("sample",),
          toml="exact.snapshot"),
    Param("hessian_model", str, "unstressed", "the paper's unstressed H, or the stressed K "
          "with the prestress term (the exact small-B limit of eq. 1: Stokes drag exactly, "
          "the other models by --stressed-method)", ("sample",), toml="exact.hessian_model",
          choices=HESSIAN_MODELS),
    Param("stressed_method", str, "auto", "steady state of K with normal, tangential or "
          "mixed damping: `dense` (the Lyapunov equation of order 6N, N <= 2000), `reduced` "
          "(an exact Lyapunov equation on the lowest n modes of K, the commuting covariance on "
          "the rest; n from --reduced-tol), auto: dense for N <= 500", ("sample",),
          toml="exact.stressed_method", choices=STRESSED_METHODS),
    Param("reduced_tol", float, 0.01, "reduced method: bound on the relative change of the "
          "expected K_l and lowest-shell S_v from n/2 to n modes of K (the error estimate); n "
          "doubles until it holds", ("sample",), toml="exact.reduced_tol", check=_UNIT),
    Param("reduced_modes", int, 0, "reduced method: the first n (0: twice the stored modes, "
          "at least 64)", ("sample",), toml="exact.reduced_modes",
          check=(lambda v: v == 0 or v >= 4, "0 or at least 4")),
    Param("reduced_relax", float, 30.0, "reduced method: evolve each draw by this time of "
          "the full stressed dynamics (DPD-VV, dt = 0.1) before it is observed, so its fast, "
          "local part (Psi) relaxes to the true steady state; 0: none", ("sample",),
          toml="exact.reduced_relax", check=(lambda v: v >= 0, "non-negative")),
    Param("reduced_gap", float, 5.0, "reduced method with --reduced-relax > 0: the samples "
          "are one chain, the first relaxed by --reduced-relax, each next one the trajectory's "
          "state with the reduced block drawn afresh, evolved by this time; 0: every sample "
          "drawn afresh and relaxed by --reduced-relax", ("sample",), toml="exact.reduced_gap",
          check=(lambda v: v >= 0, "non-negative")),
    Param("reduced_max_modes", int, 2048, "reduced method: the largest n tried before the "
          "tolerance is declared out of reach", ("sample",), toml="exact.reduced_max_modes",
          check=(lambda v: v >= 4, "at least 4")),
    Param("petsc_options", dict, {}, "PETSc options of each md run (names without the dash, "
          "starting granmpi_), recorded in its results", ("md",), flag=None,
          toml="md.petsc_options"),
    Param("petsc_options", dict, {}, "PETSc options of each exact run (names without the "
          "dash, starting granmpi_), recorded in its results", ("sample",), flag=None,
          toml="exact.petsc_options"),
    Param("quench_every", int, 0, "steps between FIRE quenches of the nonlinear state, "
          "which count hops between inherent structures (--dynamics nonlinear; 0: none)",
          ("md",), toml="md.quench_every", check=_NONNEG),
    Param("hop_distance", float, 0.05, "a particle has hopped when its quenched position "
          "moved more than this between two quenches, sigma", ("md",), toml="md.hop_distance",
          check=_POS),
    Param("checkpoint", str, None, "checkpoint file", _DYN, field=False,
          shown="FILE-stem.<model>-<md|nonlinear|exact>.ckpt.h5"),
    Param("checkpoint_every", float, 600.0, "seconds of wall time between checkpoints", _DYN,
          field=False, check=_POS, shown="600"),
    Param("resume", bool, False, "continue from the checkpoint", _DYN, field=False),
    Param("force", bool, False, "replace existing results, checkpoint and snapshots", ("md",),
          field=False),
    Param("force", bool, False, "replace existing results", ("sample",), field=False),
    # -- the end of every writing command (a job: of its last stage)
    Param("consolidate", bool, True, "when the command (a job: its last stage) has "
          "finished, fold the file's generation files into it and remove them (`granmpi "
          "consolidate`): one self-contained file", ("pack", "modes", "md", "sample"),
          flag="--no-consolidate", toml="job.consolidate", field=False,
          cli=dict(action="store_false", help="leave the generation files FILE.grp-* "
                   "beside FILE at the end instead of folding them in (the file then "
                   "reads only beside them; `granmpi consolidate` folds it later)")),
    # -- granmpi consolidate
    Param("file", str, None, "a granmpi result file (rewritten in place, atomically)",
          ("consolidate",), flag="file", field=False),
    Param("prune", bool, False, "only remove the stale generation files (a killed writer's, "
          "linked by nothing); fold nothing", ("consolidate",), field=False),
    Param("dry_run", bool, False, "list what would be folded, removed and kept; change "
          "nothing", ("consolidate",), field=False),
)

# the config dataclass of each stage
STAGE_OF = dict(PackConfig="pack", ModesConfig="modes", MDConfig="md", ExactConfig="sample")


def _fields(stage):
    return [p for p in SPEC if stage in p.stages and p.field]


def petsc_options_json(options):
    """The canonical text of a stage's PETSc options (name -> value), as stored."""
    return json.dumps({k: options[k] for k in sorted(options)}, sort_keys=True)


def default(name, stage=None):
    """The default of ``name`` (of ``stage``) in SPEC: that of the library's arguments too."""
    found = {repr(p.default): p.default for p in SPEC
             if p.name == name and (stage is None or stage in p.stages)}
    if len(found) != 1:
        raise KeyError(f"{name!r}{f' of {stage}' if stage else ''}: {len(found)} defaults in SPEC")
    return next(iter(found.values()))


_TYPE_NAME = {int: "int", float: "float", str: "str", bool: "bool", tuple: "a sequence",
              dict: "JSON text of a table", object: "None or a bool"}


def _field_typed(p, value):
    """Whether ``value`` has the type of the field ``p`` (None where the default is None)."""
    if value is None and p.default is None:
        return True
    real = isinstance(value, numbers.Real) and not isinstance(value, bool)
    if p.type in (float, int):
        return real and (p.type is float or isinstance(value, numbers.Integral))
    if p.type is tuple:
        return isinstance(value, (tuple, list)) and (p.choices is not None or all(
            isinstance(v, numbers.Real) and not isinstance(v, bool) for v in value))
    if p.type is dict:
        try:
            return isinstance(value, str) and isinstance(json.loads(value), dict)
        except ValueError:
            return False
    if p.type is object:
        return isinstance(value, bool)
    return isinstance(value, p.type)


def check_value(p, value, name):
    """Raise an InputError naming ``name`` unless ``value`` is finite, one of ``p.choices`` and
    within ``p.check``: wherever it comes from (command line, job file, library call)."""
    if value is None:
        return
    items = value if isinstance(value, (list, tuple)) else [value]
    for item in items:
        if isinstance(item, float) and not math.isfinite(item):
            raise InputError(f"{name} must be finite, got {value!r}")
    if p.choices:
        for item in items:
            if item not in p.choices:
                raise InputError(f"{name}: unknown {item!r}{suggest(item, p.choices)}; choose "
                                 f"from {', '.join(p.choices)}")
        if isinstance(value, (list, tuple)) and len(set(value)) != len(value):
            raise InputError(f"{name} lists an entry twice: {list(value)}")
    if p.check is not None and not p.check[0](value):
        raise InputError(f"{name} must be {p.check[1]}, got {value!r} ({p.help})")


def _check_field(p, value):
    name = p.name if p.flag is None else p.option  # outside job files: the option
    if p.name == "nev" and value == "all":
        return
    if not _field_typed(p, value):
        raise InputError(f"{name} must be {_TYPE_NAME.get(p.type, p.type.__name__)}, got "
                         f"{type(value).__name__} {value!r}")
    check_value(p, value, name)


def check_fields(stage, values):
    """Check ``values`` (name -> value) as ``stage``'s config checks its fields."""
    fields = {p.name: p for p in _fields(stage)}
    for name, value in values.items():
        _check_field(fields[name], value)


def config(cls):
    """Give the class ``cls`` (named in STAGE_OF) its stage's fields; a frozen dataclass.

    The class body holds only methods (``check``, for consistency between
    fields); the fields, their order, defaults and checks come from
    :data:`SPEC`: every field is checked (:func:`check_value`) when a config is
    made, by the command line, a job or a library call, and an InputError
    names its option. ``petsc_options`` is held as its canonical JSON text
    (:func:`petsc_options_json`) and left out of ``as_json``, the identity a
    checkpoint must match.
    """
    annotations, stage = {}, STAGE_OF[cls.__name__]
    fields = _fields(stage)
    for p in fields:
        annotations[p.name] = p.type
        default = p.default
        if p.type is dict:
            default = petsc_options_json(default)
        setattr(cls, p.name, default)
    cls.__annotations__ = annotations

    def __post_init__(self):
        for p in fields:
            _check_field(p, getattr(self, p.name))

    def as_json(self):
        return json.dumps({k: v for k, v in dataclasses.asdict(self).items()
                           if k != "petsc_options"}, sort_keys=True)

    cls.__post_init__ = __post_init__
    if "as_json" not in cls.__dict__:
        cls.as_json = as_json
    return dataclasses.dataclass(frozen=True)(cls)


# ---------------------------------------------------------------- command line

def _cli_help(p):
    if "help" in p.cli:
        return p.cli["help"]
    if p.type is bool or p.cli.get("action") in ("store_const", "store_false") \
            or p.default in (None, "", ()) and p.shown is None:
        return p.help
    shown = p.shown if p.shown is not None else (repr(p.default) if p.type is float
                                                   else str(p.default))
    return f"{p.help} (default {shown})"


def _nev(text):
    import argparse

    if text == "all":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--nev must be an integer or 'all', got {text!r}")


def add_options(parser, stage):
    """Add every option of the subcommand ``stage`` to an argparse parser, in spec order."""
    for p in SPEC:
        if stage not in p.stages or p.flag is None:
            continue
        extra = {k: v for k, v in p.cli.items() if k != "help"}
        kwargs = dict(help=_cli_help(p))
        if not p.option.startswith("-"):
            parser.add_argument(p.option, **kwargs)
            continue
        if p.type is bool and "action" not in extra:
            extra["action"] = "store_true"
        elif "action" not in extra:
            extra.setdefault("type", _nev if p.name == "nev" else
                             (str if p.type is tuple else p.type))
            if p.choices and p.type is str:
                extra["choices"] = p.choices
        extra.setdefault("dest", p.name)
        if p.type is not tuple and not extra.get("required"):
            extra["default"] = p.default
        elif p.type is tuple and "nargs" not in extra:
            extra["default"] = ",".join(p.default)
        names = (p.option, "--" + p.name) if p.option == "-o" else (p.option,)
        parser.add_argument(*names, **extra, **kwargs)


def config_from_args(cls, args, **override):
    """The config ``cls`` of a stage from parsed arguments (comma lists become tuples)."""
    values = {}
    for p in _fields(STAGE_OF[cls.__name__]):
        if p.flag is None:
            continue
        value = getattr(args, p.name)
        if p.type is tuple:
            if isinstance(value, str):
                value = tuple(x for x in value.split(",") if x)
            else:
                value = tuple(value) if value is not None else ()
        values[p.name] = value
    values.update(override)
    return cls(**values)


def config_from_job(cls, job, **override):
    """The config ``cls`` of a stage from a parsed job (:func:`parse_job_tables`): every
    field with a job key takes the key's value (lists become tuples, PETSc tables their
    JSON text), the others their default or ``override``."""
    values = {}
    for p in _fields(STAGE_OF[cls.__name__]):
        if not p.toml:
            continue
        section, key = p.toml.split(".")
        value = job[section][key]
        if p.type is tuple:
            value = tuple(value)
        elif p.type is dict:
            value = petsc_options_json(value)
        values[p.name] = value
    values.update(override)
    return cls(**values)


# ---------------------------------------------------------------- job files

def suggest(word, options):
    near = difflib.get_close_matches(str(word), list(options), n=1)
    return f" (did you mean '{near[0]}'?)" if near else ""


def _job_params():
    return [p for p in SPEC if p.toml]


def job_defaults():
    """section -> key -> Param, in the order of SECTIONS and the spec."""
    out = {s: {} for s in SECTIONS}
    for p in _job_params():
        section, key = p.toml.split(".")
        out[section][key] = p
    return out


_KIND = {int: "int", float: "float", str: "str", bool: "bool", list: "list", tuple: "list",
         dict: "table"}


def _typed(where, value, p):
    """A TOML value as the key's type (an int for a float key becomes a float)."""
    kind = list if p.type in (list, tuple) else p.type
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if kind is list and not isinstance(value, list) or kind is dict and \
            not isinstance(value, dict):
        raise InputError(f"{where} must be a {_KIND[kind]}, got {value!r}")
    if kind not in (list, dict) and (not isinstance(value, kind)
                                     or kind is int and isinstance(value, bool)):
        raise InputError(f"{where} must be {kind.__name__}, got {type(value).__name__} "
                         f"{value!r}")
    if kind is list and p.name == "box":
        value = [_typed(where, v, Param("box", float, 0.0, "")) for v in value]
    return value


def _petsc_table(where, table):
    for name, value in table.items():
        if not name.startswith("granmpi_"):
            raise InputError(f"{where}: {name!r} is not one of granmpi's PETSc options "
                             "(prefix granmpi_); a global option (log_view, ...) goes on "
                             "the command line of granmpi run")
        if isinstance(value, (dict, list)) or isinstance(value, float) and \
                not math.isfinite(value):
            raise InputError(f"{where}: {name} must be a string, number or boolean")
    return dict(table)


def parse_job_tables(data):
    """Validated section -> key -> value from parsed TOML, every key present (types, ranges,
    choices; consistency between keys is the job's)."""
    if not isinstance(data, dict):
        raise InputError("a job file is a TOML table")
    spec = job_defaults()
    for section, table in data.items():
        if section not in spec:
            raise InputError(f"unknown section [{section}]{suggest(section, spec)}")
        if not isinstance(table, dict):
            raise InputError(f"[{section}] must be a table")
        for key in table:
            if key not in spec[section]:
                raise InputError(f"unknown key [{section}] {key}{suggest(key, spec[section])}")
    job = {}
    for section, keys in spec.items():
        job[section] = {}
        for key, p in keys.items():
            where = f"[{section}.{key}]" if p.type is dict else f"[{section}] {key}"
            value = data.get(section, {}).get(key, p.toml_default)
            if value is None:  # a key whose default is the method's own (not in TOML)
                job[section][key] = None
                continue
            value = _typed(where, value, p)
            if p.type is dict:
                value = _petsc_table(where, value)
            else:
                check_value(p, value, where)
            job[section][key] = value
    return job


def toml_value(value):
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {toml_value(v)}" for k, v in value.items()) + "}"
    if isinstance(value, float):
        return repr(value)
    return str(value)


def job_toml(job, header=()):
    """The TOML text of a job (section -> key -> value), every key written, commented."""
    lines = list(header)
    for section, keys in job_defaults().items():
        lines.append(f"[{section}]")
        tables = []
        for key, p in keys.items():
            value = job[section][key]
            if p.type is dict:
                tables.append((key, p, value))
            elif value is None:  # TOML has no null: the key left out means this default
                lines.append(f"# {key} = ...  # {p.help} (default: {p.shown})")
            else:
                lines.append(f"{key} = {toml_value(value)}  # {p.help}")
        for key, p, value in tables:
            lines += ["", f"[{section}.{key}]  # {p.help}"]
            lines += [f"{k} = {toml_value(v)}" for k, v in value.items()]
        lines.append("")
    return "\n".join(lines)


def defaults_toml():
    """A complete job file with every key at its default, commented."""
    defaults = {s: {k: p.toml_default for k, p in keys.items()}
                for s, keys in job_defaults().items()}
    return job_toml(defaults, ["# granmpi job file: every key with its default (the paper's "
                               "values).", "# Units: sigma (diameter), m (mass), k (contact "
                               "stiffness).", ""])


# ---------------------------------------------------------------- docs

DOCS_BEGIN = "<!-- BEGIN job keys: generated by `python -m granmpi.params docs/jobs.md` -->"
DOCS_END = "<!-- END job keys -->"


def docs_table():
    """The table of job-file keys in docs/jobs.md, between DOCS_BEGIN and DOCS_END."""
    rows = [DOCS_BEGIN, "| section | key | default | meaning (units sigma, m, k) |",
            "|---|---|---|---|"]
    for section, keys in job_defaults().items():
        for key, p in keys.items():
            text = p.help.replace("|", "\\|")
            default = p.shown if p.toml_default is None else f"`{toml_value(p.toml_default)}`"
            rows.append(f"| `[{section}]` | `{key}` | {default} | {text} |")
    rows.append(DOCS_END)
    return "\n".join(rows)


def docs_text(text):
    """``text`` (docs/jobs.md) with its generated table replaced by :func:`docs_table`."""
    head, sep, rest = text.partition(DOCS_BEGIN)
    if not sep or DOCS_END not in rest:
        raise ValueError(f"no generated table ({DOCS_BEGIN!r} ... {DOCS_END!r}) in the text")
    return head + docs_table() + rest.split(DOCS_END, 1)[1]


def _main(argv):
    """``python -m granmpi.params docs/jobs.md``: rewrite the generated table in place."""
    if len(argv) != 1:
        print("usage: python -m granmpi.params docs/jobs.md", file=sys.stderr)
        return EXIT_INPUT
    with open(argv[0]) as f:
        text = f.read()
    new = docs_text(text)
    if new != text:
        with open(argv[0], "w") as f:
            f.write(new)
    print(f"{argv[0]}: {'rewritten' if new != text else 'up to date'}")
    return EXIT_OK


if __name__ == "__main__":
    raise SystemExit(_main(sys.argv[1:]))
