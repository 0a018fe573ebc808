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
from granmpi.exact import ExactConfig
from granmpi.job import parse_job, run_job
from granmpi.log import get_logger
from granmpi.dynamics import MDConfig
from granmpi.modes import ModesConfig
from granmpi.packing import PackConfig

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
             ("hessian_model", "unstressed"), ("dynamics", "linear"), ("petsc_options", "{}")]
EXACT_FIELDS = [("model", "normal"), ("samples", 100), ("B", 1e-4), ("eta_s", 0.158),
                ("eta_n", 0.158), ("eta_t", 0.158), ("seed", 0),
                ("observe", ("modes", "energy", "sv", "psi")), ("q_max", 6.283185307179586),
                ("sv_shells", 10), ("sv_per_bin", 64), ("rtol", 1e-10),
                ("expected_sv", params.EXPECTED_SV_DEFAULT),  # a choice of the runs' owner
                ("snapshot", False), ("hessian_model", "unstressed"), ("stressed_method", "auto"),
                ("reduced_tol", 0.01), ("reduced_modes", 0), ("reduced_relax", 30.0),
                ("reduced_max_modes", 2048),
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
