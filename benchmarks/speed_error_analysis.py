"""Speed against error, the analysis: DPD-VV's exact step counts and bias, the report and figure.

The half of ``bench_speed_error.py`` that needs no MPI and no granmpi run:
the DPD-VV theory of one mode (its kinetic-energy ratio and bias, the
integrated autocorrelation time of v_l^2 under the DPD-VV map), the
analysis of a record made by ``bench_speed_error.py`` (wall time to 5 % per
method and N, from the measured unit costs and the exact step counts), and
its markdown page and figure (``bench_speed_error.py report RECORD`` redraws
them from the saved JSON). The method is described in that script's docstring.
"""

import math
import os

import numpy as np

import harness  # benchmarks/ is the script's folder

ROOT = harness.ROOT

ETA, B, MASS, K_SPRING = 0.158, 1e-4, 1.0, 1.0
DTS = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.4)
PAPER_DT = 0.005
TARGET = 0.05                 # relative statistical error
SAMPLE_EVERY, SV_EVERY, PSI_EVERY = 10, 500, 500   # md defaults
EQUIL_TAUS = 5.0
LANCZOS_STEPS = 200
SLQ_VECTORS, SLQ_STEPS = 8, 200


# ------------------------------------------------------------------ DPD-VV theory

def ratio_closed_form(lam, gamma, mass, dt):
    """K_l(dt) / K_l(0) of DPD-VV for one mode (solution of the 3 x 3 discrete Lyapunov
    equation of theory.dpdvv_step_matrices, with G = gamma dt / m, L = lambda dt^2 / m)."""
    G, L = gamma * dt / mass, lam * dt * dt / mass
    return 2.0 * (8 - 6 * G - 2 * L + 2 * G * G + G * L) / (16 - 8 * G - 4 * L + 2 * G * G + G * L)


def kinetic_bias(lam, c, mass, dt, B_=B):
    """K_dt(lambda) - K_0(lambda) in the normal model (gamma = c lambda): smooth,
    -B dt / 8m at 0."""
    G, L = c * lam * dt / mass, lam * dt * dt / mass
    den = 16 - 8 * G - 4 * L + 2 * G * G + G * L
    return B_ * dt / (2 * mass) * (-4 + 2 * G + L) / den


def discrete_tau(lam, gamma, mass, dt, every):
    """Integrated autocorrelation time (in samples, a sample every ``every`` steps) of v^2
    of one mode under DPD-VV (see the module doc)."""
    from granmpi.theory import dpdvv_covariance, dpdvv_step_matrices

    M, _ = dpdvv_step_matrices(lam, gamma, mass, dt, B)
    S = dpdvv_covariance(lam, gamma, mass, dt, B)
    mu, V = np.linalg.eig(M)
    W = np.linalg.solve(V, S)            # V^-1 S
    a = V[1, :] * W[:, 1]                # (M^k S)_vv = sum_i a_i mu_i^k
    keep = np.abs(mu) > 1e-14            # the zero eigenvalue does not reach k >= 1
    a, mu = a[keep], mu[keep]
    r = np.power(np.outer(mu, mu), every)
    tail = (np.outer(a, a) * r / (1.0 - r)).sum().real
    return 0.5 + tail / S[1, 1] ** 2


def tau_sampled(tau_int, delta):
    """tau (in samples) of an exponentially correlated series sampled every delta time units."""
    x = delta / (2.0 * tau_int)
    return 0.5 / math.tanh(x) if x > 0 else math.inf


# ------------------------------------------------------------------ commands as shown

def shown(text, work=None):
    """text (a command or a path) as a user would type it from the repository's
    root: no absolute path of this machine (the work directory relative to the
    root, or WORK when it lies outside)."""
    text = text.replace(f"cd {ROOT} && ", "")
    if work:
        work = os.path.abspath(work)
        rel = os.path.relpath(work, ROOT) if work.startswith(ROOT + os.sep) else "WORK"
        text = text.replace(work, rel)
    return text.replace(ROOT + os.sep, "")


# ------------------------------------------------------------------ analysis

def tau_sv_measured(entry):
    """(tau_int of S_v(q_1) in time units, rough error) from the md run of one size, or None."""
    if "md_sv" not in entry:
        return None
    d, a = entry["md_sv"]["data"], entry["md_sv"]["attrs"]
    tau_samples = d["sv_tau"][0]
    if not math.isfinite(tau_samples):   # too short a run for blocking
        return None
    delta = a["sv_every"] * a["dt"]
    # invert tau_samples = (1/2) coth(delta / (2 tau_int)) (exponential correlation; at this
    # spacing, delta << tau_int, it is tau_int / delta + O(delta / tau_int))
    tau_int = delta / (2 * math.atanh(min(0.5 / tau_samples, 1 - 1e-12)))
    # rough error of a blocking tau: that of err^2 from n_b blocks, sqrt(2 / n_b), with
    # blocks 16 tau long (the chosen level's blocks are at least 8 tau)
    tau_err = tau_int * math.sqrt(2.0 * 16.0 * max(tau_samples, 0.5) / a["n_sv_samples"])
    return tau_int, tau_err, bool(d["sv_reliable"][0])


