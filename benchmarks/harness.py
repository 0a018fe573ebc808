"""What the benchmark scripts share: the measurements around the code they time.

Every benchmark in this folder times granmpi through its public API or its
command line; what is not the benchmark itself lives here, once:

- the machine's state: :func:`loadavg`, :func:`revision` (the git commit the
  numbers belong to), :func:`nproc`, :func:`cpu_model`, :func:`stamp` (load and
  revision with the date and the host);
- peak memory: :func:`own_peak_mib` (this process, ``resource``) and, for
  child processes, :func:`time_prefix` / :func:`peak_mib` (GNU
  ``/usr/bin/time -f "MAXRSS %M"`` around every rank, one line each);
- running commands: :func:`child_env` (one thread per rank, root allowed for
  Open MPI, the repository on ``PYTHONPATH``), :func:`mpirun`, :func:`run`
  (wall time, optional timeout that stops the command's whole process group);
- timing in one process: :func:`interleaved` (A/B side by side: every round
  times each operation once, the order rotating, barriers between, the
  largest time over the ranks), :func:`timed` and :func:`batch_sizes`;
- records: :func:`append_record` (one JSON object a line, the format of
  ``docs/benchmarks/*.jsonl``), :func:`read_records`, and :func:`shown` (no
  machine's paths in a record);
- the common options: :func:`parser` (``--out``, ``--rounds``, ``--seeds``,
  ``--smoke``/``--tiny``).

``--smoke`` runs a benchmark at a tiny size in seconds: ``tests/test_benchmarks.py``
runs every live benchmark that way, so that none goes stale unseen. Its
numbers mean nothing.
"""

import argparse
import datetime
import json
import math
import os
import platform
import resource
import signal
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GNU_TIME = "/usr/bin/time"
VENV_PYTHON = os.path.join(ROOT, ".venv", "bin", "python")


# ------------------------------------------------------------------ records

def shown(arg):
    """A command-line argument as the results show it: a path under the
    repository relative to its root, any other absolute path by its name only
    (no machine's paths in the records)."""
    arg = str(arg)
    if not os.path.isabs(arg):
        return arg
    if arg.startswith(ROOT + os.sep):
        return os.path.relpath(arg, ROOT)
    return os.path.basename(arg)


def append_record(path, record, **dumps):
    """Append ``record`` as one JSON line to ``path`` (nothing if path is None)."""
    line = json.dumps(record, **dumps)
    if path:
        folder = os.path.dirname(os.path.abspath(path))
        os.makedirs(folder, exist_ok=True)
        with open(path, "a") as f:
            f.write(line + "\n")
    return line


def read_records(path):
    """Every JSON line of ``path``, in order."""
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


# ------------------------------------------------------------------ machine state

def loadavg():
    """The 1, 5 and 15-minute load averages (floats): whether something else used the CPUs."""
    try:
        return list(os.getloadavg())
    except OSError:
        return [math.nan] * 3


def _git(*args):
    try:
        out = subprocess.run(["git", "-C", ROOT, *args], capture_output=True, text=True)
    except OSError:
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


def revision():
    """The short git commit of the working tree ('' outside a git checkout)."""
    return _git("rev-parse", "--short", "HEAD")


def dirty():
    """Whether tracked files differ from the commit."""
    return bool(_git("status", "--porcelain", "--untracked-files=no"))


