"""The stressed campaign's analysis: the low-q power-law fit and the finite-size fit of
Psi against analytic data, one Hessian model per summary (mixing refused by name), the
felt and naive laws and nonlinear runs in a summary, the figures and the report with an
overlay on tiny real files (granmpi pack, modes --hessian-model stressed, sample
--hessian-model stressed), and the stressed job files."""

import os
import shutil
import sys

import h5py
import numpy as np
import pytest

from granmpi.cli import main as granmpi_main
from granmpi.job import load_job

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "analysis"))

import aggregate  # noqa: E402
import campaign_report  # noqa: E402
import paper_figures  # noqa: E402


# ------------------------------------------------------------------ the fits

def test_fit_power_law_is_exact_on_a_power_law():
    q = np.geomspace(0.2, 0.8, 5)
    p, a = aggregate.fit_power_law(q, 3e-4 * q**-2.0)
    assert np.isclose(p, -2.0, rtol=1e-12) and np.isclose(a, 3e-4, rtol=1e-12)
    # non-positive and non-finite points are left out; fewer than two give nan
    p, _ = aggregate.fit_power_law(np.r_[q, 1.0, 2.0], np.r_[3e-4 * q**-2.0, 0.0, np.nan])
    assert np.isclose(p, -2.0, rtol=1e-12)
    assert np.isnan(aggregate.fit_power_law([0.5], [1.0])[0])


def _runs_with_sv(exponent, packings, noise, side=10.0, seed=0, shells=6):
    """Runs as aggregate reads them: S_v = A q^p (1 + noise) on exact shells |n|^2 = 1..6."""
    rng = np.random.default_rng(seed)
    step = 2 * np.pi / side
    n2 = np.arange(1, shells + 1)
    q = step * np.sqrt(n2)
    runs = []
    for _ in range(packings):
        sv = 2e-3 * q**exponent * (1 + noise * rng.standard_normal(len(q)))
        runs.append(dict(data=dict(sv_q=q, sv=sv, sv_exact_shell=np.ones(len(q), bool)),
                         box=np.full(3, side)))
    return runs, q


def test_sv_exponent_over_packings_recovers_a_known_power_law():
    runs, q = _runs_with_sv(-2.0, 1, 0.0)
    out = aggregate.sv_exponent(runs, shells=4)
    assert np.isclose(out["sv_exponent_mean"], -2.0, rtol=1e-12)
    assert out["sv_exponent_packings"] == 1 and np.isnan(out["sv_exponent_sem"])
    assert np.isclose(out["sv_fit_q_min"], q[0]) and np.isclose(out["sv_fit_q_max"], q[3])
    assert np.isclose(out["sv_fit_amplitude"], 2e-3, rtol=1e-12)
    # with 3 % noise per shell over 40 packings: -2 within three standard errors, and the
    # standard error is the spread of the per-packing fits over sqrt(40)
    runs, _ = _runs_with_sv(-2.0, 40, 0.03, seed=1)
    out = aggregate.sv_exponent(runs, shells=4)
    assert out["sv_exponent_packings"] == 40
    assert abs(out["sv_exponent_mean"] + 2.0) < 3 * out["sv_exponent_sem"]
    per = [aggregate.fit_power_law(r["data"]["sv_q"][:4], r["data"]["sv"][:4])[0]
           for r in runs]
    assert np.isclose(out["sv_exponent_sem"], np.std(per, ddof=1) / np.sqrt(40), rtol=1e-10)
    # the fit uses the lowest shells only: a different law above them does not matter
    for r in runs:
        r["data"]["sv"][4:] = 1.0
    assert np.isclose(aggregate.sv_exponent(runs, 4)["sv_exponent_mean"],
                      out["sv_exponent_mean"], rtol=1e-12)


