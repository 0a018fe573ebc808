#!/usr/bin/env python3
"""The lowest modes by every method, and by the anchors, side by side in one run.

    .venv/bin/python benchmarks/bench_modes_methods.py PACKING.h5 --nev 50 \\
        --runs sinvert:1 sinvert-block:1 lobpcg-amg:1 --anchors scipy-lobpcg-pyamg primme \\
        --out docs/benchmarks/modes-methods-16000.md

Each granmpi run is ``mpirun -n P granmpi modes COPY --nev K --method M
--no-elastic --force -log_view :LOG`` on a private copy of the packing,
under ``/usr/bin/time`` (peak memory of every rank). From the file: the
eigenvalues, the stored true residuals ||H e - lambda e||, and for granmpi's
block methods the exact count of products with H and of preconditioner
applications (columns); from PETSc's log, for every method, the event
counts (MatMult, MatMatMult, MatSolve, MatMatSolve, PCApply, KSPSolve).

The anchors are what a user would write with scipy: ``scipy-eigsh``,
``scipy.sparse.linalg.eigsh`` in shift-and-invert mode (SuperLU; sigma
slightly below zero, K + 3 modes to step over the three translations, tol
1e-10; needs nothing beyond scipy); LOBPCG
(``scipy.sparse.linalg.lobpcg``) preconditioned by one pyamg smoothed-
aggregation V-cycle (near-null space and constraints: the translations),
from a random block of K + 10 columns, and PRIMME (``primme.eigsh``, its
default method) with the same preconditioner and the translations locked.
Both run in a child process on the Hessian built with scipy from the stored
contacts, each column of a product and of a V-cycle counted. Their stopping
test is set to the strictest of granmpi's: ||r|| <= tol * lambda_1 (lambda_1
from the first granmpi run), so every one of their modes meets tol relative
to its own eigenvalue. pyamg and PRIMME come from PyPI with --no-deps
(``pip install --no-deps pyamg==5.1.0 primme==3.2.3``).

Times are wall times of the whole process (start-up, reading, assembly,
set-up, solve, residuals, output); the ratios are of those, all measured in
this one run. ``--smoke``: K = 4, ``sinvert:1`` and the ``scipy-eigsh``
anchor only (seconds on a packing of a few hundred particles).
"""

import json
import os
import re
import shlex
import shutil
import sys
import tempfile

import numpy as np

import harness  # benchmarks/ is the script's folder
from harness import shown

EVENTS = ("MatMult", "MatMatMultNum", "MatSolve", "MatMatSolve", "PCApply", "KSPSolve",
          "MatCholFctrNum")