def nproc():
    """The machine's CPU count as ``nproc --all`` gives it (plain nproc honours
    OMP_NUM_THREADS, which the runs set to 1)."""
    try:
        return subprocess.run(["nproc", "--all"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return str(os.cpu_count())


def cpu_model():
    """The CPU's model name."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def now():
    """The UTC date and time, to the second, ISO 8601."""
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def stamp():
    """Where and when: date, git revision, host, CPU count, load average."""
    return dict(date=now(), revision=revision(), host=platform.node(), cpus=os.cpu_count(),
                load=loadavg())


# ------------------------------------------------------------------ peak memory

def own_peak_mib():
    """This process's peak resident set size so far, MiB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def children_peak_mib():
    """The largest peak resident set size of the waited-for child processes, MiB."""
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024.0


def time_prefix(rss_file):
    """``/usr/bin/time`` appending "MAXRSS <kB>" to rss_file; [] when it is missing.

    Put it between ``mpirun -n P`` and the program, so that every rank writes
    its own line (short O_APPEND writes do not interleave)."""
    if rss_file is None or not os.access(GNU_TIME, os.X_OK):
        return []
    return [GNU_TIME, "-a", "-o", str(rss_file), "-f", "MAXRSS %M"]


def peak_mib(rss_file):
    """The largest "MAXRSS <kB>" line of rss_file, MiB (nan if none)."""
    try:
        with open(rss_file) as f:
            values = [int(line.split()[1]) for line in f if line.startswith("MAXRSS")]
    except OSError:
        return math.nan
    return max(values) / 1024.0 if values else math.nan


def rss_lines(rss_file):
    """How many ranks wrote a MAXRSS line to rss_file."""
    try:
        with open(rss_file) as f:
            return sum(1 for line in f if line.startswith("MAXRSS"))
    except OSError:
        return 0


# ------------------------------------------------------------------ commands

def python():
    """The interpreter that runs granmpi: the repository's .venv when there is one."""
    return VENV_PYTHON if os.path.exists(VENV_PYTHON) else sys.executable


def child_env(**extra):
    """Environment for every benchmarked process: one thread per MPI rank, Open MPI
    allowed to run as root, the repository importable."""
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
               MKL_NUM_THREADS="1", NUMEXPR_NUM_THREADS="1", H5PY_ALWAYS_USE_MPI="1",
               OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    env["PYTHONPATH"] = os.pathsep.join([ROOT] + ([env["PYTHONPATH"]]
                                                  if env.get("PYTHONPATH") else []))
    env.update(extra)
    return env


def mpirun(ranks, mpirun_exe="mpirun"):
    """``mpirun --oversubscribe -n RANKS`` (also for one rank, as the records were made)."""
    return [mpirun_exe, "--oversubscribe", "-n", str(ranks)]


def run(cmd, timeout=None, stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=None,
        env=None):
    """Run cmd; return dict(rc, wall, stdout, stderr, timed_out, load=[before, after]).

    The command leads its own process group: at the timeout the whole group is
    stopped (TERM, then KILL), so nothing is left running on a core; rc is then
    None. stdout/stderr: PIPE (text returned) or an open file."""
    load_before = loadavg()
    t0 = time.perf_counter()
    try:
        proc = subprocess.Popen(cmd, stdout=stdout, stderr=stderr, cwd=cwd, text=True,
                                env=child_env() if env is None else env,
                                start_new_session=True)
    except OSError as exc:
        return dict(rc=None, wall=None, stdout="", stderr=f"cannot start {cmd[0]}: {exc}",
                    timed_out=False, load=[load_before, loadavg()])
    timed_out = False
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        timed_out = True
        for sig in (signal.SIGTERM, signal.SIGKILL):
            try:
                os.killpg(proc.pid, sig)
            except ProcessLookupError:
                break
            try:
                out, err = proc.communicate(timeout=10)
                break
            except subprocess.TimeoutExpired:
                continue
    wall = time.perf_counter() - t0
    return dict(rc=None if timed_out else proc.returncode, wall=wall, stdout=out or "",
                stderr=err or "", timed_out=timed_out, load=[load_before, loadavg()])


# ------------------------------------------------------------------ timing in one process

def batch_sizes(ops, least=1, target=0.02, most=1000, comm=None):
    """Calls per timing of each operation: enough for ``target`` seconds (one warm-up call
    each, the largest time over the ranks), at least ``least``, at most ``most``."""
    out = {}
    for name, fn in ops.items():
        t = timed(fn, 1, comm)
        out[name] = int(min(most, max(least, math.ceil(target / max(t, 1e-6)))))
    return out


def timed(fn, count=1, comm=None):
    """Seconds per call of ``count`` calls of fn, between barriers when ``comm`` is given
    (then the largest over the ranks)."""
    if comm is not None:
        comm.Barrier()
    t = time.perf_counter()
    for _ in range(count):
        fn()
    if comm is not None:
        comm.Barrier()
    seconds = (time.perf_counter() - t) / count
    if comm is not None:
        from mpi4py import MPI

        seconds = comm.allreduce(seconds, op=MPI.MAX)
    return seconds


def interleaved(ops, rounds, batch=None, comm=None, progress=None):
    """Seconds per call of every operation, in interleaved rounds: {name: [per round]}.

    ``ops``: {name: callable}. Every round times each operation once, for
    ``batch[name]`` calls (default 1), the order rotating by one each round,
    between barriers when ``comm`` is given; each time is the largest over the
    ranks. A and B measured this way see the same machine. ``progress(round,
    times)`` is called after every round."""
    names = list(ops)
    batch = batch or {}
    times = {name: [] for name in names}
    for r in range(rounds):
        k = r % len(names)
        for name in names[k:] + names[:k]:
            times[name].append(timed(ops[name], batch.get(name, 1), comm))
        if progress:
            progress(r, times)
    return times


def median(values):
    values = sorted(values)
    n = len(values)
    if not n:
        return math.nan
    return values[n // 2] if n % 2 else 0.5 * (values[n // 2 - 1] + values[n // 2])


# ------------------------------------------------------------------ options

def parser(description, out=None, rounds=None, seeds=None, smoke=True, **kwargs):
    """An ArgumentParser with the options every benchmark spells the same way.

    ``out``: default of ``--out`` (the results file; a string, or True for
    required); ``rounds``: default of ``--rounds`` (interleaved rounds);
    ``seeds``: default list of ``--seeds``; ``smoke``: ``--smoke`` (alias
    ``--tiny``), a tiny run of a few seconds that only checks the script works."""
    ap = argparse.ArgumentParser(description=description, **kwargs)
    add_common(ap, out, rounds, seeds, smoke)
    return ap


def add_common(ap, out=None, rounds=None, seeds=None, smoke=True):
    """Add the common options to an existing (sub)parser."""
    if out is True:
        ap.add_argument("--out", required=True, help="the results file")
    elif out:
        ap.add_argument("--out", default=out, help=f"the results file (default {shown(out)})")
    elif out is not None:
        ap.add_argument("--out", default=None, help="append the record (a JSON line) to this file")
    if rounds is not None:
        ap.add_argument("--rounds", type=int, default=rounds,
                        help=f"interleaved rounds (default {rounds})")
    if seeds is not None:
        ap.add_argument("--seeds", type=int, nargs="+", default=list(seeds),
                        help=f"seeds (default {' '.join(map(str, seeds))})")
    if smoke:
        ap.add_argument("--smoke", "--tiny", action="store_true",
                        help="a tiny run of a few seconds: checks the script, measures nothing")
    return ap
