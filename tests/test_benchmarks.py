"""Every live benchmark runs at a tiny size (``--smoke``) and writes a well-formed record.

The benchmarks back the numbers of docs/performance.md, docs/stressed.md and
docs/benchmarks/; run here on a packing of 128 particles, each in its own
process as a user runs it, so that none goes stale unseen. Their timings mean
nothing at this size. Anchors that need a package or program that may be
missing (pyamg, primme, LAMMPS's ``lmp``) are skipped when it is absent.
"""

import importlib.util
import json
import os
import shutil
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BENCH = os.path.join(ROOT, "benchmarks")
sys.path.insert(0, BENCH)

import harness  # noqa: E402

pytestmark = pytest.mark.serial_only  # each test spawns its own processes

HAVE_LMP = shutil.which("lmp") is not None
HAVE_PYAMG = importlib.util.find_spec("pyamg") is not None
HAVE_PRIMME = importlib.util.find_spec("primme") is not None


def bench(*args, ranks=None, cwd=None, timeout=300):
    """Run benchmarks/ARGS[0] with the rest of ARGS (under mpirun -n RANKS if given)."""
    cmd = [sys.executable, os.path.join(BENCH, args[0]), *map(str, args[1:])]
    if ranks:
        cmd = harness.mpirun(ranks) + cmd
    r = subprocess.run(cmd, capture_output=True, text=True, env=harness.child_env(),
                       cwd=cwd, timeout=timeout)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r.stdout


def one_record(path):
    records = harness.read_records(path)
    assert len(records) == 1
    return records[0]


@pytest.fixture(scope="module")
def packing(tmp_path_factory):
    """A packing of 128 particles with its 10 lowest modes' vectors stored."""
    from granmpi.cli import main

    path = str(tmp_path_factory.mktemp("bench") / "p128.h5")
    assert main(["pack", "-n", "128", "--seed", "1", "-o", path]) == 0
    assert main(["modes", path, "--nev", "10", "--store-vectors"]) == 0
    return path


def copy(packing, tmp_path, name="p.h5"):
    dst = str(tmp_path / name)
    shutil.copyfile(packing, dst)
    return dst


# ------------------------------------------------------------------ the harness itself

def test_harness_records_rounds_and_memory(tmp_path):
    path = str(tmp_path / "r.jsonl")
    harness.append_record(path, dict(a=1))
    harness.append_record(path, dict(b=[1.5, "x"]))
    assert harness.read_records(path) == [dict(a=1), dict(b=[1.5, "x"])]
    order = []
    times = harness.interleaved({"a": lambda: order.append("a"), "b": lambda: order.append("b")},
                                3, batch={"b": 2})
    assert order == ["a", "b", "b", "b", "b", "a", "a", "b", "b"]  # rotating, batch of 2
    assert {k: len(v) for k, v in times.items()} == {"a": 3, "b": 3}
    rss = tmp_path / "x.rss"
    rss.write_text("MAXRSS 2048\nMAXRSS 4096\n")
    assert harness.peak_mib(rss) == 4.0 and harness.rss_lines(rss) == 2
    assert harness.own_peak_mib() > 0 and len(harness.loadavg()) == 3
    args = harness.parser("x", out="o.md", rounds=5, seeds=[1, 2]).parse_args(["--tiny"])
    assert (args.out, args.rounds, args.seeds, args.smoke) == ("o.md", 5, [1, 2], True)
    assert harness.shown(os.path.join(ROOT, "docs", "x.md")) == os.path.join("docs", "x.md")
    assert harness.shown(str(tmp_path / "y.h5")) == "y.h5"


# ------------------------------------------------------------------ packing

@pytest.mark.parametrize("lammps", [False, pytest.param(True, marks=pytest.mark.skipif(
    not HAVE_LMP, reason="LAMMPS (lmp) is not installed: the packing anchor is not run"))])