def tau_sv_for(record, N):
    """dict(value, err, measured, ref_N, scale) for size N: measured there, or the measurement at
    the largest smaller size scaled by lambda_1(ref) / lambda_1(N); None if nothing measured."""
    own = tau_sv_measured(record["sizes"][str(N)])
    lam1 = record["sizes"][str(N)]["measure"]["eigenvalues"][0]
    if own is not None:
        return dict(value=own[0], err=own[1], reliable=own[2], measured=True, ref_N=N, scale=1.0)
    refs = [int(k) for k, e in record["sizes"].items() if tau_sv_measured(e) is not None]
    if not refs:
        return None
    below = [r for r in refs if r < N]
    ref = max(below) if below else min(refs)
    t, e, ok = tau_sv_measured(record["sizes"][str(ref)])
    scale = record["sizes"][str(ref)]["measure"]["eigenvalues"][0] / lam1
    return dict(value=t * scale, err=e * scale, reliable=ok, measured=False, ref_N=ref,
                scale=scale)


def analyse_size(record, N):
    """Every number of the table for one N (dict)."""
    from granmpi.theory import dpdvv_kinetic_energy, relaxation_time

    entry = record["sizes"][str(N)]
    meas = entry["measure"]
    lam = np.array(meas["eigenvalues"])
    c = ETA / K_SPRING
    gam = c * lam
    unit = meas["unit_seconds"]
    ex = entry["exact"]
    S_run = ex["attrs"]["samples"]
    K_exp = np.array(ex["data"]["kinetic_energy_expected"])
    # S_v at the lowest shell from the exact samples: per-sample relative variance
    sv, sv_err, sv_tau = (ex["data"][k][0] for k in ("sv", "sv_err", "sv_tau"))
    sv_expected = ex["data"]["sv_expected"][0]
    sv_relvar = S_run * sv_err ** 2 / (2 * sv_tau) / sv_expected ** 2
    kerr = np.array(ex["data"]["kinetic_energy_err"])
    kmean = np.array(ex["data"]["kinetic_energy"])
    ktau = np.array(ex["data"]["kinetic_energy_tau"])
    k_relvar = S_run * kerr ** 2 / (2 * ktau) / K_exp ** 2   # 2 in theory
    out = dict(N=N, n=meas["n"], lam=lam.tolist(), box=meas["box"][0], sv_q1=meas["sv_q1"],
               lam_max=meas["lam_max"], limit=meas["stability_limit"], unit=unit,
               setup=meas["setup_seconds"], sv_relvar=sv_relvar, k_relvar=k_relvar.tolist())
    # --- exact sampler
    S_k = math.ceil(2.0 / TARGET ** 2)
    S_k_measured = float(np.max(k_relvar)) / TARGET ** 2
    S_sv = sv_relvar / TARGET ** 2
    S_need = int(math.ceil(max(S_k, S_sv)))
    setup_ex = meas["setup_seconds"]["hessian"] + meas["setup_seconds"]["sampler_observers"]
    t_expected = meas["expected_sv_lowest_seconds"]
    t_sample = unit["exact_sample_observed"]
    z_k = (kmean - K_exp) / kerr
    z_sv = (sv - sv_expected) / sv_err
    cg = meas["cg_tolerance_check"]
    out["exact"] = dict(
        samples_K=S_k, samples_K_measured=S_k_measured, samples_sv=S_sv, samples=S_need,
        setup=setup_ex, per_sample=t_sample, expected=t_expected,
        wall=setup_ex + S_need * t_sample + t_expected,
        wall_run=ex["attrs"]["wall_seconds"], per_sample_run=ex["attrs"]["seconds_per_sample"],
        expected_run=ex["attrs"]["expected_seconds"], samples_run=S_run,
        sys_K=cg["max_rel_diff_K"], sys_sv=cg["max_rel_diff_sv"],
        z_K_max=float(np.max(np.abs(z_k))), chi2_K=float(np.sum(z_k ** 2)),
        z_sv=float(z_sv), rel_err_K_run=(kerr / K_exp).tolist(),
        rel_err_sv_run=float(sv_err / sv_expected),
        cg_iterations=ex["attrs"]["cg_iterations_mean"])
    out["exact"]["t0"] = setup_ex + t_expected
    out["exact"]["rate"] = t_sample          # wall per independent sample
    # --- tau of S_v(q_1): measured, or scaled from a measurement, or (nothing measured yet)
    # the ceiling m / gamma_1
    ts = tau_sv_for(record, N)
    if ts is None:
        ts = dict(value=1.0 / gam[0], err=0.0, reliable=False, measured=False, ref_N=None,
                  scale=None)
    out["tau_sv"] = ts
    tau_sv = ts["value"]
    # --- DPD-VV
    K0 = B / (2 * gam)
    out["dpdvv"] = {}
    tau_relax = relaxation_time(lam, gam, MASS)
    for dt in DTS:
        key = str(dt)
        if key in meas["refused"]:
            out["dpdvv"][key] = dict(dt=dt, stable=False, refused=meas["refused"][key])
            continue
        Kdt = dpdvv_kinetic_energy(lam, gam, MASS, dt, B)
        closed = np.array([ratio_closed_form(l_, g_, MASS, dt) for l_, g_ in zip(lam, gam)])
        assert np.allclose(Kdt / K0, closed, rtol=1e-9, atol=1e-12), "closed form mismatch"
        sys_k = np.abs(Kdt / K0 - 1)
        taus = np.array([discrete_tau(l_, g_, MASS, dt, SAMPLE_EVERY) for l_, g_ in zip(lam, gam)])
        n_k = 4.0 * taus / TARGET ** 2                      # K samples
        steps_k = int(math.ceil(np.max(n_k))) * SAMPLE_EVERY
        delta = SV_EVERY * dt
        tau_sv_samples = tau_sampled(tau_sv, delta)
        n_sv = 2.0 * tau_sv_samples * sv_relvar / TARGET ** 2
        steps_sv = int(math.ceil(n_sv)) * SV_EVERY
        steps_sv_ceiling = int(math.ceil(2.0 * tau_sampled(1.0 / gam[0], delta) * sv_relvar
                                         / TARGET ** 2)) * SV_EVERY
        prod = max(steps_k, steps_sv)
        prod = int(math.ceil(prod / SV_EVERY)) * SV_EVERY
        equil = int(math.ceil(EQUIL_TAUS * np.max(tau_relax) / dt))
        setup = meas["setup_seconds"]["hessian"] + meas["setup_seconds"]["stability_limit"] + \
            meas["setup_seconds"]["md_integrator_observers"]
        t_equil = equil * unit["step_bare"]
        wall = setup + t_equil + prod * unit["step_observed"]
        sys_sv = meas["sv_lanczos"]["bias"][key]
        out["dpdvv"][key] = dict(
            dt=dt, stable=True, equil_steps=equil, production_steps=prod, steps_K=steps_k,
            steps_sv=steps_sv, steps_sv_ceiling=steps_sv_ceiling, tau_K_samples=taus.tolist(),
            tau_K_continuous=(1.0 / (2 * gam * SAMPLE_EVERY * dt)).tolist(),
            sys_K=float(np.max(sys_k)), sys_K_lowest=float(sys_k[0]), sys_sv=float(abs(sys_sv)),
            sys_sv_signed=float(sys_sv), setup=setup, t_equil=t_equil,
            wall=wall, t0=setup + t_equil, rate=prod * unit["step_observed"],
            ke_bias=meas["ke_slq"][key])
    return out


