"""Analysis scripts: aggregation across sizes against numpy on hand-made files, bad
inputs refused by name, the exact sampler's snapshot against eq. 16 computed
directly, the collapse ratio on two small sizes, the figures and the report, and
the mini campaign's driver end to end at toy sizes."""

import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from granmpi.job import load_job, parse_job, run_job
from granmpi.log import get_logger
from granmpi.post import AggregateError, read_summary, summarise

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "analysis"))

import aggregate  # noqa: E402
import campaign_report  # noqa: E402
import paper_figures  # noqa: E402


# ------------------------------------------------------------------ hand-made files

def _result_file(path, n_initial, n, side, B=1e-4, seed=0, sv_shells=2, schema_version=1,
                 models=("normal",), c=(0.8, 0.4), c_stressed=None):
    """A granmpi result file with known numbers: /packing, /elastic, /results/<model>/exact.

    S_v groups: the first ``sv_shells`` exact shells |n|^2 = 1, 2, ... then bins of
    width 2 pi / L centred at (j + 1/2) 2 pi / L, j = 2, 3; the values are drawn from
    ``seed`` so that every file differs. ``c_stressed``: the stressed K's (c_L, c_T) in
    /elastic too.
    """
    rng = np.random.default_rng(seed)
    step = 2 * np.pi / side
    q = np.concatenate([step * np.sqrt(np.arange(1, sv_shells + 1)),
                        step * (np.arange(2, 4) + 0.5)])
    exact = np.arange(len(q)) < sv_shells
    lam = np.sort(rng.uniform(0.01, 4.0, 25))
    with h5py.File(path, "w") as f:
        f.attrs.update(schema="granmpi", schema_version=schema_version)
        p = f.create_group("packing")
        p.create_dataset("positions", data=rng.uniform(0, side, (n, 3)))
        p.create_dataset("box", data=np.full(3, side))
        p.attrs.update(n_initial=n_initial, phi=0.74, mass=1.0, spring_constant=1.0)
        e = f.create_group("elastic")
        e.attrs.update(c_L=c[0], c_T=c[1], bulk_modulus=0.5, shear_modulus=0.2)
        if c_stressed is not None:
            e.attrs.update(c_L_stressed=c_stressed[0], c_T_stressed=c_stressed[1])
        for model in models:
            g = f.create_group(f"results/{model}/exact")
            g.create_dataset("sv_q", data=q)
            g.create_dataset("sv", data=rng.uniform(1e-3, 2e-3, len(q)))
            g.create_dataset("sv_expected", data=rng.uniform(1e-3, 2e-3, len(q)))
            g.create_dataset("sv_exact_shell", data=exact)
            g.create_dataset("mode_eigenvalues", data=lam)
            g.create_dataset("kinetic_energy", data=rng.uniform(1e-4, 1e-3, len(lam)))
            g.create_dataset("psi_hist", data=rng.integers(0, 50, 40))
            g.create_dataset("psi_hist_edges", data=np.linspace(-1, 1, 41))
            g.attrs.update(B=B, eta_s=0.158, eta_n=0.158, eta_t=0.158, mass=1.0,
                           spring_constant=1.0, n_samples=10, psi_mean=rng.uniform(0.1, 0.3))
    return path


@pytest.fixture
def handmade(tmp_path):
    small = [_result_file(str(tmp_path / f"a{s}.h5"), 1000, 990 + s, 9.0, seed=s)
             for s in range(3)]
    # the large size: one file with an extra exact shell, so the grids differ in length
    large = [_result_file(str(tmp_path / f"b{s}.h5"), 8000, 7990, 18.0, seed=10 + s,
                          sv_shells=2 + s) for s in range(2)]
    return small, large