def test_psi_finite_size_fit_recovers_psi_inf():
    n = np.array([1000, 2000, 4000, 8000, 16000, 32000, 64000], dtype=float)
    psi = 0.29 - 0.55 * n ** (-1 / 3)
    fit = aggregate.psi_finite_size_fit(n, psi, np.full(len(n), 1e-3))
    assert np.isclose(fit["psi_inf"], 0.29, rtol=1e-10) and np.isclose(fit["a"], -0.55,
                                                                        rtol=1e-10)
    assert fit["chi2"] < 1e-16 and fit["dof"] == 5 and fit["weighted"]
    # with Gaussian noise of the stated sems: Psi_inf within three of its errors, and the
    # error is that of weighted least squares, sqrt of the (0, 0) entry of (A^T W A)^-1
    rng = np.random.default_rng(3)
    sem = np.array([2e-3, 1e-3, 1e-3, 1e-3, 8e-4, 6e-4, 7e-4])
    noisy = psi + sem * rng.standard_normal(len(n))
    fit = aggregate.psi_finite_size_fit(n, noisy, sem)
    assert abs(fit["psi_inf"] - 0.29) < 3 * fit["psi_inf_err"]
    A = np.column_stack([np.ones(len(n)), n ** (-1 / 3)])
    cov = np.linalg.inv(A.T @ (A / sem[:, None] ** 2))
    assert np.isclose(fit["psi_inf_err"], np.sqrt(cov[0, 0]), rtol=1e-10)
    assert np.isclose(fit["a_err"], np.sqrt(cov[1, 1]), rtol=1e-10)
    # a size without a standard error (one packing): unweighted, errors from the residuals
    fit = aggregate.psi_finite_size_fit(n, noisy, np.r_[np.nan, sem[1:]])
    assert not fit["weighted"] and np.isfinite(fit["psi_inf_err"])
    assert aggregate.psi_finite_size_fit([1000], [0.2], [0.01]) is None


# ------------------------------------------------------------------ hand-made files

def _file(path, n_initial, side, hessian_model, seed, nonlinear=False, psi=0.2):
    rng = np.random.default_rng(seed)
    step = 2 * np.pi / side
    q = step * np.sqrt(np.arange(1, 6))
    lam = np.sort(rng.uniform(0.01, 4.0, 30))
    with h5py.File(path, "w") as f:
        f.attrs.update(schema="granmpi", schema_version=1)
        p = f.create_group("packing")
        p.create_dataset("positions", data=rng.uniform(0, side, (n_initial - 5, 3)))
        p.create_dataset("box", data=np.full(3, side))
        p.attrs.update(n_initial=n_initial, phi=0.74, mass=1.0, spring_constant=1.0)
        f.create_group("elastic").attrs.update(c_L=0.8, c_T=0.4)
        methods = [("exact", hessian_model)] + ([("nonlinear", "unstressed")] if nonlinear
                                                else [])
        for method, hm in methods:
            g = f.create_group(f"results/normal/{method}")
            g.create_dataset("sv_q", data=q)
            g.create_dataset("sv", data=2e-3 * q**-2 * (1 + 0.01 * rng.standard_normal(5)))
            g.create_dataset("sv_exact_shell", data=np.ones(5, bool))
            g.create_dataset("mode_eigenvalues", data=lam)
            g.create_dataset("kinetic_energy", data=1e-4 / lam)
            if method == "exact" and hm == "stressed":
                g.create_dataset("kinetic_energy_felt", data=0.9e-4 / lam)
                g.create_dataset("kinetic_energy_naive", data=1e-4 / lam / 0.158 / 2)
                g.create_dataset("kinetic_energy_expected", data=1e-4 / lam)
            g.attrs.update(B=1e-4, eta_s=0.158, eta_n=0.158, eta_t=0.158, mass=1.0,
                           spring_constant=1.0, n_samples=10, hessian_model=hm,
                           psi_mean=psi + 0.002 * rng.standard_normal())
    return path


def test_aggregate_refuses_to_mix_hessian_models(tmp_path, capsys):
    a = _file(str(tmp_path / "stressed0.h5"), 200, 6.0, "stressed", 0)
    b = _file(str(tmp_path / "paper0.h5"), 200, 6.0, "unstressed", 1)
    assert aggregate.main([a, b, "-o", str(tmp_path / "s.h5")]) == 1
    err = capsys.readouterr().err
    assert "stressed0.h5" in err and "paper0.h5" in err and "hessian_model" in err
    assert "--overlay" in err and not (tmp_path / "s.h5").exists()