ANCHOR_CHILD = r"""
import sys, time, json
import numpy as np, h5py, scipy.sparse as sp, scipy.sparse.linalg as sla
path, nev, which, tol_abs = sys.argv[1], int(sys.argv[2]), sys.argv[3], float(sys.argv[4])
stressed = sys.argv[5] == "stressed"
t0 = time.perf_counter()
with h5py.File(path, "r") as f:
    x, box, c = f["packing/positions"][...], f["packing/box"][...], f["packing/contacts"][...]
    k = float(f["packing"].attrs["spring_constant"])
    sigma = float(f["packing"].attrs["diameter"])
d = x[c[:, 0]] - x[c[:, 1]]
d -= box * np.rint(d / box)
r = np.linalg.norm(d, axis=1)
n = d / r[:, None]
N, M = len(x), len(c)
rows = np.repeat(np.arange(M), 3)
A = sp.csr_matrix((np.concatenate([n.ravel(), -n.ravel()]),
                   (np.concatenate([rows, rows]),
                    np.concatenate([(3 * c[:, 0, None] + np.arange(3)).ravel(),
                                    (3 * c[:, 1, None] + np.arange(3)).ravel()]))),
                  shape=(M, 3 * N))
H = (k * (A.T @ A)).tocsr()
if stressed:  # K = A^T diag(k + t) A - L_t (x) I, t = k (sigma - r) / r: the prestress term
    t = k * (sigma - r) / r
    inc = sp.csr_matrix((np.concatenate([t, -t]), (np.concatenate([np.arange(M)] * 2),
                                                   np.concatenate([c[:, 0], c[:, 1]]))),
                        shape=(M, N))
    sign = sp.csr_matrix((np.concatenate([np.ones(M), -np.ones(M)]),
                          (np.concatenate([np.arange(M)] * 2), np.concatenate([c[:, 0], c[:, 1]]))),
                         shape=(M, N))
    L_t = (sign.T @ inc).tocsr()  # sum_c t_c (e_i - e_j)(e_i - e_j)^T
    H = (A.T @ sp.diags(k + t) @ A - sp.kron(L_t, sp.eye(3))).tocsr()
T = np.kron(np.ones((N, 1)), np.eye(3)) / np.sqrt(N)
if which == "scipy-eigsh":  # shift-and-invert (SuperLU) a little below the translations' 0
    shift = -1e-6 * abs(H.diagonal()).max()
    t1 = time.perf_counter()
    w, v = sla.eigsh(H, k=nev + 3, sigma=shift, which="LM", tol=1e-10)
    t2 = time.perf_counter()
    o = np.argsort(w)
    w, v = w[o][3:], v[:, o][:, 3:]
    res = np.linalg.norm(H @ v - v * w, axis=0)
    print(json.dumps(dict(setup=t1 - t0, solve=t2 - t1, products=None, applications=None,
                          iterations=None, eigenvalues=w.tolist(), residuals=res.tolist())))
    sys.exit(0)
import pyamg
ml = pyamg.smoothed_aggregation_solver(H, B=T, symmetry="symmetric")
vcycle = ml.aspreconditioner(cycle="V")
count = dict(H=0, M=0)
def hmul(X):
    count["H"] += 1 if X.ndim == 1 else X.shape[1]
    return H @ X
def pmul(X):
    X = np.asarray(X)
    if X.ndim == 1 or X.shape[1] == 1:
        count["M"] += 1
        return vcycle @ X
    count["M"] += X.shape[1]
    return np.column_stack([vcycle @ X[:, j] for j in range(X.shape[1])])
Hop = sla.LinearOperator(H.shape, matvec=hmul, matmat=hmul, dtype=float)
Mop = sla.LinearOperator(H.shape, matvec=pmul, matmat=pmul, dtype=float)
t1 = time.perf_counter()
if which == "scipy-lobpcg-pyamg":
    X0 = np.random.default_rng(0).standard_normal((3 * N, nev + 10))
    w, v = sla.lobpcg(Hop, X0, M=Mop, Y=T, tol=tol_abs, largest=False, maxiter=5000)
    iters = None
else:
    import primme
    anorm = abs(H).sum(axis=1).max()  # Gershgorin: ||H|| <= the largest absolute row sum
    w, v, stats = primme.eigsh(Hop, nev, which="SA", OPinv=Mop, tol=tol_abs / anorm, lock=T,
                               aNorm=anorm, return_stats=True, maxMatvecs=10**6)
    iters = int(stats.get("numOuterIterations", -1))
t2 = time.perf_counter()
o = np.argsort(w)
w, v = w[o][:nev], v[:, o][:, :nev]
res = np.linalg.norm(H @ v - v * w, axis=0)
print(json.dumps(dict(setup=t1 - t0, solve=t2 - t1, products=count["H"], applications=count["M"],
                      iterations=iters, eigenvalues=w.tolist(), residuals=res.tolist())))
"""


def log_counts(path):
    """Event counts (max over ranks, column 2) from a -log_view text file."""
    counts = {}
    if not os.path.exists(path):
        return counts
    for line in open(path):
        parts = line.split()
        if len(parts) > 2 and parts[0] in EVENTS and re.fullmatch(r"\d+", parts[1]):
            counts[parts[0]] = counts.get(parts[0], 0) + int(parts[1])
    return counts