def test_aggregate_across_sizes_against_numpy(handmade, tmp_path):
    small, large = handmade
    out = str(tmp_path / "summary.h5")
    assert aggregate.main([*small, *large, "-o", out]) == 0
    s = read_summary(out)
    assert set(s["groups"]) == {("normal", "exact", 1000), ("normal", "exact", 8000)}
    with h5py.File(out, "r") as f:
        assert f["normal/exact/N1000"].attrs["N"] == 1000
        assert f["normal/exact/N8000"].attrs["n_packings"] == 2
    for files, n in ((small, 1000), (large, 8000)):
        d, a = s["groups"][("normal", "exact", n)]
        sv = [h5py.File(p, "r")["results/normal/exact/sv"][()] for p in files]
        # the first two exact shells are in every file: plain mean and sem over files
        both = np.array([x[:2] for x in sv])
        assert np.allclose(d["sv_mean"][:2], both.mean(axis=0), rtol=1e-12)
        assert np.allclose(d["sv_sem"][:2], both.std(axis=0, ddof=1) / np.sqrt(len(files)),
                           rtol=1e-12)
        psi = [h5py.File(p, "r")["results/normal/exact"].attrs["psi_mean"] for p in files]
        assert np.isclose(a["psi_mean"], np.mean(psi), rtol=1e-12)
        counts = np.sum([h5py.File(p, "r")["results/normal/exact/psi_hist"][()] for p in files],
                        axis=0)
        assert np.array_equal(d["psi_hist_counts"], counts)
        assert np.isclose(np.sum(d["psi_hist"] * np.diff(d["psi_hist_edges"])), 1.0)
        assert a["n_samples"] == 10 * len(files)
    # the third exact shell (|n|^2 = 3) exists only in the second large file: its own value
    d, _ = s["groups"][("normal", "exact", 8000)]
    third = np.flatnonzero(d["sv_exact_shell"] & (d["sv_index"] == 3))
    assert len(third) == 1 and d["sv_packings"][third[0]] == 1
    with h5py.File(large[1], "r") as f:
        assert np.isclose(d["sv_mean"][third[0]], f["results/normal/exact/sv"][2])
    # the bins (j = 2, 3) match across the files although their positions in the grid differ
    bins = np.flatnonzero(~d["sv_exact_shell"])
    assert list(d["sv_index"][bins]) == [2, 3]
    b0 = [h5py.File(p, "r")["results/normal/exact/sv"][()][~h5py.File(p, "r")[
        "results/normal/exact/sv_exact_shell"][()]][0] for p in large]
    assert np.isclose(d["sv_mean"][bins[0]], np.mean(b0), rtol=1e-12)
    # the collapse ratio: per file S_v(q_1) q_1^2 over the law of its own moduli, averaged
    t = s["collapse"][("normal", "exact")]
    ratios = []
    for p in small:
        with h5py.File(p, "r") as f:
            g, e = f["results/normal/exact"], f["elastic"].attrs
            q1 = g["sv_q"][0]
            ratios.append(g["sv"][0] * q1**2 * 0.158 / 1e-4 / (1 / e["c_L"]**2 + 2 / e["c_T"]**2))
    assert np.isclose(t["ratio"][0], np.mean(ratios), rtol=1e-12)
    assert np.isclose(t["ratio_sem"][0], np.std(ratios, ddof=1) / np.sqrt(3), rtol=1e-12)
    # K_l: the lowest bin's mean over files of each file's mean in that bin
    d, _ = s["groups"][("normal", "exact", 1000)]
    edges, per_file = d["omega_edges"], []
    for p in small:
        with h5py.File(p, "r") as f:
            om = np.sqrt(f["results/normal/exact/mode_eigenvalues"][()])
            k = f["results/normal/exact/kinetic_energy"][()]
            first = (om >= edges[0]) & (om < edges[1])
            per_file.append(k[first].mean() if first.any() else np.nan)
    per_file = np.array(per_file)
    assert np.isclose(d["k_mean"][0], np.nanmean(per_file), rtol=1e-12)
    assert np.allclose(d["k_theory"], 1e-4 / (2 * 0.158 * d["omega"] ** 2), rtol=1e-12)


