"""Job files and campaign scripts: validation before work, defaults, rendering, a run."""

import os
import subprocess

import h5py
import numpy as np
import pytest

from granmpi.cli import main
from granmpi.errors import InputError
from granmpi.job import DEFAULTS, defaults_toml, load_job, parse_job, render

from filetools import write_on_root

try:
    import tomllib
except ImportError:
    import tomli as tomllib

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_printed_defaults_parse_back_to_the_same_job():
    printed = tomllib.loads(defaults_toml())
    job = parse_job(printed)
    assert job == parse_job({})  # printing and parsing back changes nothing
    for section, keys in DEFAULTS.items():
        for key, (default, *_rest) in keys.items():
            assert job[section][key] == default, (section, key)


@pytest.mark.parametrize("data, message", [
    ({"pakcing": {}}, "unknown section [pakcing] (did you mean 'packing'?)"),
    ({"packing": {"nn": 5}}, "unknown key [packing] nn (did you mean 'n'?)"),
    ({"md": {"stpes": 5}}, "did you mean 'steps'?"),
    ({"packing": {"n": "2000"}}, "[packing] n must be int"),
    ({"packing": {"n": 2.5}}, "[packing] n must be int"),
    ({"packing": {"phi": 1.5}}, "[packing] phi must be between 0 and 1, got 1.5"),
    ({"physics": {"B": -1.0}}, "[physics] B must be non-negative, got -1.0"),
    ({"packing": {"box": [5.0]}}, "[packing] box applies only to a .npy import"),
    ({"md": {"models": "normal"}}, "[md] models must be a list"),
    ({"md": {"models": ["norml"]}}, "did you mean 'normal'?"),
    ({"observe": {"quantities": ["psii"]}}, "did you mean 'psi'?"),
    ({"exact": {"models": []}}, "the job runs nothing"),
    ({"md": {"models": ["stokes"], "steps": 100}}, "[md] sv_every = 500 exceeds [md] steps"),
    ({"packing": {"from": "x.npy"}}, "needs [packing] box"),
    ({"exact": {"models": ["tangential"]}, "packing": {"n": 20000}}, "dense"),
    ({"md": {"dt": float("nan")}}, "must be finite"),
])
def test_bad_job_files_name_the_problem(data, message):
    with pytest.raises(InputError) as err:
        parse_job(data)
    assert message in str(err.value)


def test_bad_job_file_through_the_cli_runs_nothing(tmp_path, capsys, comm):
    bad = tmp_path / f"bad{comm.rank}.toml"
    bad.write_text("[packing]\nn = 100\nphii = 0.7\n")
    assert main(["run", str(bad), "--output-dir", str(tmp_path)]) == 2
    assert "did you mean 'phi'" in capsys.readouterr().err or comm.rank > 0
    assert not [p for p in os.listdir(tmp_path) if p.endswith(".h5")]
    broken = tmp_path / f"broken{comm.rank}.toml"
    broken.write_text("[packing\n")
    assert main(["run", str(broken)]) == 2


@pytest.mark.parametrize("scheduler, array, ranks", [
    ("slurm", "#SBATCH --array=0-499", "#SBATCH --ntasks=32"),
    ("pbs", "#PBS -J 0-499", "mpiprocs=32"),
    ("mpirun", "i <= 499", "-n 32"),
])
def test_rendered_scripts(tmp_path, scheduler, array, ranks):
    job_path = os.path.join(ROOT, "jobs", "paper", "N16000.toml")
    job = load_job(job_path)
    out = tmp_path / f"submit-{scheduler}.sh"
    text = render(job_path, job, scheduler, 500, 32, 4, str(out), first_seed=1000)
    out.write_text(text)
    assert subprocess.run(["bash", "-n", str(out)]).returncode == 0
    assert array in text and ranks in text
    assert "SEED=$(( 1000 + " in text and '--seed "$SEED" --resume' in text
    assert "Launch:" in text and "Cost:" in text and "seeds 1000..1499" in text
    if scheduler == "slurm":
        assert "#SBATCH --time=04:00:00" in text
    with pytest.raises(InputError, match="did you mean 'slurm'"):
        render(job_path, job, "slrum", 5, 1, 1, "x")


def test_paper_job_files_are_valid():
    folder = os.path.join(ROOT, "jobs", "paper")
    sizes = sorted(int(f[1:-5]) for f in os.listdir(folder) if f.endswith(".toml"))
    assert sizes == [1000, 2000, 4000, 8000, 16000, 32000, 64000, 128000, 256000, 512000]
    for n in sizes:
        job = load_job(os.path.join(folder, f"N{n}.toml"))
        assert job["packing"]["n"] == n and job["physics"]["B"] == 1e-4
        assert job["md"]["dt"] == 0.005 and set(job["md"]["models"]) == {"stokes", "normal"}


def test_a_job_runs_only_what_it_asks_and_resumes(shared_tmp, comm):
    job_file = write_on_root(comm, os.path.join(shared_tmp, "small.toml"),
                             '[job]\noutput = "small_s{seed}.h5"\n[packing]\nn = 100\n'
                             '[observe]\nquantities = ["energy", "sv"]\nq_max = 4.0\n'
                             '[exact]\nmodels = ["stokes"]\nsamples = 10\n')
    assert main(["run", job_file, "--seed", "4", "--output-dir", shared_tmp]) == 0
    path = os.path.join(shared_tmp, "small_s4.h5")
    with h5py.File(path, "r") as f:
        # no K_l and no non-Stokes md: no modes; exact Stokes only; seed from --seed
        assert "modes" not in f and set(f["results"]) == {"stokes"}
        assert set(f["results/stokes"]) == {"exact"}
        assert f["packing"].attrs["seed"] == 4
        stamp = f["results/stokes/exact"].attrs["wall_seconds"]
    assert main(["run", job_file, "--seed", "4", "--output-dir", shared_tmp]) == 2  # exists
    assert main(["run", job_file, "--seed", "4", "--output-dir", shared_tmp, "--resume"]) == 0
    with h5py.File(path, "r") as f:
        assert f["results/stokes/exact"].attrs["wall_seconds"] == stamp  # not repeated
    # [job] consolidate (on by default): the job folds once at its end, and leaves one file
    assert not [name for name in os.listdir(shared_tmp) if ".grp-" in name]