def test_packing_smoke(tmp_path, lammps):
    out, rec = tmp_path / "packing.md", tmp_path / "packing.jsonl"
    bench("bench_packing.py", "--smoke", "--out", out, "--json", rec,
          *([] if lammps else ["--skip-lammps"]))
    record = one_record(rec)
    codes = {r["code"]: r for r in record["rows"]}
    assert codes["granmpi"]["status"] == "ok" and codes["granmpi"]["n"] == 64
    assert ("LAMMPS" in codes) == lammps
    assert "| granmpi | 64 | 1 | ok |" in out.read_text()
    assert os.sep + "tmp" not in rec.read_text()  # no machine's paths


# ------------------------------------------------------------------ modes

def test_modes_methods_smoke(packing, tmp_path):
    out = tmp_path / "modes.md"
    bench("bench_modes_methods.py", packing, "--smoke", "--out", out)
    rows = json.loads((tmp_path / "modes.json").read_text())
    assert [r["name"] for r in rows] == ["granmpi sinvert", "scipy-eigsh"]
    assert all(r["ok"] and len(r["values"]) == 4 for r in rows)
    assert abs(rows[1]["values"][0] / rows[0]["values"][0] - 1) < 1e-8
    assert "| granmpi sinvert" in out.read_text()


@pytest.mark.parametrize("anchor, needs", [
    pytest.param("scipy-lobpcg-pyamg", "pyamg", marks=pytest.mark.skipif(
        not HAVE_PYAMG, reason="pyamg is not installed (pip install --no-deps pyamg==5.1.0)")),
    pytest.param("primme", "pyamg, primme", marks=pytest.mark.skipif(
        not (HAVE_PYAMG and HAVE_PRIMME),
        reason="pyamg and primme are not installed (pip install --no-deps pyamg==5.1.0 "
        "primme==3.2.3)"))])
def test_modes_methods_anchor_smoke(packing, tmp_path, anchor, needs):
    bench("bench_modes_methods.py", packing, "--smoke", "--anchors", anchor, "--out",
          tmp_path / "modes.md")
    rows = json.loads((tmp_path / "modes.json").read_text())
    assert rows[-1]["name"] == anchor and rows[-1]["ok"], needs


# ------------------------------------------------------------------ dynamics

TWO_RANKS = pytest.param(2, marks=pytest.mark.slow, id="2 ranks")


@pytest.mark.parametrize("ranks", [1, TWO_RANKS])
def test_md_smoke_and_report(packing, tmp_path, ranks):
    rec = tmp_path / "md.jsonl"
    bench("bench_md.py", "run", packing, "--smoke", "--json", rec, ranks=ranks)
    record = one_record(rec)
    assert record["n"] == 128 and record["ranks"] == ranks and record["reps"] == 2
    for key in ("hmult", "step_stokes", "cstep_normal", "noise", "draw_normal"):
        assert record["median_ms"][key] > 0, key
    if ranks == 1:  # the serial scipy reference: on one rank only
        assert record["median_ms"]["scipy_step_stokes"] > 0
        assert max(record["validation"].values()) < 1e-10
    out = bench("bench_md.py", "report", rec)
    assert "## Results (generated by `bench_md.py report`)" in out and "| 128 |" in out


@pytest.mark.parametrize("ranks", [1, TWO_RANKS])
def test_nonlinear_smoke(packing, tmp_path, ranks):
    rec = tmp_path / "nl.jsonl"
    bench("bench_nonlinear.py", packing, "--smoke", "--json", rec, ranks=ranks)
    record = one_record(rec)
    assert record["N"] == 128 and record["ranks"] == ranks and record["reps"] == 1
    assert set(record["seconds"]) == {"linear_normal", "nonlinear_normal", "linear_stokes",
                                      "nonlinear_stokes", "nonlinear_nve",
                                      "nonlinear_normal_noiseless"}


@pytest.mark.skipif(not HAVE_LMP, reason="LAMMPS (lmp) is not installed: no anchor to run")
def test_nonlinear_lammps_smoke(packing, tmp_path):
    rec = tmp_path / "nll.jsonl"
    bench("bench_nonlinear_lammps.py", packing, "--smoke", "--json", rec)
    record = one_record(rec)
    assert record["lammps_table"] > 0 and record["lammps_gran_hooke"] > 0