def test_collapse_and_report_with_the_stressed_sound_speeds(handmade, tmp_path):
    from granmpi.post.summary import collapse_lines
    from granmpi.theory import sv_low_q

    speeds = [(0.75, 0.30), (0.72, 0.32), (0.70, 0.29)]
    files = [_result_file(str(tmp_path / f"s{s}.h5"), 1000, 990 + s, 9.0, seed=s,
                          c_stressed=speeds[s]) for s in range(3)]
    out = str(tmp_path / "stressed.h5")
    assert aggregate.main([*files, "-o", out]) == 0
    s = read_summary(out)
    t = s["collapse"][("normal", "exact")]
    by_law = {"": [], "_stressed": []}
    expected = {"": [], "_stressed": []}
    for p, (cl, ct) in zip(files, speeds):
        with h5py.File(p, "r") as f:
            g = f["results/normal/exact"]
            q1, sv, sv_exp = g["sv_q"][0], g["sv"][0], g["sv_expected"][0]
        for tag, (a, b) in (("", (0.8, 0.4)), ("_stressed", (cl, ct))):
            law = sv_low_q(q1, a, b, 1e-4, 1.0, 0.158, 1.0)
            by_law[tag].append(sv / law)
            expected[tag].append(sv_exp / law)
    for tag, key in (("", "ratio"), ("_stressed", "stressed_ratio")):
        assert np.isclose(t[key][0], np.mean(by_law[tag]), rtol=1e-12)
        assert np.isclose(t[f"{key}_sem"][0], np.std(by_law[tag], ddof=1) / np.sqrt(3),
                          rtol=1e-12)
        assert np.isclose(t[f"expected_{key}"][0], np.mean(expected[tag]), rtol=1e-12)
        assert np.isclose(t[f"expected_{key}_sem"][0],
                          np.std(expected[tag], ddof=1) / np.sqrt(3), rtol=1e-12)
    # the stressed (softer) sound speeds make a larger law: a smaller ratio
    assert t["stressed_ratio"][0] < t["ratio"][0]
    _, a = s["groups"][("normal", "exact", 1000)]
    for i, key in enumerate(("c_L_stressed", "c_T_stressed")):
        values = [c[i] for c in speeds]
        assert np.isclose(a[f"{key}_mean"], np.mean(values), rtol=1e-12)
        assert np.isclose(a[f"{key}_sem"], np.std(values, ddof=1) / np.sqrt(3), rtol=1e-12)
    assert np.isclose(a["c_L_mean"], 0.8) and np.isclose(a["c_T_mean"], 0.4)
    lines = campaign_report.collapse_table(s)
    assert lines[2].endswith("| exact ratio, stressed law |")
    row = next(line for line in lines if line.startswith("| 1000 | "))
    m, e = t["expected_stressed_ratio"][0], t["expected_stressed_ratio_sem"][0]
    assert row.endswith(f"| {m:.4f} ± {e:.4f} |")
    assert any("stressed K's own sound speeds" in line for line in lines)
    assert any(f"{m:.4f} +- {e:.4f}" in line for line in collapse_lines(s))
    # files without them: no stressed columns, attributes or words
    small, _ = handmade
    plain = str(tmp_path / "plain.h5")
    assert aggregate.main([*small, "-o", plain]) == 0
    p = read_summary(plain)
    assert not [k for k in p["collapse"][("normal", "exact")] if "stressed" in k]
    assert "c_L_stressed_mean" not in p["groups"][("normal", "exact", 1000)][1]
    assert "stressed" not in "\n".join(campaign_report.collapse_table(p) + collapse_lines(p))


def test_aggregate_names_a_file_of_another_B(handmade, tmp_path, capsys):
    small, large = handmade
    odd = _result_file(str(tmp_path / "odd_B.h5"), 8000, 7990, 18.0, B=1e-5, seed=7)
    out = str(tmp_path / "s.h5")
    assert aggregate.main([*small, *large, odd, "-o", out]) == 1
    err = capsys.readouterr().err
    assert "odd_B.h5" in err and "B = 1e-05" in err
    assert not os.path.exists(out)


@pytest.mark.parametrize("case", ["no_results", "truncated", "schema_version", "not_granmpi",
                                  "missing", "checkpoint"])