def test_a_resumed_job_computes_modes_that_stopped_short_again(shared_tmp, comm):
    """A modes stage that stored fewer pairs than asked (it failed) is not done: --resume
    computes the modes again, and then the rest."""
    job_file = write_on_root(comm, os.path.join(shared_tmp, "short.toml"),
                             '[job]\noutput = "short_s{seed}.h5"\n[packing]\nn = 100\n'
                             '[modes]\nnev = 6\n[observe]\nquantities = ["modes"]\n'
                             'q_max = 4.0\n[exact]\nmodels = ["stokes"]\nsamples = 4\n')
    assert main(["run", job_file, "--seed", "1", "--output-dir", shared_tmp]) == 0
    path = os.path.join(shared_tmp, "short_s1.h5")
    if comm.rank == 0:  # what a stage that converged 2 of 6 pairs leaves, without results
        with h5py.File(path, "a") as f:
            del f["results"]
            f["modes"].attrs["n_converged"] = 2
    comm.Barrier()
    assert main(["run", job_file, "--seed", "1", "--output-dir", shared_tmp, "--resume"]) == 0
    with h5py.File(path, "r") as f:
        assert f["modes"].attrs["n_converged"] == 6 and len(f["modes/eigenvalues"]) == 6
        assert "exact" in f["results/stokes"]


def test_a_consolidated_job_leaves_one_self_contained_file(shared_tmp, comm):
    """[job] consolidate: the same datasets as the job without it, in one file."""
    from granmpi.io.generations import generation_files

    def datasets(path):
        out = {}
        with h5py.File(path, "r") as f:
            def walk(g, prefix):
                for key in g:
                    if isinstance(g[key], h5py.Group):
                        walk(g[key], f"{prefix}/{key}")
                    else:
                        out[f"{prefix}/{key}"] = g[key][()]
            walk(f, "")
        return out

    for name, flag in (("plain", "false"), ("one", "true")):
        os.makedirs(os.path.join(shared_tmp, name), exist_ok=True)
        if comm.rank == 0:
            with open(os.path.join(shared_tmp, f"{name}.toml"), "w") as f:
                f.write(f'[job]\noutput = "{name}_s{{seed}}.h5"\nconsolidate = {flag}\n'
                        '[packing]\nn = 100\n[observe]\nquantities = ["energy", "sv"]\n'
                        'q_max = 4.0\n[exact]\nmodels = ["stokes"]\nsamples = 4\n')
        comm.Barrier()
        assert main(["run", os.path.join(shared_tmp, f"{name}.toml"), "--seed", "2",
                     "--output-dir", os.path.join(shared_tmp, name)]) == 0
    plain = os.path.join(shared_tmp, "plain", "plain_s2.h5")
    one = os.path.join(shared_tmp, "one", "one_s2.h5")
    assert generation_files(plain) and generation_files(one) == []
    assert os.listdir(os.path.join(shared_tmp, "one")) == ["one_s2.h5"]
    a, b = datasets(plain), datasets(one)
    assert a.keys() == b.keys() and "/results/stokes/exact/sv" in a
    for key in a:
        assert np.array_equal(a[key], b[key], equal_nan=a[key].dtype.kind == "f"), key
    comm.Barrier()


def test_a_failing_stage_names_its_problem_not_a_command_line(shared_tmp, comm, capsys):
    """A stage's error reaches the user as the stage's own message (no stage command line
    is rebuilt), and the file keeps what the stages before it wrote."""
    job_file = os.path.join(shared_tmp, "bad_md.toml")
    if comm.rank == 0:
        with open(job_file, "w") as f:  # dt far beyond the DPD-VV stability limit
            f.write('[job]\noutput = "bad_s{seed}.h5"\n[packing]\nn = 100\n'
                    '[observe]\nquantities = ["energy"]\n'
                    '[md]\nmodels = ["stokes"]\ndt = 5.0\nsteps = 100\nequil = 0\n'
                    'sample_every = 10\n[exact]\nmodels = []\n')
    comm.Barrier()
    assert main(["run", job_file, "--output-dir", shared_tmp]) == 2
    err = capsys.readouterr().err
    assert comm.rank > 0 or ("granmpi run: error:" in err and "dt" in err
                             and "failed with status" not in err)
    with h5py.File(os.path.join(shared_tmp, "bad_s0.h5"), "r") as f:
        assert "packing" in f and "results" not in f
        assert "granmpi run" in f.attrs["command"] and "[md]" in f.attrs["job"]


@pytest.mark.parametrize("scheduler", ["slurm", "pbs", "mpirun"])
def test_committed_campaign_templates_are_current(scheduler):
    """jobs/campaign-*.sh are what ``granmpi jobs render`` writes for the paper's N = 16000."""
    job_path = "jobs/paper/N16000.toml"
    out = f"jobs/campaign-{scheduler}.sh"
    text = render(job_path, load_job(os.path.join(ROOT, job_path)), scheduler, 500, 32, 24, out)
    assert open(os.path.join(ROOT, out)).read() == text