def test_speed_error_measure_smoke(packing, tmp_path):
    out = tmp_path / "measure.json"
    bench("bench_speed_error.py", "measure", packing, "--smoke", "--json", out)
    record = json.loads(out.read_text())
    assert record["n"] == 128 and record["rounds"] == 1
    assert set(record["unit_seconds"]) == {"step_bare", "step_observed", "exact_sample_observed",
                                           "exact_sample_bare"}
    assert record["stability_limit"] > 0 and record["sv_lanczos"]["steps"] == 20
    assert all(float(dt) > record["stability_limit"] for dt in record["refused"])


# ------------------------------------------------------------------ stressed

def test_stressed_sample_smoke(packing, tmp_path):
    rec = tmp_path / "sample.jsonl"
    bench("bench_stressed.py", "sample", packing, "--smoke", "--out", rec)
    record = one_record(rec)
    assert record["kind"] == "sample" and record["modes"] == 8 and record["rounds"] == 1
    assert set(record["seconds"]) == {"unstressed", "stressed_v", "stressed_uv",
                                      "stressed_relaxed"}


def test_stressed_stokes_smoke(packing, tmp_path):
    rec = tmp_path / "stokes.jsonl"
    bench("bench_stressed.py", "stokes", packing, "--smoke", "--out", rec)
    record = json.loads(rec.read_text().splitlines()[-1])
    assert set(record["seconds"]) == {"unstressed", "stressed_lanczos", "stressed_series"}
    # the two routes to K^(-1/2) agree on the same random numbers
    assert record["u_relative_difference"] < 1e-6


@pytest.mark.slow
def test_stressed_path_smoke(packing, tmp_path):
    rec = tmp_path / "path.jsonl"
    bench("bench_stressed.py", "path", packing, "--smoke", "--out", rec)
    record = one_record(rec)
    assert record["kind"] == "path" and record["ranks"] == 1 and record["samples"] == 2
    assert record["seconds"]["stressed"]["total"] > 0 and record["ratio"] > 0


@pytest.mark.slow
def test_stressed_error_smoke(packing, tmp_path):
    rec = tmp_path / "error.jsonl"
    bench("bench_stressed_error.py", packing, "--smoke", "--out", rec)
    record = one_record(rec)
    assert [r["n"] for r in record["rows"]] == [8, 16] and record["modes"] == 4
    assert all(abs(r["kl_error"]) < 0.5 for r in record["rows"])


@pytest.mark.slow
def test_stressed_md_smoke(packing, tmp_path):
    from granmpi.cli import main

    run = copy(packing, tmp_path, "md.h5")
    assert main(["modes", run, "--hessian-model", "stressed", "--nev", "16", "--store-vectors",
                 "--force"]) == 0
    assert main(["md", run, "--hessian-model", "stressed", "--model", "normal", "--dt", "0.1",
                 "--steps", "500", "--equil", "0", "--sv-every", "50", "--psi-every",
                 "50"]) == 0
    rec = tmp_path / "smd.jsonl"
    bench("bench_stressed_md.py", run, "--smoke", "--out", rec)
    record = one_record(rec)
    assert record["modes"] == 16 and [r["n"] for r in record["rows"]] == [8]
    assert record["md"]["steps"] == 500


# ------------------------------------------------------------------ output, cost

def test_fold_smoke(packing, tmp_path):
    rec = tmp_path / "fold.jsonl"
    bench("bench_fold.py", copy(packing, tmp_path), "--smoke", "--json", rec)
    record = one_record(rec)
    assert record["n"] == 128 and record["modes"] == 10 and record["samples"] == 2
    assert record["left_beside"] == [] and record["fold_seconds"] >= 0


def test_campaign_cost_smoke():
    out = bench("campaign_cost.py", "--smoke")
    assert "| N | packings | of them with DPD-VV |" in out and "core-hours" in out
