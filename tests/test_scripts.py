"""Job templates and analysis scripts run and say the right things."""

import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "analysis"))

import md_report  # noqa: E402
import packing_report  # noqa: E402


def test_packing_report_reads_real_files(comm, shared_tmp, capsys):
    from granmpi.cli import main

    path = os.path.join(shared_tmp, "p.h5")
    assert main(["pack", "-n", "250", "--seed", "2", "-o", path]) == 0
    comm.Barrier()
    csv_path = os.path.join(shared_tmp, f"report{comm.rank}.csv")
    assert packing_report.main([os.path.join(shared_tmp, "*.h5"), "--csv", csv_path]) == 0
    out = capsys.readouterr().out
    row = packing_report.read_report(path)
    import h5py

    with h5py.File(path, "r") as f:
        m = f["packing/contacts"].shape[0]
        n = f["packing/positions"].shape[0]
        assert row["z_from_contacts"] == pytest.approx(f["packing"].attrs["z"])
    assert row["z_from_contacts"] == 2 * m / n and row["min_contacts_found"] >= 4
    assert f"z = {2 * m / n:.4f}" in out
    assert open(csv_path).readline().startswith("n_initial,") and path in open(csv_path).read()
    bad = os.path.join(shared_tmp, f"bad{comm.rank}.h5")
    np.save(bad + ".npy", np.zeros(3))
    assert packing_report.main([bad + ".npy"]) == 1


@pytest.mark.parametrize("script, command", [("pack-slurm.sh", " pack -n "),
                                             ("pack-mpirun.sh", " pack -n "),
                                             ("md-slurm.sh", " md "), ("md-mpirun.sh", " md ")])
def test_job_templates_are_valid_bash(script, command):
    path = os.path.join(ROOT, "jobs", script)
    assert subprocess.run(["bash", "-n", path]).returncode == 0
    text = open(path).read()
    assert "Launch:" in text and "Cost:" in text and command in text


def test_bstar_scan_job_lines(tmp_path):
    """The B* scan's streams: the points the docs name, overridable, bad streams refused."""
    path = os.path.join(ROOT, "jobs", "linearity", "bstar.sh")
    assert subprocess.run(["bash", "-n", path]).returncode == 0

    def lines(stream, **env):
        out = subprocess.run(["bash", path, str(tmp_path), stream], capture_output=True,
                             text=True, env=dict(os.environ, DRY="1", **env))
        return out.returncode, out.stdout.splitlines()

    rc, got = lines("n2000")
    assert rc == 0 and len(got) == 3
    assert all(" -n 2000 " in g and "--noise-seeds 7 8" in g and "--quench-every 5000" in g
               and "--B 1e-10 3e-10 1e-9" in g and g.endswith(f"n2000_s{i}.json")
               for i, g in zip((1, 2, 3), got))
    rc, got = lines("phi8000")
    assert rc == 0 and len(got) == 6 and sum("--phi 0.66" in g for g in got) == 3
    rc, got = lines("n32000", RANKS="3", SEEDS="2", BS="1e-8")
    assert rc == 0 and got == [g for g in got if g.startswith("mpirun --oversubscribe -n 3 ")]
    assert len(got) == 1 and "--B 1e-8 -o" in got[0] and "--noise-seeds 7 --nev" in got[0]
    assert lines("n999")[0] == 2


@pytest.mark.serial_only
def test_mpirun_template_makes_distinct_samples(tmp_path):
    env = dict(os.environ, N="200", SAMPLES="2", RANKS="2", OMPI_ALLOW_RUN_AS_ROOT="1",
               OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", GRANMPI=f"{sys.executable} -m granmpi")
    r = subprocess.run(["bash", os.path.join(ROOT, "jobs", "pack-mpirun.sh")], cwd=tmp_path,
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    made = sorted(os.listdir(tmp_path / "packings"))
    assert made == ["N200_phi0.74_s0.h5", "N200_phi0.74_s1.h5"]
    a, b = (packing_report.read_report(str(tmp_path / "packings" / m)) for m in made)
    assert a["energy_per_particle"] != b["energy_per_particle"]


@pytest.mark.serial_only
def test_md_template_runs_modes_md_and_resumes(tmp_path):
    """md-mpirun.sh on two packings: modes, md, the report; a re-run skips finished files."""
    from granmpi.cli import main

    files = [str(tmp_path / f"p{i}.h5") for i in range(2)]
    for i, path in enumerate(files):
        assert main(["pack", "-n", "80", "--seed", str(i), "-o", path]) == 0
    env = dict(os.environ, RANKS="2", MODEL="stokes", STEPS="2000", NEV="12",
               EXTRA="--equil 200 --sv-every 100 --psi-every 100",
               OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               GRANMPI=f"{sys.executable} -m granmpi", PYTHON=sys.executable)
    script = os.path.join(ROOT, "jobs", "md-mpirun.sh")
    r = subprocess.run(["bash", script, *files], env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    stamps = [os.path.getmtime(p) for p in files]
    r = subprocess.run(["bash", script, *files], env=env, capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0 and [os.path.getmtime(p) for p in files] == stamps
    figure = str(tmp_path / "md.png")
    assert md_report.main([*files, "--figure", figure]) == 0
    assert os.path.getsize(figure) > 1000
    models = [(m, method) for p in files for m, method, _, _ in md_report.runs(p)]
    assert models == [("stokes", "md"), ("stokes", "md")]
    assert main(["sample", files[0], "--model", "stokes", "--samples", "20"]) == 0
    assert md_report.main([files[0]]) == 0
    assert [method for _, method, _, _ in md_report.runs(files[0])] == ["md", "exact"]