def error_curve(t, t0, rate_at_target, sys):
    """Statistical and total error at wall times t for a method reaching TARGET after
    t0 + rate_at_target."""
    t = np.asarray(t, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        stat = TARGET * np.sqrt(rate_at_target / (t - t0))
    stat[t <= t0] = np.nan
    return stat, np.sqrt(stat ** 2 + sys ** 2)


def report(record, out_md, out_png):
    sizes = sorted(int(k) for k in record["sizes"])
    res = {N: analyse_size(record, N) for N in sizes}
    lines = _markdown(record, res)
    with open(out_md, "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    _figure(res, out_png)
    print(f"wrote {out_md} and {out_png}")


def _fmt_time(s):
    if s < 100:
        return f"{s:.3g} s"
    if s < 3600 * 2:
        return f"{s:.0f} s"
    if s < 86400 * 3:
        return f"{s / 3600:.3g} h"
    if s < 86400 * 365:
        return f"{s / 86400:.3g} d"
    return f"{s / 86400 / 365:.3g} y"


def _markdown(record, res):
    sizes = sorted(res)
    L = []
    L.append("# Speed against error: DPD-VV against the exact sampler (normal model)")
    L.append("")
    big = max(sizes)
    rb = res[big]
    fac = rb["dpdvv"][str(PAPER_DT)]["wall"] / rb["exact"]["wall"]
    L.append(f"The exact sampler reaches 5 % relative statistical error on K_l of the ten "
             f"lowest modes and on S_v at the lowest q shell **{fac:.3g} times faster** than "
             f"DPD-VV at the paper's dt = {PAPER_DT} for N = {big} (measured per-step and "
             f"per-sample costs times exactly counted steps and samples; see below what is "
             f"measured and what is extrapolated).")
    small = min(sizes)
    rs = res[small]
    fs = rs["dpdvv"][str(PAPER_DT)]["wall"] / rs["exact"]["wall"]
    steps_ratio = rs["lam"][0] / rb["lam"][0]
    cost = lambda r: r["unit"]["exact_sample_observed"] / r["unit"]["step_observed"]  # noqa: E731
    d_big = rb["dpdvv"][str(DTS[-1])]
    L.append("")
    L.append(f"The factor grows with N: {fs:.3g} at N = {small}, {fac:.3g} at N = {big}. An "
             f"independent sample of the slowest mode costs DPD-VV one relaxation time "
             f"m / gamma_1 = m k / (eta_n lambda_1), and lambda_1 falls like N^(-2/3) "
             f"({steps_ratio:.3g} times more steps at N = {big}), while one exact sample costs "
             f"{cost(rs):.0f} observed DPD-VV steps at N = {small} and {cost(rb):.0f} at "
             f"N = {big}: {steps_ratio:.3g} / {cost(rb) / cost(rs):.3g} = "
             f"{steps_ratio * cost(rs) / cost(rb):.3g}, the growth of the factor (roughly the "
             f"factor is (m / gamma_1) / dt divided by the cost of a sample in steps, both "
             f"methods needing 800 independent samples). The cost ratio grows because, from "
             f"N = {small} to {big}, a bare DPD-VV step gets "
             f"{rb['unit']['step_bare'] / rs['unit']['step_bare']:.2g} times dearer (per-call "
             f"overhead weighs at small N), an exact sample "
             f"{rb['unit']['exact_sample_bare'] / rs['unit']['exact_sample_bare']:.2g} times bare "
             f"(CG iterations per solve {rs['exact']['cg_iterations']:.1f} and "
             f"{rb['exact']['cg_iterations']:.1f}) and "
             f"{rb['unit']['exact_sample_observed'] / rs['unit']['exact_sample_observed']:.2g} "
             f"times with the observables, which the sampler evaluates at every sample (S_v over "
             f"more wave vectors). At the largest stable dt = {DTS[-1]} DPD-VV is "
             f"only {d_big['wall'] / rb['exact']['wall']:.3g} times slower at N = {big} and its "
             f"bias on these observables is still small ({d_big['sys_K']:.1g} on K_l, "
             f"{d_big['sys_sv']:.1g} on S_v(q_1)), though the stiff modes are off by more (the "
             f"kinetic energy per particle by "
             f"{abs(rb['dpdvv'][str(DTS[-1])]['ke_bias']['mean']) * 100:.1f} %).")
    L.append("")
    L.append("Reproduce with:")
    L.append("")
    L.append("```sh")
    L.append(f"export OMP_NUM_THREADS=1 && {shown(record['argv'])}")
    L.append("```")
    L.append("")
    dirty = " (with uncommitted changes in the tree)" if record.get("dirty") else ""
    L.append(f"- date: {record['date']}; commit {record['commit']}{dirty}; "
             f"host {record['host']}, `nproc` {record['nproc']}; "
             f"{record['ranks']} MPI ranks for every run; OMP_NUM_THREADS=1")
    L.append(f"- 1/5/15-minute load average at start {record['load_start']}, at the end "
             f"{record['load_end']}"
             + (": the cores were shared with other jobs, so absolute times are noisy"
                if max(float(x) for x in (record['load_start'] + ' ' + record['load_end']).split())
                > float(record['nproc']) else "")
             + f"; the DPD-VV and exact per-unit costs were measured side by side, "
             f"interleaved, in one job per N (medians of "
             f"{record['sizes'][str(sizes[0])]['measure']['rounds']} rounds), so their ratio is "
             f"the robust number")
    L.append(f"- model: normal damping, eta_n = {ETA}, B = {B}, m = k = 1; packings "
             f"phi = 0.74, seed 1; total benchmark time {record['total_seconds']:.0f} s")
    L.append("")
    L.append("## Results")
    L.append("")
    L.append("Wall time to 5 % = set-up + equilibration + production (DPD-VV) or set-up + "
             "samples + expected values (exact), from the unit costs measured side by side "
             "times the step or sample counts; *M*: that many steps or samples were also run "
             "end to end here (see Checks), *E*: extrapolated (unit cost times an exactly "
             "computed count, "
             "not run). The systematic "
             "error is against the exact K_l = B / (2 gamma_l) and S_v.")
    L.append("")
    L.append("| N | method | status | equil. steps | production steps / samples | unit cost "
             "[ms] | wall to 5 % | sys. error K_l (max of 10) | sys. error S_v(q_1) | exact "
             "faster by |")
    L.append("|---:|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for N in sizes:
        r = res[N]
        e = r["exact"]
        for dt in DTS:
            d = r["dpdvv"][str(dt)]
            if not d["stable"]:
                L.append(f"| {N} | DPD-VV dt = {dt} | unstable: {d['refused']} | | | | | | | |")
                continue
            measured = (record["sizes"][str(N)].get("md_full_dt") == dt)
            tag = "M" if measured else "E"
            L.append(f"| {N} | DPD-VV dt = {dt} | stable (dt <= {r['limit']:.3g}) | "
                     f"{d['equil_steps']:.3g} | "
                     f"{d['production_steps']:.3g} | {r['unit']['step_observed'] * 1e3:.3f} | "
                     f"{_fmt_time(d['wall'])} ({tag}) | {d['sys_K']:.2g} | {d['sys_sv']:.2g} | "
                     f"{d['wall'] / e['wall']:.3g} |")
        tag = "M" if e["samples_run"] >= e["samples"] else "E"
        L.append(f"| {N} | exact sampler | CG rtol 1e-10 | 0 | {e['samples']} | "
                 f"{e['per_sample'] * 1e3:.1f} | {_fmt_time(e['wall'])} ({tag}) | "
                 f"{e['sys_K']:.1g} | {e['sys_sv']:.1g} | 1 |")
    L.append("")
    unstable = [(N, dt) for N in sizes for dt in DTS if not res[N]["dpdvv"][str(dt)]["stable"]]
    open_fraction = {N: record["sizes"][str(N)]["exact"]["attrs"].get(
        "contacts_open_fraction_mean", math.nan) for N in sizes}
    L.append("Stability: " + ("granmpi refuses " + ", ".join(f"dt = {dt} at N = {N}"
                                                           for N, dt in unstable)
                              if unstable else "all seven dt lie below the DPD-VV stability "
                              "limit of both packings, so none is refused") + "; just above the "
             "limit granmpi says: *" + record["sizes"][str(sizes[-1])]["measure"].get(
                 "refused_example", "?") + "*. At B = 1e-4 md and sample warn that "
             + ", ".join(f"{open_fraction[N]:.2f}"
                         for N in sizes) + " of the contacts (N = " + ", ".join(map(str, sizes))
             + ") are open at an exact sample (the linear model is stretched, as the "
             "README says); both methods sample the same linear model, so the comparison "
             "stands.")
    L.append("")
    L.append("Speed-up of the exact sampler (wall time of DPD-VV to 5 % / wall time of the "
             "exact sampler to 5 %):")
    L.append("")
    L.append("| dt | " + " | ".join(f"N = {N}" for N in sizes) + " |")
    L.append("|---:|" + "---:|" * len(sizes))
    for dt in DTS:
        cells = []
        for N in sizes:
            d = res[N]["dpdvv"][str(dt)]
            cells.append(f"{d['wall'] / res[N]['exact']['wall']:.3g}" if d["stable"]
                         else "unstable")
        L.append(f"| {dt} | " + " | ".join(cells) + " |")
    L.append("")
    L.append("![error against wall time](speed-error.png)")
    L.append("")
    L.append("## Where the time goes")
    L.append("")
    L.append("| N | lambda_1 | lambda_max | DPD-VV limit | slowest m/gamma_l | bare step [ms] | "
             "step + observables [ms] | exact sample bare [ms] | exact sample + observables "
             "[ms] | CG its/solve | set-up md / exact [s] | expected S_v(q_1) [s] |")
    L.append("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for N in sizes:
        r, e, u = res[N], res[N]["exact"], res[N]["unit"]
        d0 = r["dpdvv"][str(PAPER_DT)]
        L.append(f"| {N} | {r['lam'][0]:.4g} | {r['lam_max']:.4g} | {r['limit']:.4g} | "
                 f"{1 / (ETA * r['lam'][0]):.4g} | {u['step_bare'] * 1e3:.3f} | "
                 f"{u['step_observed'] * 1e3:.3f} | {u['exact_sample_bare'] * 1e3:.1f} | "
                 f"{u['exact_sample_observed'] * 1e3:.1f} | {e['cg_iterations']:.1f} | "
                 f"{d0['setup']:.2f} / {e['setup']:.2f} | {e['expected']:.2f} |")
    L.append("")
    sample_in_steps = {N: res[N]["unit"]["exact_sample_observed"] / res[N]["unit"]["step_observed"]
                       for N in sizes}
    L.append("One exact sample costs as many seconds as "
             + ", ".join(f"{sample_in_steps[N]:.0f} "
                         f"observed DPD-VV steps (N = {N})" for N in sizes)
             + "; one independent sample of the slowest mode costs DPD-VV one relaxation time "
             + ", ".join(f"m / gamma_1 = {1 / (ETA * res[N]['lam'][0]) / PAPER_DT:.3g} steps at dt "
                         f"= {PAPER_DT} (N = {N})" for N in sizes) + ".")
    L.append("")
    L.append("## What is measured and what is extrapolated")
    L.append("")
    L.append("**Measured** in this run: per-unit costs (side by side, in one MPI job per N: "
             "a bare DPD-VV step; a step with the observables at md's default cadences (K_l, "
             "energies and the contact check every 10 steps, S_v at 10 exact shells plus bins "
             "up to 2 pi, and Psi, every 500), averaged over whole 500-step cycles; an exact "
             "sample with and without the same observables, each of them sampled); "
             "the set-up times (Hessian assembly, SLEPc lambda_max for the stability limit, "
             "integrator and observers; sampler with GAMG set-up); the expected S_v of the "
             "lowest shell (6 CG solves per wave vector); the per-sample variance of S_v(q_1) "
             "(from the exact samples); the integrated autocorrelation time of S_v(q_1) (blocking, "
             "in DPD-VV runs at N = " + ", ".join(str(N) for N in sizes
                                                if res[N]["tau_sv"]["measured"]) + ")"
             "; the end-to-end runs below.")
    L.append("")
    L.append("**Exact formulas** (no fit): equilibration = 5 slowest relaxation times of the ten "
             "modes (`theory.relaxation_time`, md's default); production for K_l: v_l is "
             "Gaussian, Var(K_l) = 2 K_l^2, so the relative error after n samples is "
             "sqrt(4 tau_l / n) with tau_l the integrated autocorrelation time of v_l^2 in "
             "samples (a sample every 10 steps), computed from the DPD-VV map of the mode: "
             "Cov(v_{n+k}, v_n) = (M^k S)_vv = sum_i a_i mu_i^k, tau = 1/2 + sum_ij a_i a_j "
             "r_ij / (1 - r_ij) / S_vv^2, r_ij = (mu_i mu_j)^10. In continuous time it is "
             "m / (2 gamma_l) for any lambda_l (the squared correlation function of a damped "
             "oscillator integrates to that), so 5 % takes 800 m / gamma_l, i.e. 800 relaxation "
             "times, the exact sampler's 2 / 0.05^2 = 800 samples. The ten modes are nearly "
             "degenerate, the lowest one sets the length. Systematic K_l error: "
             "`theory.dpdvv_kinetic_energy` (a closed form, K(dt)/K(0) = 2 (8 - 6G - 2L + 2G^2 + "
             "GL) / (16 - 8G - 4L + 2G^2 + GL), G = gamma dt / m, L = lambda dt^2 / m, "
             "checked against it in the script, is used for speed; to first order the bias is "
             "-gamma dt / 4m). Systematic S_v error: (2 / m N n_q) sum_a w_a^T [K_dt(H) - "
             "K_0(H)] w_a over the 6 n_q real plane-wave vectors of the shell, Lanczos quadrature "
             f"({LANCZOS_STEPS} steps; the same quadrature of K_0 reproduces the CG expected value "
             "to " + ", ".join(
                 f"{abs(record['sizes'][str(N)]['measure']['sv_lanczos']['sv0_vs_cg']):.1g} "
                 f"(N = {N})" for N in sizes) + ").")
    L.append("")
    scaled = [N for N in sizes if not res[N]["tau_sv"]["measured"]]
    text = ("**Extrapolated**: DPD-VV runs to 5 % at every dt except the end-to-end one (the "
            "wall time is the measured unit cost times the exact step count; set-up and "
            "equilibration included). The exact sampler's wall time where fewer samples were "
            "run than needed (marked E) is the measured per-sample cost times the sample count "
            "(samples are independent and cost the same). ")
    if scaled:
        text += ("The autocorrelation time of S_v(q_1) at " + ", ".join(
            f"N = {N} (from N = {res[N]['tau_sv']['ref_N']}, times lambda_1 ratio "
            f"{res[N]['tau_sv']['scale']:.3g})" for N in scaled) + ": the modes that carry "
            "S_v at the lowest |q| are the sound waves at that |q|, whose damping scales like "
            "lambda_1's. ")
    at_paper_dt = {N: res[N]["dpdvv"][str(PAPER_DT)] for N in sizes}
    text += ("S_v(q_1) has tau_int " + ", ".join(
        f"{res[N]['tau_sv']['value']:.3g} "
        f"({'measured' if res[N]['tau_sv']['measured'] else 'scaled'}"
        f"; m / (2 gamma_1) = {1 / (2 * ETA * res[N]['lam'][0]):.3g}) at N = {N}" for N in sizes)
        + ", comparable to the slowest mode's, but it fluctuates much less (per-sample "
        "relative variance " + ", ".join(f"{res[N]['sv_relvar']:.3f}" for N in sizes)
        + " against 2 for K_l: it averages 6 n_q = 18 plane-wave components), so it never "
        "sets the length: at dt = 0.005 it needs " + ", ".join(
            f"{at_paper_dt[N]['steps_sv'] / at_paper_dt[N]['steps_K']:.2g}"
            f" (N = {N})" for N in sizes) + " of the K_l production, and even a tau of "
        "m / gamma_1, a generous ceiling, would give " + ", ".join(
            f"{at_paper_dt[N]['steps_sv_ceiling'] / at_paper_dt[N]['steps_K']:.2g}"
            for N in sizes) + ".")
    L.append(text)
    L.append("")
    L.append("## Checks")
    L.append("")
    for N in sizes:
        entry = record["sizes"][str(N)]
        r = res[N]
        e = r["exact"]
        L.append(f"**Exact sampler, N = {N}** ({e['samples_run']} samples, `granmpi sample`, "
                 f"wall {e['wall_run']:.1f} s = {e['per_sample_run'] * 1e3:.1f} ms per sample + "
                 f"{e['expected_run']:.1f} s expected values; the observables there have 1 exact "
                 f"shell instead of 10): sampled against expected K_l: largest |z| "
                 f"{e['z_K_max']:.2f}, chi^2 = {e['chi2_K']:.1f} for 10 modes; S_v(q_1): z = "
                 f"{e['z_sv']:.2f}; relative error of K_l "
                 f"{min(e['rel_err_K_run']):.3f} .. {max(e['rel_err_K_run']):.3f} (sqrt(2 / S) "
                 f"= {math.sqrt(2 / e['samples_run']):.3f}); per-sample relative variance of "
                 f"K_l {min(r['k_relvar']):.2f} .. {max(r['k_relvar']):.2f} (2 in theory: "
                 f"{e['samples_K_measured']:.0f} samples for 5 % on the worst), of S_v(q_1) "
                 f"{r['sv_relvar']:.3f} ({e['samples_sv']:.0f} samples for 5 %). CG "
                 f"tolerance: the same "
                 f"{entry['measure']['cg_tolerance_check']['samples']} "
                 f"samples at rtol 1e-10 and "
                 f"{entry['measure']['cg_tolerance_check']['tight_rtol']:g} differ by at most "
                 f"{e['sys_K']:.1g} "
                 f"in K_l and {e['sys_sv']:.1g} in S_v(q_1): the exact sampler's systematic "
                 f"error.")
        L.append("")
        L.extend(_md_checks(entry, r, N))
    return L + _commands(record)


def _md_checks(entry, r, N):
    L = []
    for key, what in (("md_full", "end to end, default cadences, production of the predicted "
                                  "length for 5 %"),
                      ("md_sv", "S_v of the lowest shell only, every 5 steps")):
        if key not in entry:
            continue
        md = entry[key]
        d, a = md["data"], md["attrs"]
        dt = a["dt"]
        plan = r["dpdvv"][str(dt)]
        lam = np.array(r["lam"])
        K0 = B / (2 * ETA * lam)
        kmean, kerr = np.array(d["kinetic_energy"]), np.array(d["kinetic_energy_err"])
        ktau = np.array(d["kinetic_energy_tau"])
        Kdt = K0 * np.array([ratio_closed_form(l_, ETA * l_, MASS, dt) for l_ in lam])
        z = (kmean - Kdt) / kerr
        pred_tau = np.array([discrete_tau(l_, ETA * l_, MASS, dt, a["sample_every"])
                             for l_ in lam])
        pred_err = np.sqrt(4 * pred_tau / a["n_samples"])
        ke = a["kinetic_energy_per_particle"]
        ke_err = a["kinetic_energy_per_particle_err"]
        ex = entry["exact"]["attrs"]
        ke_ex, ke_ex_err = ex["kinetic_energy_per_particle"], ex["kinetic_energy_per_particle_err"]
        meas_bias = ke / ke_ex - 1
        meas_bias_err = math.hypot(ke_err / ke_ex, ke * ke_ex_err / ke_ex ** 2)
        slq = plan["ke_bias"]
        sv_exp = entry["exact"]["data"]["sv_expected"][0]
        sv_m, sv_e = d["sv"][0], d["sv_err"][0]
        L.append(f"**DPD-VV, N = {N}, dt = {dt}** ({what}; {a['equil_steps']} + "
                 f"{a['production_steps']} steps, `granmpi md`):")
        L.append("")
        L.append(f"- K_l: measured relative error {np.min(kerr / kmean):.4f} .. "
                 f"{np.max(kerr / kmean):.4f}, predicted {np.min(pred_err):.4f} .. "
                 f"{np.max(pred_err):.4f}; blocking tau (samples of 10 steps) "
                 f"{np.min(ktau):.1f} .. {np.max(ktau):.1f}, predicted from the DPD-VV map "
                 f"{np.min(pred_tau):.1f} .. {np.max(pred_tau):.1f} (continuous m / (2 gamma_l "
                 f"10 dt): {np.min(1 / (2 * ETA * lam * 10 * dt)):.1f} .. "
                 f"{np.max(1 / (2 * ETA * lam * 10 * dt)):.1f}); ratio measured/predicted tau "
                 f"{np.min(ktau / pred_tau):.2f} .. {np.max(ktau / pred_tau):.2f}, mean "
                 f"{np.mean(ktau / pred_tau):.2f} (reliable flags: "
                 f"{int(np.sum(d['kinetic_energy_reliable']))}/10)")
        L.append(f"- K_l against the DPD-VV prediction K_l(dt) (bias {plan['sys_K_lowest']:.1e} "
                 f"for mode 1, {plan['sys_K']:.1e} at most, below the error bars: not "
                 f"resolvable): largest |z| {np.max(np.abs(z)):.2f}, chi^2 = "
                 f"{np.sum(z ** 2):.1f} for 10 modes")
        L.append(f"- kinetic energy per particle (all 3N modes; resolvable): DPD-VV / exact "
                 f"sampler - 1 = {meas_bias:+.4f} +- {meas_bias_err:.4f}; predicted "
                 f"from theory.dpdvv_kinetic_energy's formula over the whole spectrum "
                 f"(stochastic Lanczos quadrature, {SLQ_VECTORS} vectors) {slq['mean']:+.4f} +- "
                 f"{slq['err']:.4f}")
        L.append(f"- S_v(q_1): {sv_m:.5g} +- {sv_e:.2g} against the exact {sv_exp:.5g} (z = "
                 f"{(sv_m - sv_exp * (1 + plan['sys_sv_signed'])) / sv_e:.2f} against the "
                 f"DPD-VV prediction, bias {plan['sys_sv_signed']:+.1e}); blocking tau "
                 f"{d['sv_tau'][0]:.2f} samples of {a['sv_every']} steps, per-sample relative "
                 f"variance "
                 f"{a['n_sv_samples'] * sv_e ** 2 / (2 * d['sv_tau'][0]) / sv_exp ** 2:.3f}"
                 f" (exact sampler: {r['sv_relvar']:.3f})")
        if key == "md_full":
            u = r["unit"]
            pred_wall = plan["setup"] + a["equil_steps"] * u["step_bare"] + \
                a["production_steps"] * u["step_observed"]
            L.append(f"- wall time: {a['wall_seconds']:.1f} s of stepping (md's own clock) + "
                     f"set-up; predicted from the unit costs {pred_wall - plan['setup']:.1f} s "
                     f"+ {plan['setup']:.1f} s set-up (ratio "
                     f"{a['wall_seconds'] / (pred_wall - plan['setup']):.2f}; the load changes "
                     f"between the two)")
        else:
            ts = r["tau_sv"]
            L.append(f"- integrated autocorrelation time of S_v(q_1): {ts['value']:.3g} +- "
                     f"{ts['err']:.2g} time units (from the blocking tau, reliable flag "
                     f"{ts['reliable']}; m / (2 gamma_1) = {1 / (2 * ETA * lam[0]):.3g}): the "
                     "value used for S_v's production length")
        L.append("")
    return L


def _commands(record):
    L = ["## Commands", "",
         "The packings and their modes (reused from the work directory when present; the "
         "commands as stored in the files, run under `mpirun -n <ranks>` from the repository "
         "root):", ""]
    for N, entry in sorted(record["sizes"].items(), key=lambda kv: int(kv[0])):
        pv = entry.get("provenance", {})
        L.append(f"- N = {N}: `mpirun -n {pv.get('pack_ranks', '?')} {shown(pv.get('pack', '?'))}` "
                 f"(minimisation {pv.get('pack_seconds', math.nan):.0f} s, made "
                 f"{pv.get('created', '?')}), then `mpirun -n {pv.get('pack_ranks', '?')} "
                 f"{shown(pv.get('modes', '?'))}` "
                 f"(eigensolve {pv.get('modes_seconds', math.nan):.0f} s)")
    L += ["", "Every command this run of the benchmark ran, its wall time and the 1-minute "
          "load before / after:", ""]
    for c in record["commands"]:
        L.append(f"- {c['what']} [{c['wall']:.1f} s, load {c['load']}]: "
                 f"`{shown(c['command'])}`")
    L.append("")
    return L


def _figure(res, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted(res)
    fig, axes = plt.subplots(1, len(sizes) + 1, figsize=(4.2 * (len(sizes) + 1), 3.8),
                             dpi=80)
    cmap = plt.get_cmap("viridis")
    for ax, N in zip(axes, sizes):
        r = res[N]
        walls = [d["wall"] for d in r["dpdvv"].values() if d["stable"]] + [r["exact"]["wall"]]
        t = np.logspace(math.log10(min(walls) / 30), math.log10(max(walls) * 30), 400)
        for i, dt in enumerate(DTS):
            d = r["dpdvv"][str(dt)]
            if not d["stable"]:
                continue
            col = cmap(i / (len(DTS) - 1) * 0.9)
            stat, tot = error_curve(t, d["t0"], d["rate"], max(d["sys_K"], d["sys_sv"]))
            ax.loglog(t, stat, color=col, lw=1.3, label=f"DPD-VV dt={dt}")
            ax.loglog(t, tot, color=col, lw=1.0, ls="--")
            ax.plot(d["wall"], TARGET, "o", color=col, ms=3)
        e = r["exact"]
        stat, tot = error_curve(t, e["t0"], e["samples"] * e["rate"], max(e["sys_K"], e["sys_sv"]))
        ax.loglog(t, stat, color="crimson", lw=2, label="exact sampler")
        ax.loglog(t, tot, color="crimson", lw=1, ls="--")
        ax.plot(e["wall"], TARGET, "o", color="crimson", ms=4)
        ax.axhline(TARGET, color="grey", lw=0.6)
        ax.set_ylim(1e-4, 1)
        ax.set_xlabel("wall time [s] (2 ranks)")
        ax.set_ylabel("relative error (worst of K_1..K_10, S_v(q_1))")
        ax.set_title(f"N = {r['n']}: solid statistical, dashed total", fontsize=9)
        ax.grid(True, which="major", lw=0.3)
    axes[0].legend(fontsize=6, loc="lower left")
    ax = axes[-1]
    for i, dt in enumerate(DTS):
        x = [res[N]["n"] for N in sizes if res[N]["dpdvv"][str(dt)]["stable"]]
        y = [res[N]["dpdvv"][str(dt)]["wall"] / res[N]["exact"]["wall"] for N in sizes
             if res[N]["dpdvv"][str(dt)]["stable"]]
        col = cmap(i / (len(DTS) - 1) * 0.9)
        ax.loglog(x, y, "o-", color=col)
        if x:
            ax.text(x[-1] * 1.08, y[-1], f"dt={dt}", fontsize=7, color=col, va="center")
    ax.axhline(100, color="crimson", lw=0.8, ls=":")
    ax.text(res[sizes[0]]["n"] * 1.05, 92, "100x at dt=0.005", fontsize=7, color="crimson",
            va="top")
    ns = [res[N]["n"] for N in sizes]
    ax.set_xlim(min(ns) / 1.4, max(ns) * 2.2)
    ax.set_xticks(ns)
    ax.set_xticks([], minor=True)
    ax.set_xticklabels([str(n_) for n_ in ns])
    ax.set_xlabel("N")
    ax.set_ylabel("speed-up: DPD-VV time / exact time to 5 %")
    ax.set_title("exact sampler's speed-up", fontsize=9)
    ax.grid(True, which="major", lw=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    fig.savefig(os.path.splitext(path)[0] + ".pdf")  # PNG for the docs, PDF for papers
    plt.close(fig)
