"""The one parameter spec: what is generated from it, the stages as library calls, the
command line as a leaf, and per-stage PETSc options."""

import ast
import dataclasses
import json
import os
import subprocess
import sys

import h5py
import pytest

from granmpi import params
from granmpi.params import parse_job_tables
from granmpi.errors import InputError
from granmpi.config import ExactConfig, MDConfig, PackConfig
from granmpi.job import parse_job, run_job
from granmpi.log import get_logger
from granmpi.modes import ModesConfig

try:
    import tomllib
except ImportError:
    import tomli as tomllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = os.path.join(ROOT, "granmpi")
ENV = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
           OMP_NUM_THREADS="1")


def _imports(path):
    """Every module name a file imports (relative ones resolved inside granmpi)."""
    tree = ast.parse(open(path).read())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = ("granmpi." if node.level else "") + (node.module or "")
            yield base.rstrip(".")
            if node.level and not node.module:  # from . import cli
                yield from (f"granmpi.{a.name}" for a in node.names)


def test_nothing_in_the_package_imports_the_command_line():
    importers = [name for name in sorted(os.listdir(PACKAGE)) if name.endswith(".py")
                 and name not in ("cli.py", "__main__.py")
                 and "granmpi.cli" in set(_imports(os.path.join(PACKAGE, name)))]
    assert importers == []
    # the check sees an import of cli where there is one
    assert "granmpi.cli" in set(_imports(os.path.join(PACKAGE, "__main__.py")))


def test_job_runs_stages_not_the_command_line():
    names = set(_imports(os.path.join(PACKAGE, "job.py")))
    assert "granmpi.stages" in names and "granmpi.cli" not in names


