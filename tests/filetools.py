"""Helpers of the file tests: every object of an HDF5 file, a small file written on rank 0,
and the kill points of the child processes that are killed half way through a write.

A child script (``python -c CODE``, run by :func:`run_child`) imports this module
for :func:`die`, :func:`die_after` and :func:`die_at_copy`.
"""

import os
import signal
import subprocess
import sys

import h5py

HERE = os.path.dirname(os.path.abspath(__file__))


def tree(path, opener=h5py.File):
    """{object path: (its attributes, its value, None for a group)} of every object of the
    file ``path``, external links followed (``opener``: h5py.File or a checking opener)."""
    out = {}
    with opener(path) as f:
        def walk(g, prefix):
            out[prefix or "/"] = ({k: g.attrs[k] for k in g.attrs}, None)
            for key in g:
                item = g[key]
                if isinstance(item, h5py.Group):
                    walk(item, f"{prefix}/{key}")
                else:
                    out[f"{prefix}/{key}"] = ({k: item.attrs[k] for k in item.attrs}, item[()])
        walk(f, "")
    return out


def datasets(path):
    """{dataset path: value} of every dataset of ``path``, links followed."""
    return {key: value for key, (_, value) in tree(path).items() if value is not None}


def write_on_root(comm, path, text):
    """Write the text file ``path`` on rank 0; every rank returns ``path`` (collective)."""
    if comm.rank == 0:
        with open(path, "w") as f:
            f.write(text)
    comm.Barrier()
    return path


def run_child(code, *args, wait=True, timeout=300):
    """Run ``python -c code args`` with this folder importable: its CompletedProcess, or
    with ``wait=False`` the running Popen (text pipes)."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        p for p in (HERE, os.environ.get("PYTHONPATH")) if p))
    command = [sys.executable, "-c", code, *map(str, args)]
    if not wait:
        return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=env)
    return subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=env)


# ------------------------------------------------------------ in the child

def die(*args, **kwargs):
    """SIGKILL this process (in place of any function)."""
    os.kill(os.getpid(), signal.SIGKILL)


def die_after(fn):
    """``fn`` that kills the process once it has returned."""
    def wrapped(*args, **kwargs):
        out = fn(*args, **kwargs)
        die()
        return out
    return wrapped


def die_at_copy(n):
    """From now on, kill the process at the ``n``-th call of ``h5py.Group.copy``."""
    copy, calls = h5py.Group.copy, []

    def copying(self, source, dest, *args, **kwargs):
        calls.append(source)
        if len(calls) == n:
            die()
        return copy(self, source, dest, *args, **kwargs)
    h5py.Group.copy = copying