def test_summary_keeps_the_hessian_model_and_the_nonlinear_runs(tmp_path):
    stressed = [_file(str(tmp_path / f"st{n}_{s}.h5"), n, 6.0 * (n / 200) ** (1 / 3),
                      "stressed", 10 * n + s, nonlinear=True, psi=0.3 - 0.5 * n ** (-1 / 3))
                for n in (200, 400, 800) for s in range(3)]
    out = str(tmp_path / "stressed.h5")
    assert aggregate.main([*stressed, "-o", out]) == 0
    s = aggregate.read_summary(out)
    assert s["hessian_model"] == "stressed"
    with h5py.File(out, "r") as f:
        assert f.attrs["hessian_model"] == "stressed"
    d, a = s["groups"][("normal", "exact", 400)]
    assert a["hessian_model"] == "stressed" and a["n_packings"] == 3
    # the felt and naive laws binned as K_l (0.9 and 1 / (2 eta_n) of it, exactly)
    ok = np.isfinite(d["k_mean"])
    assert np.allclose(d["k_felt_mean"][ok], 0.9 * d["k_mean"][ok], rtol=1e-12)
    assert np.allclose(d["k_naive_mean"][ok], d["k_mean"][ok] / 0.316, rtol=1e-12)
    assert len(d["modes_k_felt"]) == len(d["modes_k_naive"]) == 30
    assert abs(a["sv_exponent_mean"] + 2) < 0.05 and a["sv_exponent_packings"] == 3
    # the nonlinear runs (eq. 1: no Hessian model) join as their own method
    assert ("normal", "nonlinear", 400) in s["groups"]
    assert "hessian_model" not in s["groups"][("normal", "nonlinear", 400)][1]
    fits = aggregate.psi_fits(s)
    assert set(fits) == {("normal", "exact"), ("normal", "nonlinear")}
    assert abs(fits[("normal", "exact")]["psi_inf"] - 0.3) < 5 * fits[("normal", "exact")][
        "psi_inf_err"] + 0.01
    # a summary without the attribute (written before it existed) reads as unstressed
    with h5py.File(out, "a") as f:
        del f.attrs["hessian_model"]
    assert aggregate.read_summary(out)["hessian_model"] == "unstressed"


# ------------------------------------------------------------------ tiny real files

@pytest.fixture(scope="module")
def tiny(module_tmp):
    """Two packings at N = 100 and 200: stressed files (K's modes, the stressed sampler)
    and copies of the same packings with the paper's H, normal model, 20 samples."""
    out = {"stressed": [], "unstressed": []}
    for n in (100, 200):
        for seed in range(2):
            base = os.path.join(module_tmp, f"pack_N{n}_s{seed}.h5")
            assert granmpi_main(["pack", "-n", str(n), "--seed", str(seed), "-o", base]) == 0
            for hm in ("stressed", "unstressed"):
                path = os.path.join(module_tmp, f"{hm}_N{n}_s{seed}.h5")
                if _rank() == 0:
                    shutil.copy(base, path)
                _barrier()
                assert granmpi_main(["modes", path, "--hessian-model", hm, "--nev", "all",
                                     "--method", "dense", "--store-vectors"]) == 0
                assert granmpi_main(["sample", path, "--hessian-model", hm, "--model",
                                     "normal", "--samples", "20", "--q-max", "3.5",
                                     "--seed", str(seed)]) == 0
                out[hm].append(path)
    return out


def _rank():
    from mpi4py import MPI
    return MPI.COMM_WORLD.rank


def _barrier():
    from mpi4py import MPI
    MPI.COMM_WORLD.Barrier()