@pytest.mark.serial_only
def test_spec_and_parser_import_neither_petsc_nor_mpi():
    code = ("import sys; import granmpi.params; from granmpi.cli import build_parser; "
            "build_parser().parse_args(['md', 'x.h5']); "
            "print(sorted(m for m in ('petsc4py.PETSc', 'slepc4py.SLEPc', 'mpi4py.MPI') "
            "if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=ENV)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


# the public configs as they were before the spec (names, order, defaults), the paper's
# values where the paper gives them: B = 1e-4, eta = 0.158, dt = 0.005
MD_FIELDS = [("model", "normal"), ("dt", 0.005), ("steps", 100_000), ("equil", -1),
             ("B", 1e-4), ("eta_s", 0.158), ("eta_n", 0.158), ("eta_t", 0.158), ("seed", 0),
             ("sample_every", 10), ("sv_every", 500), ("psi_every", 500),
             ("observe", ("modes", "energy", "sv", "psi")), ("q_max", 6.283185307179586),
             ("sv_shells", 10), ("sv_per_bin", 64), ("snapshot_every", 0),
             ("open_threshold", 1e-3), ("remove_mean_force", None), ("hessian", "contacts"),
             ("hessian_model", "unstressed"), ("dynamics", "linear"), ("petsc_options", "{}"),
             ("quench_every", 0), ("hop_distance", 0.05)]  # added later: at the end
EXACT_FIELDS = [("model", "normal"), ("samples", 100), ("B", 1e-4), ("eta_s", 0.158),
                ("eta_n", 0.158), ("eta_t", 0.158), ("seed", 0),
                ("observe", ("modes", "energy", "sv", "psi")), ("q_max", 6.283185307179586),
                ("sv_shells", 10), ("sv_per_bin", 64), ("rtol", 1e-10),
                ("expected_sv", params.EXPECTED_SV_DEFAULT),  # a choice of the runs' owner
                ("snapshot", False), ("hessian_model", "unstressed"), ("stressed_method", "auto"),
                ("reduced_tol", 0.01), ("reduced_modes", 0), ("reduced_relax", 30.0),
                ("reduced_gap", 5.0), ("reduced_max_modes", 2048),
                ("petsc_options", "{}")]


@pytest.mark.parametrize("cls, expected", [(MDConfig, MD_FIELDS), (ExactConfig, EXACT_FIELDS)])
def test_configs_keep_their_fields_and_defaults(cls, expected):
    got = [(f.name, f.default) for f in dataclasses.fields(cls)]
    assert got == expected
    with pytest.raises(dataclasses.FrozenInstanceError):
        cls().model = "stokes"
    # the checkpoint identity leaves the PETSc options out, so it is the pre-spec one
    assert set(json.loads(cls().as_json())) == {name for name, _ in expected} - {"petsc_options"}


def _parse(argv):
    from granmpi.cli import build_parser

    return build_parser().parse_args(argv)


@pytest.mark.parametrize("cls, argv", [
    (PackConfig, ["pack", "-o", "x.h5"]), (ModesConfig, ["modes", "x.h5"]),
    (MDConfig, ["md", "x.h5"]), (ExactConfig, ["sample", "x.h5"])])
def test_command_line_defaults_are_the_config_defaults(cls, argv):
    assert params.config_from_args(cls, _parse(argv)) == cls()


def test_command_line_values_reach_the_config():
    args = _parse(["md", "x.h5", "--model", "stokes", "--dt", "0.01", "--observe", "energy,sv",
                   "--raw-noise", "--eta-t", "0.3", "--dynamics", "nonlinear"])
    c = params.config_from_args(MDConfig, args)
    assert (c.model, c.dt, c.observe, c.remove_mean_force, c.eta_t, c.dynamics) == (
        "stokes", 0.01, ("energy", "sv"), False, 0.3, "nonlinear")
    p = params.config_from_args(PackConfig, _parse(["pack", "-o", "y.h5", "--from", "c.npy",
                                                    "--box", "5", "6", "7", "--relax"]))
    assert (p.source, p.box, p.relax, p.n) == ("c.npy", (5.0, 6.0, 7.0), True, None)
    m = params.config_from_args(ModesConfig, _parse(["modes", "x.h5", "--nev", "all",
                                                     "--no-elastic"]))
    assert m.nev == "all" and m.elastic is False


def test_job_defaults_are_the_config_defaults_unless_said_otherwise():
    """Every job key of a config field defaults to the field's default, but for the three
    the job file sets on purpose (n, nev, tol)."""
    differ = []
    for p in params.SPEC:
        if p.toml and p.field and p.stages:
            if p.toml_default != (list(p.default) if isinstance(p.default, tuple)
                                  else p.default):
                differ.append(p.toml)
    assert sorted(differ) == ["modes.nev", "packing.n"]
    job = parse_job({})
    assert job["physics"]["eta_n"] == MDConfig().eta_n == ExactConfig().eta_s == 0.158


def test_configs_are_importable_where_they_were():
    from granmpi import dynamics, exact, packing

    assert dynamics.MDConfig is MDConfig and exact.ExactConfig is ExactConfig
    assert packing.PackConfig is PackConfig


# one bad value per kind of check, on the three paths that make a config: the library
# constructor, the command line, a job file: (config, field, value, argv, job data)
BAD = [
    (MDConfig, "dt", -1.0, ["md", "F", "--dt", "-1"], {"md": {"dt": -1.0}}),
    (MDConfig, "B", float("nan"), ["md", "F", "--B", "nan"], {"physics": {"B": float("nan")}}),
    (MDConfig, "equil", -2, ["md", "F", "--equil", "-2"], {"md": {"equil": -2}}),
    (MDConfig, "observe", ("energy", "psii"), ["md", "F", "--observe", "energy,psii"],
     {"observe": {"quantities": ["energy", "psii"]}}),
    (MDConfig, "sv_shells", 0, ["md", "F", "--sv-shells", "0"], {"observe": {"sv_shells": 0}}),
    (ExactConfig, "samples", 0, ["sample", "F", "--samples", "0"],
     {"exact": {"samples": 0}}),
    (ExactConfig, "reduced_modes", 2, ["sample", "F", "--reduced-modes", "2"],
     {"exact": {"reduced_modes": 2}}),
    (ExactConfig, "reduced_tol", 1.5, ["sample", "F", "--reduced-tol", "1.5"],
     {"exact": {"reduced_tol": 1.5}}),
    (PackConfig, "phi", 1.5, ["pack", "-n", "100", "--phi", "1.5", "-o", "F"],
     {"packing": {"phi": 1.5}}),
    (PackConfig, "min_contacts", -1, ["pack", "-n", "100", "--min-contacts=-1", "-o", "F"],
     {"packing": {"min_contacts": -1}}),
    (ModesConfig, "tol", 2.0, ["modes", "F", "--tol", "2"], {"modes": {"tol": 2.0}}),
]


def _problem(message, name):
    """The message less the name it starts with: what is wrong."""
    assert message.startswith(name), (message, name)
    return message[len(name):]


@pytest.mark.parametrize("cls, field, value, argv, data", BAD,
                         ids=[f"{b[0].__name__}.{b[1]}" for b in BAD])
def test_a_bad_value_is_refused_alike_on_every_path(comm, capsys, shared_tmp, cls, field,
                                                    value, argv, data):
    """The spec's check of a field, wherever the config is made: the library names the
    option, the command line too (exit status 2, nothing written), a job file its key;
    what is wrong is said in the same words."""
    from granmpi.cli import main

    p = next(p for p in params.SPEC if p.name == field and params.STAGE_OF[cls.__name__]
             in p.stages and p.field)
    with pytest.raises(InputError) as lib:
        cls(**{field: value})
    problem = _problem(str(lib.value), p.option)
    section, key = p.toml.split(".")
    with pytest.raises(InputError) as job:
        parse_job(data)
    assert _problem(str(job.value), f"[{section}] {key}") == problem
    out = os.path.join(shared_tmp, "never.h5")
    assert main([out if a == "F" else a for a in argv]) == 2
    err = capsys.readouterr().err
    if comm.rank == 0:
        assert f"error: {p.option}{problem}" in err, err
    assert not os.path.exists(out)


def test_a_config_is_checked_when_it_is_made_and_replaced():
    with pytest.raises(InputError, match=r"--dt must be positive, got 0\.0"):
        dataclasses.replace(MDConfig(), dt=0.0)
    with pytest.raises(InputError, match="--steps must be int, got str '10'"):
        MDConfig(steps="10")
    with pytest.raises(InputError, match="--observe lists an entry twice"):
        MDConfig(observe=("sv", "sv"))
    with pytest.raises(InputError, match=r"--seed must be in \[0, 2\*\*64\)"):
        ExactConfig(seed=2**64)
    with pytest.raises(InputError, match="--model: unknown 'norml' \\(did you mean 'normal'"):
        MDConfig(model="norml")
    # what involves several fields is the config's check(), which the stages call
    MDConfig(steps=10)
    with pytest.raises(InputError, match="--sv-every must lie in"):
        MDConfig(steps=10).check()


def test_a_job_makes_its_configs_from_the_spec():
    job = parse_job({"physics": {"B": 2e-4}, "observe": {"quantities": ["energy", "sv"]},
                     "md": {"dt": 0.01, "petsc_options": {"granmpi_x": 1}},
                     "exact": {"reduced_tol": 0.2}, "packing": {"n": 300, "phi": 0.7}})
    md = params.config_from_job(MDConfig, job, model="stokes")
    assert (md.B, md.observe, md.dt, md.model, md.petsc_options) == (
        2e-4, ("energy", "sv"), 0.01, "stokes", '{"granmpi_x": 1}')
    assert md.open_threshold == MDConfig.open_threshold  # no job key: the default
    ex = params.config_from_job(ExactConfig, job)
    assert (ex.B, ex.reduced_tol, ex.rtol) == (2e-4, 0.2, ExactConfig.rtol)
    pk = params.config_from_job(PackConfig, job, seed=3)
    assert (pk.n, pk.phi, pk.seed, pk.source, pk.box) == (300, 0.7, 3, "", ())
    imported = parse_job({"packing": {"from": "c.npy", "box": [5, 6, 7]}})
    pk = params.config_from_job(PackConfig, imported, n=None).check()
    assert (pk.source, pk.box) == ("c.npy", (5.0, 6.0, 7.0))


def test_library_defaults_are_the_spec_defaults():
    import inspect

    from granmpi import minimize, packing, stages, theory

    def defaults(fn):
        return {k: v.default for k, v in inspect.signature(fn).parameters.items()}

    for fn in (packing.make_packing, packing.prepare_packing):
        d = defaults(fn)
        for name in ("ftol", "min_contacts", "max_iter", "diameter", "mass", "spring_constant"):
            assert d[name] == getattr(PackConfig, name), (fn, name)
    assert defaults(minimize.fire)["max_iter"] == PackConfig.max_iter
    for fn in (theory.kinetic_energy, theory.kinetic_energy_felt, theory.sv_stokes,
               theory.sv_low_q):
        assert defaults(fn)["B"] == MDConfig.B == ExactConfig.B
    for fn in (stages.md, stages.sample):
        assert defaults(fn)["checkpoint_every"] == params.default("checkpoint_every") == 600.0
    with pytest.raises(KeyError):
        params.default("hessian_model", "nowhere")


def test_help_of_the_modes_method_is_its_constants():
    """The help's numbers are the lines of 'auto', the values granmpi.modes decides by
    (and the dense limit operators.to_dense enforces)."""
    from granmpi import modes, operators

    assert (modes.DENSE_AUTO, modes.CHEBYSHEV_AUTO_DOFS, modes.BLOCK_AUTO,
            modes.SINVERT_AUTO) == (params.DENSE_AUTO, params.CHEBYSHEV_AUTO_DOFS,
                                    params.BLOCK_AUTO, params.SINVERT_AUTO)
    assert operators.DENSE_LIMIT == params.DENSE_LIMIT
    text = next(p.help for p in params.SPEC if p.name == "method")
    for value in (params.DENSE_AUTO, params.BLOCK_AUTO, params.SINVERT_AUTO):
        assert f"3N <= {value}" in text or f"3N = {value}" in text or f"up to {value}" in text
    assert f"3N / {params.CHEBYSHEV_AUTO_DOFS}" in text


def test_committed_jobs_md_table_is_the_generated_one():
    text = open(os.path.join(ROOT, "docs", "jobs.md")).read()
    assert params.docs_text(text) == text
    for section, keys in params.job_defaults().items():  # and lists every key
        for key in keys:
            assert f"| `[{section}]` | `{key}` |" in text, (section, key)
    with pytest.raises(ValueError):
        params.docs_text("no markers")


def test_printed_defaults_hold_every_job_key_and_petsc_tables():
    text = params.defaults_toml()
    data = tomllib.loads(text)
    # a key whose default is the method's own (None: TOML has no null) is there, commented
    unset = {s: {k for k, p in keys.items() if p.toml_default is None}
             for s, keys in params.job_defaults().items()}
    assert unset["modes"] == {"tol"}
    for section, keys in unset.items():
        for key in keys:
            assert f"# {key} = ..." in text
    assert {k: set(v) | unset[k] for k, v in data.items()} == {
        s: set(keys) for s, keys in params.job_defaults().items()}
    assert parse_job_tables(data) == parse_job_tables({})  # the printed file is the default
    assert parse_job_tables({})["modes"]["tol"] is None
    assert parse_job_tables({"modes": {"tol": 1e-7}})["modes"]["tol"] == 1e-7
    assert data["modes"]["petsc_options"] == {} and data["md"]["dynamics"] == ["linear"]


def test_petsc_option_tables_are_validated():
    with pytest.raises(InputError, match="log_view"):
        parse_job({"md": {"models": ["stokes"], "petsc_options": {"log_view": True}}})
    with pytest.raises(InputError, match=r"\[modes.petsc_options\] must be a table"):
        parse_job({"modes": {"petsc_options": "x"}})
    with pytest.raises(InputError, match="string, number or boolean"):
        parse_job({"exact": {"petsc_options": {"granmpi_x": [1]}}})
    job = parse_job({"modes": {"petsc_options": {"granmpi_st_pc_type": "lu"}}})
    assert job["modes"]["petsc_options"] == {"granmpi_st_pc_type": "lu"}


def test_stage_options_are_in_petsc_only_while_the_stage_runs():
    from petsc4py import PETSc

    from granmpi.stages import petsc_options

    db = PETSc.Options()
    db.setValue("granmpi_test_kept", "1")
    try:
        # a flag is true in a job file and null as recorded from a command line
        # (-granmpi_eps_view); either must reach PETSc as a flag, not as "None"
        with petsc_options(json.dumps({"granmpi_test_a": 1e-12, "granmpi_test_flag": True,
                                       "granmpi_test_null": None, "granmpi_test_kept": "2"})):
            got = db.getAll()
            assert got["granmpi_test_a"] == "1e-12" and got["granmpi_test_flag"] is None
            assert got["granmpi_test_null"] is None and db.getBool("granmpi_test_null")
            assert got["granmpi_test_kept"] == "2"
        got = db.getAll()
        assert not {"granmpi_test_a", "granmpi_test_flag", "granmpi_test_null"} & set(got)
        assert got["granmpi_test_kept"] == "1"  # restored
    finally:
        db.delValue("granmpi_test_kept")


def test_exit_statuses_and_checkpoint_name_have_one_source():
    from granmpi import exact
    from granmpi.dynamics import md

    assert md.EXIT_INTERRUPTED is params.EXIT_INTERRUPTED is exact.EXIT_INTERRUPTED
    assert md.checkpoint_path is params.checkpoint_path
    assert exact.checkpoint_path("a/b.h5", "normal") == "a/b.normal-exact.ckpt.h5"
    jobs_sh = open(os.path.join(ROOT, "jobs", "campaign-slurm.sh")).read()
    assert f'[ "$status" -eq {params.EXIT_INTERRUPTED} ]' in jobs_sh


def test_a_job_records_itself_and_its_stage_options(comm, shared_tmp):
    """The file holds the complete job as TOML (it parses back to the same job), the
    command given, and each stage's PETSc options, which reached PETSc: a loose CG
    tolerance for the exact sampler's solves takes fewer iterations than the default."""
    base = {"job": {"output": "rec_{seed}.h5", "seed": 1}, "packing": {"n": 100},
            "observe": {"quantities": ["energy"]}, "exact": {"models": ["stokes"],
                                                             "samples": 4}}
    loose = dict(base, job={"output": "loose_{seed}.h5", "seed": 1},
                 exact=dict(base["exact"], petsc_options={
                     "granmpi_sampler_hessian_ksp_rtol": 1e-3,
                     "granmpi_sampler_damping_ksp_rtol": 1e-3}))
    log = get_logger(comm)
    paths = [run_job(comm, parse_job(d), log, folder=shared_tmp, command="granmpi run t.toml")
             for d in (base, loose)]
    from petsc4py import PETSc

    assert "granmpi_sampler_hessian_ksp_rtol" not in PETSc.Options().getAll()
    its = []
    for path, data in zip(paths, (base, loose)):
        with h5py.File(path, "r") as f:
            assert f.attrs["command"] == "granmpi run t.toml"
            recorded = tomllib.loads(f.attrs["job"])
            assert parse_job(recorded) == parse_job(data)
            g = f["results/stokes/exact"].attrs
            assert g["command"] == "granmpi run t.toml"
            assert json.loads(g["petsc_options"]) == data["exact"].get("petsc_options", {})
            its.append(g["cg_iterations_mean"])
    assert its[1] < its[0]


def test_every_slow_entry_names_a_test():
    """conftest.SLOW (what make test-fast leaves out) names tests that exist."""
    from conftest import SLOW

    for entry in SLOW:
        path, name = entry.split("::")
        tree = ast.parse(open(os.path.join(ROOT, path)).read())
        assert name in {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}, entry
