"""Job templates and analysis scripts run and say the right things."""

import os
import subprocess
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "analysis"))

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


@pytest.mark.parametrize("script", ["pack-slurm.sh", "pack-mpirun.sh"])
def test_job_templates_are_valid_bash(script):
    path = os.path.join(ROOT, "jobs", script)
    assert subprocess.run(["bash", "-n", path]).returncode == 0
    text = open(path).read()
    assert "Launch:" in text and "Cost:" in text and " pack -n " in text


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