def run_granmpi(work, packing, nev, method, ranks, tol, extra, package="",
                hessian="unstressed"):
    tag = f"{method}-{ranks}{'-' + package if package else ''}"
    if package:  # the factorisation package of the shift-and-invert methods
        extra = extra + ["-granmpi_st_pc_factor_mat_solver_type", package]
    copy = os.path.join(work, f"{tag}.h5")
    shutil.copyfile(packing, copy)
    rss, log = os.path.join(work, f"{tag}.rss"), os.path.join(work, f"{tag}.log")
    cmd = harness.mpirun(ranks) + harness.time_prefix(rss) + [
           harness.python(), "-m", "granmpi", "modes", copy, "--nev", str(nev),
           "--method", method, "--no-elastic", "--force", "--hessian-model", hessian,
           "-log_view", f":{log}"]
    if tol:
        cmd += ["--tol", repr(tol)]
    cmd += extra
    print("[bench]", " ".join(cmd), flush=True)
    proc = harness.run(cmd)
    row = dict(name=f"granmpi {method}{' (' + package + ')' if package else ''}", ranks=ranks,
               wall=proc["wall"], mem=harness.peak_mib(rss), ok=proc["rc"] == 0,
               events=log_counts(log))
    if not row["ok"]:
        print(proc["stderr"][-3000:], file=sys.stderr)
        return row
    import h5py

    with h5py.File(copy, "r") as f:
        g = f["modes"]
        row["values"] = g["eigenvalues"][...]
        row["residuals"] = g["residuals"][...]
        s = json.loads(g.attrs["settings"])
    row["solve"] = s.get("seconds")
    row["iterations"] = s.get("iterations")
    row["products"] = s.get("h_products")
    row["applications"] = s.get("pc_applications", s.get("solves"))
    row["detail"] = ", ".join(str(s[k]) for k in ("pc_type", "factor_package") if s.get(k))
    if s.get("st_type") == "chebyshev":  # chebyshev: its filter and block Krylov-Schur
        row["detail"] = (f"Chebyshev filter of degree {s['degree']} on [{s['cut']:.4g}, "
                         f"{s['upper']:.4g}]; block Krylov-Schur: blocks of {s['block_size']}, "
                         f"basis {s['basis']}, {s['iterations']} restarts, "
                         f"{s['filter_columns']} filter columns")
    elif s.get("eps_type") == "granmpi-krylov-schur":  # sinvert-checked: its block Krylov-Schur
        row["detail"] += (f"; block Krylov-Schur: blocks of {s['block_size']}, basis "
                          f"{s['basis']}, {s['iterations']} restarts, {s['solves']} solve columns")
    check = s.get("check")
    if check:  # sinvert-checked: the missed-copy check's work, and any fall-back
        row["detail"] += (f"; check {check['solves']} solves in {check['steps']} blocks, "
                          f"missed {check['missed']}, fall-back {check['fallback']}")
    print(f"[bench]   -> {row['wall']:.1f} s", flush=True)
    return row


def run_anchor(work, packing, nev, which, tol_abs, timeout, hessian="unstressed"):
    child = os.path.join(work, "anchor_child.py")
    with open(child, "w") as f:
        f.write(ANCHOR_CHILD)
    rss = os.path.join(work, f"{which}.rss")
    cmd = harness.time_prefix(rss) + [harness.python(), child, packing, str(nev), which,
                                      repr(tol_abs), hessian]
    print("[bench]", " ".join(cmd), flush=True)
    # the whole process group is stopped at the timeout: killing /usr/bin/time alone
    # left the solver running on a core through the runs that followed
    proc = harness.run(cmd, timeout=timeout)
    ok = proc["rc"] == 0
    row = dict(name=which, ranks=1, wall=proc["wall"], mem=harness.peak_mib(rss), ok=ok,
               events={})
    if not ok:
        row["status"] = "stopped" if proc["timed_out"] else "failed"
        if not proc["timed_out"]:
            print(proc["stderr"][-3000:], file=sys.stderr)
        return row
    out = json.loads(proc["stdout"].strip().splitlines()[-1])
    row.update(values=np.array(out["eigenvalues"]), residuals=np.array(out["residuals"]),
               solve=out["solve"], iterations=out["iterations"], products=out["products"],
               applications=out["applications"],
               detail="SuperLU shift-and-invert" if which == "scipy-eigsh"
               else "pyamg SA V-cycle")
    print(f"[bench]   -> {row['wall']:.1f} s", flush=True)
    return row


def fmt(v, spec):
    return "—" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)


ANCHORS = ("scipy-eigsh", "scipy-lobpcg-pyamg", "primme")


