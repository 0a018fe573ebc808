"""One cost model: granmpi.cost, the header of rendered scripts, the paper's job files."""

import os
import subprocess

import pytest

from granmpi import cost
from granmpi.job import load_job, md_models, render

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PAPER = os.path.join(ROOT, "jobs", "paper")


def paper(n):
    return load_job(os.path.join(PAPER, f"N{n}.toml"))


def test_paper_jobs_run_dpdvv_on_ten_seeds_and_exact_on_all():
    for name in os.listdir(PAPER):
        job = load_job(os.path.join(PAPER, name))
        assert job["md"]["seeds"] == 10 and job["exact"]["models"] == ["stokes", "normal"]
        assert cost.md_samples(job, 500) == 10 and cost.md_samples(job, 500, first_seed=10) == 0
        job["job"]["seed"] = 9
        assert md_models(job) == ["stokes", "normal"]
        job["job"]["seed"] = 10
        assert md_models(job) == []


def test_campaign_cost_parts_add_up():
    job = paper(16000)
    one = cost.sample_core_seconds(job)
    without = cost.sample_core_seconds(job, with_md=False)
    assert without["md"] == 0 and one["md"] > 0 and one["exact"] == without["exact"]
    hours = cost.campaign_core_hours(job, 500)
    assert hours["md"] == pytest.approx(10 * one["md"] / 3600)
    assert hours["exact"] == pytest.approx(500 * one["exact"] / 3600)
    # the measured points are reproduced
    assert cost.pack_core_seconds(512000) == pytest.approx(2 * 649.0)
    assert cost.modes_core_seconds(64000, 50) == pytest.approx(2 * 22.75)
    assert cost.lambda_1(16000) == pytest.approx(0.0139)


@pytest.mark.parametrize("scheduler", ["slurm", "pbs", "mpirun"])
def test_rendered_script_activates_the_environment_and_prices_the_job(tmp_path, scheduler):
    job_path = os.path.join(PAPER, "N512000.toml")
    job = load_job(job_path)
    text = render(job_path, job, scheduler, 250, 32, 24, str(tmp_path / "s.sh"))
    hours = sum(cost.campaign_core_hours(job, 250).values())
    assert f"{hours:.3g} core-hours in all" in text
    assert 'VENV=${GRANMPI_VENV:-.venv}' in text and '. "$VENV/bin/activate"' in text
    assert text.index("activate") < text.index(" run ")
    # without an environment the script stops with a message, not a bare 'command not found'
    (tmp_path / "s.sh").write_text(text)
    env = dict(PATH="/usr/bin:/bin", GRANMPI_VENV=str(tmp_path / "none"),
               SLURM_ARRAY_TASK_ID="0", PBS_ARRAY_INDEX="0", PBS_O_WORKDIR=str(tmp_path),
               SLURM_SUBMIT_DIR=str(tmp_path))
    run = subprocess.run(["bash", str(tmp_path / "s.sh")], cwd=tmp_path, env=env,
                         capture_output=True, text=True)
    assert run.returncode == 2 and "granmpi not found" in run.stderr
