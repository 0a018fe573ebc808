"""The linearity scan's shortcut: a linear run with the same noise is linear in sqrt(B).

``scripts/linearity_scan.py`` runs each linearisation once per packing and
rescales it to every B: a linear run starts from u = v = 0 and its noise
is ``sqrt(2 B / dt)`` times B-independent normals, so the trajectory at B is
sqrt(B / B0) times the one at B0, and the quadratic observables (K_l, S_v,
the kinetic energy) scale with B while Psi (a normalised correlation) does
not. Checked here on both linearisations by running both B, against the
rescaling the script applies, and the nonlinear run for contrast (it is not
linear: at B = 1e-3 it departs by far more than rounding).
"""

import importlib.util
import json
import os

import numpy as np
import pytest
from mpi4py import MPI

from granmpi.io import write_modes, write_packing
from granmpi.log import get_logger
from granmpi.dynamics import MDConfig, run_md
from granmpi.modes import lowest_modes
from granmpi.operators import assemble_hessian, destroying
from granmpi.packing import make_packing

from conftest import copy_shared

COMM = MPI.COMM_WORLD
LOG = get_logger(COMM)
HERE = os.path.dirname(os.path.abspath(__file__))


def _scan_module():
    spec = importlib.util.spec_from_file_location(
        "linearity_scan", os.path.join(HERE, "..", "scripts", "linearity_scan.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def files(module_tmp):
    packing = make_packing(COMM, 64, 0.74, seed=5)
    out = {}
    for kind, stressed in (("unstressed", False), ("stressed", True)):
        path = os.path.join(module_tmp, f"lin_{kind}.h5")
        write_packing(COMM, path, packing)
        with destroying(assemble_hessian(packing, stressed=stressed)) as H:
            modes = lowest_modes(COMM, H, "all", method="dense")
        write_modes(COMM, path, modes, store_vectors=True, hessian=kind)
        out[kind] = path
    return module_tmp, out


def _run(folder, src, name, B, kind, dynamics="linear"):
    path = copy_shared(src, folder, name)
    cfg = MDConfig(model="normal", B=B, steps=1500, equil=300, sample_every=10, sv_every=50,
                   psi_every=50, q_max=3.0, seed=11, hessian_model=kind, dynamics=dynamics)
    return run_md(COMM, path, cfg, LOG, force=True)


@pytest.mark.parametrize("kind", ["unstressed", "stressed"])
def test_linear_run_scales_exactly_with_B(files, kind):
    folder, src = files
    scan = _scan_module()
    a = _run(folder, src[kind], f"a_{kind}.h5", 1e-4, kind)
    b = _run(folder, src[kind], f"b_{kind}.h5", 4e-4, kind)
    for key in ("kinetic_energy", "sv"):
        x, y = np.asarray(a["data"][key]), np.asarray(b["data"][key])
        assert np.abs(x).max() > 0
        np.testing.assert_allclose(y, 4 * x, rtol=1e-10, atol=0)
    assert b["attrs"]["psi_mean"] == pytest.approx(a["attrs"]["psi_mean"], rel=1e-10)
    # the script's rescaled record equals the record of the run at 4 B
    rescaled = scan._rescaled(scan._summary(a), 4.0)
    direct = scan._summary(b)
    for key in ("K_low", "K_mid", "K_high", "sv_low", "kinetic", "psi"):
        assert rescaled[key][0] == pytest.approx(direct[key][0], rel=1e-10), key
        assert np.isclose(rescaled[key][1], direct[key][1], rtol=1e-8, atol=0,
                          equal_nan=True), key


def test_linear_from_reuses_a_scans_linear_run_at_another_B():
    scan = _scan_module()
    run = {"K_low": (2.0, 0.2), "K_mid": (1.0, 0.1), "K_high": (0.5, 0.05),
           "sv_low": (3.0, 0.3), "kinetic": (1.5, 0.01), "psi": (0.25, 0.01)}
    recs = [dict(N=64, seed=1, model="normal", B=1e-6, dt=0.1,
                 unstressed=scan._rescaled(run, 1e-2), stressed=scan._rescaled(run, 1e-2)),
            dict(N=64, seed=2, model="normal", B=1e-6, dt=0.1, unstressed=run)]
    got = scan.linear_from(recs, 64, 1, "normal", 0.1, ("unstressed",), 1e-4)
    assert set(got) == {"unstressed"}  # only the kinds asked for, of this packing
    for key in ("K_low", "sv_low", "kinetic"):  # quadratic in the noise: back to the run
        assert got["unstressed"][key][0] == pytest.approx(run[key][0], rel=1e-12)
        assert got["unstressed"][key][1] == pytest.approx(run[key][1], rel=1e-12)
    assert got["unstressed"]["psi"] == run["psi"]  # Psi does not scale
    assert scan.linear_from(recs, 64, 1, "normal", 0.05, ("unstressed",), 1e-4) == {}


def test_nonlinear_run_is_not_linear_in_sqrt_B(files):
    folder, src = files
    a = _run(folder, src["unstressed"], "nl_a.h5", 1e-5, "unstressed", "nonlinear")
    b = _run(folder, src["unstressed"], "nl_b.h5", 1e-3, "unstressed", "nonlinear")
    x, y = np.asarray(a["data"]["kinetic_energy"]), np.asarray(b["data"]["kinetic_energy"])
    assert np.abs(y / (100 * x) - 1).max() > 0.05


def test_combined_ratio_error_is_the_larger_of_propagated_and_scatter():
    scan = _scan_module()

    def rec(nl, lin, e, modes="unstressed"):
        return {"nev": 300, "nonlinear": {"K_low": (nl, e)},
                "stressed": {"K_low": (lin, 0.0), "modes": modes}}

    # two packings agreeing within tiny errors: the scatter (0.1 / 2 / sqrt 2 * sqrt 2) rules
    q, err = scan.combine([rec(1.0, 1.0, 1e-6), rec(1.1, 1.0, 1e-6)], "K_low", "stressed")
    assert q == pytest.approx(1.05) and err == pytest.approx(0.05)
    # identical packings with large errors: the propagated error, sqrt(2) * 0.1 / 2
    q, err = scan.combine([rec(1.0, 1.0, 0.1), rec(1.0, 1.0, 0.1)], "K_low", "stressed")
    assert q == pytest.approx(1.0) and err == pytest.approx(0.1 / np.sqrt(2))
    # B*: the ratio departs at the two largest B only
    by_b = {1e-6: [rec(1.01, 1.0, 0.01)], 1e-5: [rec(0.8, 1.0, 0.01)],
            1e-4: [rec(0.5, 1.0, 0.01)]}
    assert scan.b_star(by_b, "K_low", "stressed") == 1e-5
    by_b[1e-6] = [rec(0.9, 1.0, 0.01)]
    assert scan.b_star(by_b, "K_low", "stressed") == 1e-6
    by_b[1e-4] = [rec(1.0, 1.0, 0.01)]  # in line at the largest B: no B*
    assert scan.b_star(by_b, "K_low", "stressed") is None
    # K_l of a stressed run on the modes of K, not the nonlinear run's: no ratio
    q, err = scan.combine([rec(1.0, 1.0, 0.1, modes="stressed")], "K_low", "stressed")
    assert np.isnan(q) and np.isnan(err)
    by_b[1e-4] = [rec(0.5, 1.0, 0.01, modes="stressed")]
    assert scan.b_star(by_b, "K_low", "stressed") == "n/a"


def test_report_leaves_out_linear_records_without_their_nonlinear_run(tmp_path, capsys):
    """A scan in progress: a packing's linear runs rescaled to every B, its nonlinear ones
    made at some B only; the report uses the complete records and names the others."""
    scan = _scan_module()
    run = {"K_low": (2.0, 0.02), "K_mid": (1.0, 0.01), "K_high": (0.5, 0.005),
           "sv_low": (3.0, 0.03), "kinetic": (1.5, 0.01), "psi": (0.2, 0.01),
           "modes": "unstressed"}
    nonlinear = dict(run, contacts_open_fraction_mean=0.1, contacts_opened_fraction=0.2,
                     rearranged=False, rms_displacement=0.01)
    base = dict(N=64, seed=1, model="normal", steps=10, dt=0.1, nev=0)
    linear = [dict(base, B=B, unstressed=run, stressed=run) for B in (1e-6, 1e-5)]
    made = [dict(base, B=1e-6, nonlinear=nonlinear)]
    paths = []
    for name, recs in (("lin.json", linear), ("nl.json", made)):
        paths.append(str(tmp_path / name))
        with open(paths[-1], "w") as f:
            json.dump(recs, f)
    figure = str(tmp_path / "ratios.png")
    scan.main(["report"] + paths + ["--figure", figure])
    out = capsys.readouterr().out
    assert os.path.getsize(figure) > 1000  # one panel: N = 64, normal
    assert "1 records without a nonlinear run left out: N = 64 seed 1 normal B = 1e-05" in out
    assert "| 1e-06 | 1 |" in out and "| 1e-05 |" not in out
    assert "1.000 ± 0.0" in out  # the complete record's ratio nonlinear / stressed


def test_scan_counts_hops_over_noise_seeds_and_skips_what_is_done(module_tmp, capsys):
    """The scan on a small packing: two noise seeds, hops counted at a B where the packing
    rearranges and none at a small B; a second invocation with one more B runs only that
    B; the report gives B* at each threshold and the hop table."""
    scan = _scan_module()
    work = os.path.join(module_tmp, "scan-work")
    out = os.path.join(module_tmp, "scan.json")
    common = ["run", "-n", "64", "--seed", "5", "--nev", "0", "--model", "normal", "--steps",
              "600", "--equil", "0", "--dt", "0.01", "--sv-every", "100", "--q-max", "3.0",
              "--quench-every", "200", "--noise-seeds", "7", "8", "--linear-B", "1e-4",
              "--work", work, "-o", out]
    scan.main(common + ["--B", "1e-9"])
    with open(out) as f:
        first = json.load(f)
    assert sorted((r["noise_seed"], r["B"]) for r in first) == [(7, 1e-9), (8, 1e-9)]
    for r in first:
        assert r["phi"] == 0.74 and r["nonlinear"]["hops"] == 0
        assert r["nonlinear"]["hop_quenches"] == 3
        assert r["nonlinear"]["hop_rate_upper"] == pytest.approx(
            -np.log(0.05) / (64 * 3 * 200 * 0.01))
    scan.main(common + ["--B", "1e-9", "3e-2"])
    with open(out) as f:
        second = json.load(f)
    assert len(second) == 4
    old = [r for r in second if r["B"] == 1e-9]
    assert old == first  # done before: not run again
    loud = [r["nonlinear"] for r in second if r["B"] == 3e-2]
    assert all(x["hops"] > 0 and x["hop_rate"] > 0 for x in loud)
    # the linear runs were made once per noise seed and rescaled
    assert all(r["stressed"]["rescaled_from_B"] == 1e-4 for r in second)
    figure = os.path.join(module_tmp, "hops.png")
    stars = os.path.join(module_tmp, "stars.json")
    capsys.readouterr()
    bstar = os.path.join(module_tmp, "bstar.png")
    scan.main(["report", out, "--thresholds", "0.05", "0.02", "--hop-figure", figure,
               "--stars", stars, "--bstar-figure", bstar])
    text = capsys.readouterr().out
    assert "noise seeds [7, 8]" in text and "(5%)" in text and "(2%)" in text
    assert "| 1e-09 | 2 | 0 |" in text and "< " in text
    assert os.path.getsize(figure) > 1000 and os.path.getsize(bstar) > 1000
    with open(stars) as f:
        got = json.load(f)
    assert {g["threshold"] for g in got} == {0.05, 0.02}
    assert all(g["B_scanned"] == [1e-9, 3e-2] for g in got)


def test_hop_rate_pools_runs_and_bounds_none():
    scan = _scan_module()

    def rec(hops, T=100.0, N=50):
        return {"N": N, "nonlinear": {"hop_quenches": 4, "hops": hops, "hop_time": T,
                                      "hop_rate": hops / (N * T)}}

    rate, err, bound, hops, exposure = scan.hop_rate([rec(4), rec(4)])
    assert rate == pytest.approx(4 / 5000) and exposure == 10000 and hops == 8
    assert err == pytest.approx(np.sqrt(8) / 10000)  # equal runs: the Poisson error, not 0
    rate, err, _, _, _ = scan.hop_rate([rec(1), rec(9)])
    assert err == pytest.approx(np.std([1 / 5000, 9 / 5000], ddof=1) / np.sqrt(2))
    rate, err, bound, hops, _ = scan.hop_rate([rec(0), rec(0)])
    assert rate == 0 and hops == 0 and np.isnan(err)
    assert bound == pytest.approx(-np.log(0.05) / 10000)
    assert scan.hop_rate([{"N": 5, "nonlinear": {}}]) is None


def test_hop_laws_recover_an_exact_law_and_its_linear_B():
    """Both fits of the hop rate against B on points of an exact law: the activated one
    (r = A exp(-E / B)) and the power law (r = c B^alpha) give back their parameters, and
    the B below which a packing of N particles expects less than one hop in a time T
    is the law's own: E / (ln A + ln(N T)), (N T c)^(-1 / alpha)."""
    scan = _scan_module()
    A, E = 3e-4, 8e-7
    Bs = np.array([1e-7, 2e-7, 3e-7])
    points = [(B, A * np.exp(-E / B), 0.1 * A * np.exp(-E / B)) for B in Bs]
    laws = scan.hop_laws(points, 512000, 1e4)
    act = laws["activated"]
    assert act["E"] == pytest.approx(E, rel=1e-10) and act["A"] == pytest.approx(A, rel=1e-10)
    assert act["B_linear"] == pytest.approx(E / (np.log(A) + np.log(512000 * 1e4)), rel=1e-10)
    assert A * np.exp(-E / act["B_linear"]) * 512000 * 1e4 == pytest.approx(1.0, rel=1e-8)
    c, alpha = 2e15, 3.0
    points = [(B, c * B**alpha, 0.2 * c * B**alpha) for B in Bs]
    power = scan.hop_laws(points, 512000, 1e4)["power"]
    assert power["alpha"] == pytest.approx(alpha, rel=1e-10)
    assert power["B_linear"] == pytest.approx((512000 * 1e4 * c) ** (-1 / alpha), rel=1e-10)
    # the error of ln B_linear follows the rates' errors: half of them, half of it
    tighter = scan.hop_laws([(B, r, e / 2) for B, r, e in points], 512000, 1e4)["power"]
    assert 0 < tighter["ln_err"] == pytest.approx(power["ln_err"] / 2, rel=1e-8)
    # fewer than two points with hops: no law
    assert scan.hop_laws(points[:1], 512000, 1e4) is None
    # rates that fall as B grows (E < 0, alpha < 0): no law either
    falling = [(B, c * B**-2.0, 0.1 * c * B**-2.0) for B in Bs]
    assert scan.hop_laws(falling, 512000, 1e4) is None


def test_bstar_power_law_over_sizes_weights_by_the_scan_resolution():
    """B*(N) = b N^beta through the sizes' B*, each known to lie between the B scanned
    below it and itself (ln B* uniform there: sigma = gap / sqrt(12)); exact points of a
    law give its exponent back, and the error is that of a weighted two-point fit."""
    scan = _scan_module()
    grid = [3e-9, 1e-8, 3e-8, 1e-7, 3e-7, 1e-6]

    def star(n, b):
        return dict(N=n, phi=0.74, model="normal", dt=0.1, ref="stressed", threshold=0.05,
                    observable="K_low", B_star=b, B_scanned=grid)

    fits = scan.bstar_laws([star(2000, 1e-6), star(8000, 1e-7), star(32000, 1e-8)])
    (key, fit), = fits.items()
    assert key == ("stressed", 0.05, "K_low")
    assert fit["beta"] == pytest.approx(np.log(1e-8 / 1e-6) / np.log(16), rel=1e-10)
    assert fit["sizes"] == [2000, 8000, 32000]
    # two points: the gaps below 1e-6 (3e-7 .. 1e-6) and below 1e-7 (3e-8 .. 1e-7)
    sigma = np.log(1e-6 / 3e-7) / np.sqrt(12)
    two = scan.bstar_laws([star(2000, 1e-6), star(8000, 1e-7)])[key]
    assert two["beta_err"] == pytest.approx(np.sqrt(2) * sigma / np.log(4), rel=1e-10)
    # a size without a B* (none, or n/a), or one departing at every B scanned (a bound), is
    # no point; one size is no law
    assert scan.bstar_laws([star(2000, 1e-6), star(8000, None)]) == {}
    assert scan.bstar_laws([star(2000, 1e-6), star(8000, grid[0])]) == {}