def main():
    ap = harness.parser(__doc__.splitlines()[0], out=True)
    ap.add_argument("packing")
    ap.add_argument("--nev", type=int, default=50)
    ap.add_argument("--runs", nargs="+", default=["sinvert:1", "sinvert-block:1"],
                    help="METHOD:RANKS[:PACKAGE] of granmpi runs, in this order (PACKAGE: "
                    "the factorisation of the shift-and-invert methods, e.g. mumps)")
    ap.add_argument("--anchors", nargs="*", default=None, choices=ANCHORS,
                    help="default scipy-lobpcg-pyamg primme (with --smoke: scipy-eigsh)")
    ap.add_argument("--tol", type=float, default=None, help="granmpi --tol (method default)")
    ap.add_argument("--hessian-model", default="unstressed", choices=("unstressed", "stressed"),
                    help="the paper's H or the stressed K (prestress kept), for every solver")
    ap.add_argument("--anchor-tol", type=float, default=1e-9,
                    help="the anchors stop at ||r|| <= this * lambda_1")
    ap.add_argument("--anchor-timeout", type=float, default=3600)
    ap.add_argument("--reference", default=None,
                    help="METHOD:RANKS whose time the ratio column divides (default: the first)")
    ap.add_argument("--note", default="", help="a sentence for the results file")
    args = ap.parse_args()
    if args.smoke:
        args.nev, args.runs = 4, ["sinvert:1"]
        args.anchors = ["scipy-eigsh"] if args.anchors is None else args.anchors
    elif args.anchors is None:
        args.anchors = ["scipy-lobpcg-pyamg", "primme"]
    import h5py

    with h5py.File(args.packing, "r") as f:
        n = f["packing/positions"].shape[0]
    load_before = harness.loadavg()
    work = tempfile.mkdtemp(prefix="granmpi-bench-methods-")
    rows = []
    for spec in args.runs:
        method, ranks, *package = spec.split(":")
        rows.append(run_granmpi(work, args.packing, args.nev, method, int(ranks), args.tol, [],
                                package[0] if package else "", args.hessian_model))
    lam1 = next((r["values"][0] for r in rows if r.get("ok")), None)
    for which in args.anchors:
        if lam1 is None:
            break
        rows.append(run_anchor(work, args.packing, args.nev, which, args.anchor_tol * lam1,
                               args.anchor_timeout, args.hessian_model))
    load_after = harness.loadavg()
    ref_name = args.reference or args.runs[0]
    ref = next(r for r in rows if f"{r['name'].removeprefix('granmpi ')}:{r['ranks']}" == ref_name
               or r["name"] == ref_name)
    base_values = next((r["values"] for r in rows if r.get("ok")), None)
    lines = [
        f"# Lowest {args.nev} modes of "
        f"{'K (stressed)' if args.hessian_model == 'stressed' else 'H'}"
        f" at N = {n}: every method side by side",
        "",
        args.note,
        "",
        "Reproduce with:",
        "",
        "```sh",
        shlex.join([".venv/bin/python", "benchmarks/bench_modes_methods.py"]
                   + [shown(a) for a in sys.argv[1:]]),
        "```",
        "",
        f"- date: {harness.now()}; revision {harness.revision()}; "
        f"`nproc` {os.cpu_count()}; N = {n} (3N = {3 * n})",
        f"- load average (1, 5, 15 min) before the runs "
        f"{' '.join(f'{x:.2f}' for x in load_before)}, "
        f"after {' '.join(f'{x:.2f}' for x in load_after)} "
        "(2 cores: above 2 the machine was shared)",
        "- wall: the whole process; solve: the modes stage alone (granmpi's own timer, the "
        "anchors' solver call)",
        "- products: columns multiplied by H by the eigensolver; PC: columns through the "
        "preconditioner (block methods: block triangular solves or V-cycles); for the SLEPc "
        "methods see the PETSc event counts below",
        f"- residual: largest stored true ||H e - lambda e||, and largest ||H e - lambda e|| / "
        f"lambda; anchors stop at ||r|| <= {args.anchor_tol:g} lambda_1",
        "",
        f"| solver | ranks | wall [s] | solve [s] | peak RSS per rank [MiB] | iterations | "
        f"products with H | PC applications | largest residual | largest residual / lambda | "
        f"largest rel. eigenvalue difference to the first | {ref_name} wall / this wall |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        name = r["name"] + (f" ({r['detail']})" if r.get("detail") else "")
        if not r.get("ok"):
            lines.append(f"| {name} | {r['ranks']} | {r['wall']:.1f} | {r.get('status', 'failed')} "
                         "| | | | | | | | |")
            continue
        rel = np.max(r["residuals"] / r["values"])
        diff = np.abs(r["values"] / base_values[:len(r["values"])] - 1).max()
        lines.append(
            f"| {name} | {r['ranks']} | {r['wall']:.1f} | {fmt(r.get('solve'), '.1f')} | "
            f"{r['mem']:.0f} | {fmt(r.get('iterations'), 'd')} | {fmt(r.get('products'), 'd')} | "
            f"{fmt(r.get('applications'), 'd')} | {r['residuals'].max():.2e} | {rel:.2e} | "
            f"{diff:.1e} | {ref['wall'] / r['wall']:.2f} |")
    lines += ["", "PETSc event counts (`-log_view`, summed over ranks' rows as printed; "
              "MatMult includes the products inside GAMG's V-cycles and the residual checks):", "",
              "| solver | ranks | " + " | ".join(EVENTS) + " |",
              "|---|---:|" + "---:|" * len(EVENTS)]
    for r in rows:
        if r["name"].startswith("granmpi"):
            lines.append(f"| {r['name']} | {r['ranks']} | "
                         + " | ".join(str(r["events"].get(e, 0)) for e in EVENTS) + " |")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")
    with open(os.path.splitext(args.out)[0] + ".json", "w") as f:
        json.dump([{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items()}
                   for r in rows], f, default=float)
    print("\n".join(lines))
    shutil.rmtree(work, ignore_errors=True)
    return 0 if all(r.get("ok") for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