def test_stressed_figures_and_report_with_an_overlay(tiny, module_tmp, comm):
    with h5py.File(tiny["stressed"][0], "r") as f:
        g = f["results/normal/exact"]
        assert g.attrs["hessian_model"] == "stressed" and f["modes"].attrs["hessian"] == \
            "stressed"
        assert "kinetic_energy_felt" in g and "kinetic_energy_naive" in g
    st = os.path.join(module_tmp, f"stressed{comm.rank}.h5")
    un = os.path.join(module_tmp, f"paper{comm.rank}.h5")
    assert aggregate.main([*tiny["stressed"], "-o", st]) == 0
    assert aggregate.main([*tiny["unstressed"], "-o", un]) == 0
    s, u = aggregate.read_summary(st), aggregate.read_summary(un)
    assert s["hessian_model"] == "stressed" and u["hessian_model"] == "unstressed"
    d, a = s["groups"][("normal", "exact", 200)]
    assert "k_felt_mean" in d and "k_naive_mean" in d and a["sv_exponent_packings"] == 2
    figs = os.path.join(module_tmp, f"figs{comm.rank}")
    assert paper_figures.main([st, "--overlay", un, "--out", figs]) == 0
    for name in ("fig1_kinetic_energy", "fig3_structure_factor", "fig3_collapse",
                 "fig4_psi_finite_size"):
        assert os.path.getsize(os.path.join(figs, f"{name}.png")) > 2000, name
    # without the overlay too, and a missing overlay is named
    assert paper_figures.main([st, "--out", figs + "-alone"]) == 0
    assert paper_figures.main([st, "--overlay", un + ".missing", "--out", figs]) == 1
    text = campaign_report.report(s, overlay=u)
    assert "Hessian model: stressed K" in text and "overlaid: unstressed H" in text
    for heading in ("K_l against the felt and the naive laws", "Low-q exponent of S_v",
                    "Psi_inf ="):
        assert heading in text, heading
    felt = [ln for ln in text.splitlines() if ln.startswith("| 200 | normal |")]
    assert len(felt) == 1
    # K_l of the stressed sampler follows the felt law (pooled over 2 x 597 modes, 20
    # samples each: about 1 within a few per cent), and not the naive one at low omega
    ratio = float(felt[0].split("|")[3].split("±")[0])
    assert abs(ratio - 1) < 0.05
    out = os.path.join(module_tmp, f"report{comm.rank}.md")
    assert campaign_report.main([st, "--overlay", un, "-o", out]) == 0
    assert "unstressed H (the paper's)" in open(out).read()


# ------------------------------------------------------------------ the job files

def test_stressed_jobs_mirror_the_mini_jobs():
    script = open(os.path.join(ROOT, "jobs", "mini", "campaign.sh")).read()
    line = next(ln for ln in script.splitlines() if ln.startswith("SIZES="))
    sizes = [int(e.split(":")[0]) for e in line.split('"')[1].split()]
    assert sorted(sizes) == [1000, 2000, 4000, 8000, 16000, 32000, 64000]
    for n in sizes:
        mini = load_job(os.path.join(ROOT, "jobs", "mini", f"N{n}.toml"))
        job = load_job(os.path.join(ROOT, "jobs", "stressed", f"N{n}.toml"))
        assert job["packing"] == mini["packing"] and job["job"]["seed"] == mini["job"]["seed"]
        assert job["modes"]["hessian_model"] == job["exact"]["hessian_model"] == "stressed"
        # the mini job stores every mode at N = 1000; the stressed one the 200 lowest (the
        # reduced method's n would otherwise be the whole spectrum)
        assert job["modes"]["nev"] == (200 if n == 1000 else mini["modes"]["nev"])
        assert job["exact"]["samples"] == mini["exact"]["samples"]
        # 0.35 at N = 64000, where 512 modes of K reach 0.32 and 0.35 and 1024 do not fit
        # two jobs side by side in 24 GiB
        assert job["exact"]["reduced_tol"] == (0.35 if n == 64000 else 0.3)
        assert job["exact"]["expected_sv"] == "lowest"
        assert set(job["exact"]["models"]) == {"stokes", "normal"}
        assert "modes" in job["observe"]["quantities"]  # K's vectors are stored
        assert job["job"]["output"].startswith("stressed_N{n}")
    wrapper = open(os.path.join(ROOT, "jobs", "stressed", "campaign.sh")).read()
    assert "jobs/mini/campaign.sh" in wrapper and "JOBS=" in wrapper and "NAME=" in wrapper
    # its own sizes: every size of the mini campaign, fewer packings at 32000
    line = next(ln for ln in wrapper.splitlines() if ln.startswith("export SIZES="))
    own = [int(e.split(":")[0]) for e in line.split('"')[1].split()]
    assert sorted(own) == sorted(sizes)
    for word in ("Launch:", "Cost:", "Resume:"):
        assert word in wrapper
    assert "stressed-campaign:" in open(os.path.join(ROOT, "Makefile")).read()


def test_a_job_with_modes_of_another_hessian_is_refused():
    from granmpi.errors import InputError
    from granmpi.job import parse_job

    with pytest.raises(InputError, match=r"\[modes\] hessian_model"):
        parse_job(dict(packing=dict(n=100), exact=dict(models=["normal"],
                                                       hessian_model="stressed")))
    job = parse_job(dict(packing=dict(n=100), modes=dict(hessian_model="stressed"),
                         exact=dict(models=["normal"], hessian_model="stressed")))
    assert job["modes"]["hessian_model"] == "stressed"