def test_aggregate_refuses_bad_input(handmade, tmp_path, capsys, case):
    small, _ = handmade
    bad = str(tmp_path / f"{case}.h5")
    if case == "no_results":
        _result_file(bad, 1000, 990, 9.0)
        with h5py.File(bad, "r+") as f:
            del f["results"]
    elif case == "truncated":
        _result_file(bad, 1000, 990, 9.0)
        size = os.path.getsize(bad)
        with open(bad, "r+b") as f:
            f.truncate(size // 3)
    elif case == "schema_version":
        _result_file(bad, 1000, 990, 9.0, schema_version=2)
    elif case == "not_granmpi":
        with h5py.File(bad, "w") as f:
            f.attrs["schema"] = "something-else"
    elif case == "checkpoint":  # what a glob over an unfinished campaign also matches
        with h5py.File(bad, "w") as f:
            f.attrs.update(schema="granmpi", schema_version=1)
            f.create_group("checkpoint")
    out = str(tmp_path / "s.h5")
    assert aggregate.main([*small, bad, "-o", out]) == 1
    assert os.path.basename(bad) in capsys.readouterr().err
    assert not os.path.exists(out)
    assert paper_figures.main([*small, bad, "--out", str(tmp_path / "f")]) == 1


def test_aggregate_needs_files(capsys):
    with pytest.raises(SystemExit) as exc:
        aggregate.main(["-o", "x.h5"])
    assert exc.value.code != 0
    with pytest.raises(AggregateError, match="no result files"):
        summarise([])


def test_aggregate_names_a_file_missing_a_group(tmp_path, capsys):
    both = _result_file(str(tmp_path / "both.h5"), 1000, 990, 9.0, models=("stokes", "normal"))
    one = _result_file(str(tmp_path / "only_normal.h5"), 1000, 990, 9.0, seed=1)
    out = str(tmp_path / "s.h5")
    assert aggregate.main([both, one, "-o", out]) == 0
    assert "only_normal.h5" in capsys.readouterr().err
    s = read_summary(out)
    assert s["groups"][("stokes", "exact", 1000)][1]["n_packings"] == 1
    assert s["groups"][("normal", "exact", 1000)][1]["n_packings"] == 2


# ------------------------------------------------------------------ real runs, two sizes

def _job(n, nev, samples, seed):
    return parse_job(dict(
        job=dict(output="an_N{n}_s{seed}.h5", seed=seed), packing=dict(n=n), modes=dict(nev=nev),
        observe=dict(q_max=3.0),
        exact=dict(models=["stokes", "normal"], samples=samples, expected_sv="lowest",
                   snapshot=True)))


@pytest.fixture(scope="module")
def runs(module_tmp):
    """Three packings at each of two small sizes, exact sampler, snapshots."""
    from mpi4py import MPI

    comm, log = MPI.COMM_WORLD, get_logger(MPI.COMM_WORLD)
    paths = {}
    for n, nev in ((300, 0), (600, 30)):
        paths[n] = [run_job(comm, _job(n, nev, 60, seed), log, folder=module_tmp)
                    for seed in range(3)]
    return paths


def _eq16(velocity, contacts, n):
    """Paper eq. 16 directly: Psi_i = (1/N_i) sum_{j in contacts of i} vhat_i . vhat_j."""
    vhat = velocity / np.linalg.norm(velocity, axis=1)[:, None]
    total, count = np.zeros(n), np.zeros(n)
    for i, j in contacts:
        d = vhat[i] @ vhat[j]
        total[i] += d
        total[j] += d
        count[i] += 1
        count[j] += 1
    return total / count


def test_snapshot_psi_is_eq16(runs):
    for path in runs[300][:1] + runs[600][:1]:
        with h5py.File(path, "r") as f:
            contacts = f["packing/contacts"][()]
            n = len(f["packing/positions"])
            for model in ("stokes", "normal"):
                g = f[f"results/{model}/exact"]
                v, psi = g["velocity_snapshot"][()], g["psi_snapshot"][()]
                assert v.shape == (n, 3) and np.all(np.linalg.norm(v, axis=1) > 0)
                assert np.allclose(psi, _eq16(v, contacts, n), rtol=0, atol=1e-12)
                # the histogram counts every particle at every sample
                assert g["psi_hist"][()].sum() == g.attrs["n_psi_samples"] * n


def test_lowest_expected_sv_against_dense_pseudo_inverse(runs):
    """sv_expected at |n|^2 = 1 = (B k / (m eta_n N)) sum_{a, n} w^H H^+ w / count, densely."""
    from granmpi.operators import to_dense, assemble_hessian
    from granmpi.io import read_packing
    from mpi4py import MPI

    path = runs[300][0]
    packing = read_packing(MPI.COMM_WORLD, path)
    H = assemble_hessian(packing)
    h = to_dense(H)
    H.destroy()
    with h5py.File(path, "r") as f:
        x, box = f["packing/positions"][()], f["packing/box"][()]
        g = f["results/normal/exact"]
        expected, exact = g["sv_expected"][()], g["sv_exact_shell"][()]
    hp = np.linalg.pinv(h, rcond=1e-10, hermitian=True)
    n = len(x)
    acc = 0.0
    shell = [v for v in ((1, 0, 0), (0, 1, 0), (0, 0, 1))]
    for nv in shell:
        phase = np.exp(-2j * np.pi * (x / box) @ np.array(nv, dtype=float))
        for a in range(3):
            w = np.zeros((n, 3), dtype=complex)
            w[:, a] = phase
            w = w.ravel()
            acc += np.real(np.conj(w) @ hp @ w)
    reference = 1e-4 * 1.0 / (1.0 * 0.158 * n) * acc / len(shell)
    assert np.isclose(expected[0], reference, rtol=1e-7)
    assert np.all(np.isnan(expected[1:])) and exact[0]


def test_collapse_ratio_is_one_within_its_error(runs, module_tmp, comm):
    """S_v q^2 / law at q_1 = 2 pi / L: 1 up to a finite-q correction that shrinks with q_1.

    The exact ratio (noise-free per packing) is 1 + about 0.035 (q_1 sigma)^2 (measured
    from N = 150 to 64000, docs/campaign-mini.md): +4 % at N = 300, +2 % at N = 600.
    """
    out = os.path.join(module_tmp, f"collapse{comm.rank}.h5")
    assert aggregate.main([*runs[300], *runs[600], "-o", out]) == 0
    t = read_summary(out)["collapse"][("normal", "exact")]
    assert list(t["N"]) == [300, 600] and list(t["n_packings"]) == [3, 3]
    for i in range(2):
        # sampled: an unbiased estimate of the exact ratio, within three standard errors
        assert abs(t["ratio"][i] - t["expected_ratio"][i]) < 3 * t["ratio_sem"][i]
        # exact: the low-q law at the lowest shell, to a correction of a few per cent
        assert abs(t["expected_ratio"][i] - 1) < 0.06
        assert 0 < t["expected_ratio_sem"][i] < 0.03
    # ... that shrinks towards the continuum limit, about as q_1^2
    assert abs(t["expected_ratio"][1] - 1) < abs(t["expected_ratio"][0] - 1)
    # and the sampled ratio of the larger size is 1 within its error bar and that correction
    assert abs(t["ratio"][1] - 1) < 3 * t["ratio_sem"][1] + abs(t["expected_ratio"][1] - 1)


def test_figures_and_report_from_a_summary(runs, module_tmp, comm):
    out = os.path.join(module_tmp, f"summary{comm.rank}.h5")
    assert aggregate.main([*runs[300], *runs[600], "-o", out]) == 0
    figs = os.path.join(module_tmp, f"figs{comm.rank}")
    assert paper_figures.main([out, "--out", figs, "--snapshot-n", "600"]) == 0
    for name in ("fig1_kinetic_energy", "fig2_alignment", "fig2_alignment_average",
                 "fig2_psi_distribution", "fig3_structure_factor", "fig3_collapse"):
        for ext in ("png", "pdf"):
            assert os.path.getsize(os.path.join(figs, f"{name}.{ext}")) > 2000, name
    # the snapshot drawn is the one of the size asked for
    s = read_summary(out)
    d, a = s["groups"][("normal", "exact", 600)]
    with h5py.File(a["snapshot_file"], "r") as f:
        assert np.array_equal(d["snapshot_psi"], f["results/normal/exact/psi_snapshot"][()])
    # result files straight to figures (aggregated on the fly) keep working
    assert paper_figures.main([*runs[300], "--out", figs + "-direct"]) == 0
    text = campaign_report.report(s)
    for n in (300, 600):
        row = [line for line in text.splitlines() if line.startswith(f"| {n} | ")]
        assert len(row) == 4  # collapse, theory, Psi, time tables


def test_finite_q_fit_recovers_a_known_correction():
    q = np.array([0.2, 0.5, 0.8, 1.1])
    sem = np.array([0.01, 0.02, 0.01, 0.03])
    t = dict(q=q, expected_ratio=1 + 0.035 * q**2, expected_ratio_sem=sem)
    a, da, chi2, dof = campaign_report.finite_q_fit(t)
    assert np.isclose(a, 0.035, rtol=1e-12) and chi2 < 1e-20 and dof == 3
    # the weighted least-squares error of a one-parameter fit through the origin
    assert np.isclose(da, 1 / np.sqrt(np.sum(q**4 / sem**2)), rtol=1e-12)


# ------------------------------------------------------------------ the campaign files

def test_mini_campaign_covers_what_the_paper_protocol_needs():
    sizes = {}
    script = open(os.path.join(ROOT, "jobs", "mini", "campaign.sh")).read()
    line = next(ln for ln in script.splitlines() if ln.startswith("SIZES="))
    for entry in line.split('"')[1].split():
        n, packings = map(int, entry.split(":"))
        sizes[n] = packings
        job = load_job(os.path.join(ROOT, "jobs", "mini", f"N{n}.toml"))
        assert job["packing"]["n"] == n and job["exact"]["expected_sv"] == "lowest"
        assert set(job["exact"]["models"]) == {"stokes", "normal"}
    assert len(sizes) >= 6 and min(sizes) == 1000 and max(sizes) == 64000
    assert all(p >= 8 for n, p in sizes.items() if n <= 16000) and sizes[64000] >= 2
    assert load_job(os.path.join(ROOT, "jobs", "mini", "N16000.toml"))["exact"]["snapshot"]
    assert load_job(os.path.join(ROOT, "jobs", "mini", "N1000.toml"))["modes"]["nev"] == 0


@pytest.mark.serial_only
def test_mini_campaign_script_end_to_end(tmp_path):
    """campaign.sh at toy sizes (SIZES, JOBS overridden): jobs, summary, figures, report."""
    jobs = tmp_path / "jobs"
    jobs.mkdir()
    for n, nev in ((100, 0), (200, 20)):
        text = open(os.path.join(ROOT, "jobs", "mini", "N16000.toml")).read()
        text = text.replace("n = 16000", f"n = {n}").replace("nev = 30", f"nev = {nev}")
        text = text.replace("samples = 20", "samples = 8").replace("6.283185307179586", "3.0")
        (jobs / f"N{n}.toml").write_text(text)
    out = tmp_path / "out"
    env = dict(os.environ, SIZES="200:2 100:2", JOBS=str(jobs), PY=sys.executable)
    run = subprocess.run(["bash", os.path.join(ROOT, "jobs", "mini", "campaign.sh"), str(out)],
                         env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stdout + run.stderr
    assert len(list(out.glob("mini_N*_s*.h5"))) == 4
    assert not list(out.glob("*.grp-*"))  # every job folded its file at its end
    assert (out / "summary.h5").exists() and (out / "figures" / "fig3_collapse.png").exists()
    report = (out / "campaign-mini.md").read_text()
    assert "| 100 |" in report and "Wall-clock time of all jobs" in report
    # a second run resumes: every job is skipped, the summary is rebuilt
    again = subprocess.run(["bash", os.path.join(ROOT, "jobs", "mini", "campaign.sh"),
                            str(out)], env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stdout + again.stderr
    assert not list(out.glob("*.grp-*"))
