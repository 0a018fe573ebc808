"""The house's import rule (docs/architecture.md): every module of granmpi imports only from
its own layer's package or from lower layers, so there is no import cycle, and the file
readers (granmpi.io.schema, granmpi.post) need neither MPI nor PETSc. Read from the source
with ast, not by importing."""

import ast
import os
import subprocess
import sys

import pytest

ROOT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "granmpi")

# lowest first; a unit may import from units of its own layer only where named in SAME
LAYERS = [
    ["errors", "__version__"],
    ["params"],
    ["config", "log", "kernels"],
    ["parallel", "noise"],
    ["decomposition", "structure", "theory", "lyapunov"],
    ["contacts", "cost"],
    ["operators", "minimize"],
    ["packing"],
    ["io", "post"],
    ["modes", "elastic", "observables", "sampling"],
    ["dynamics"],
    ["reduced"],
    ["exact"],
    ["stages"],
    ["job"],
    ["cli"],
    ["__main__"],
]
SAME = {("post", "io")}  # post reads files through io.schema's walker
LAYER = {unit: i for i, units in enumerate(LAYERS) for unit in units}


def imports():
    """(importing unit, imported unit, file) for every granmpi import in the package."""
    found = []
    for folder, _, files in os.walk(ROOT):
        for name in files:
            if not name.endswith(".py"):
                continue
            path = os.path.join(folder, name)
            parts = os.path.relpath(path, ROOT)[:-3].split(os.sep)
            package = parts[:-1] if parts[-1] == "__init__" else parts[:-1]
            unit = parts[0] if parts[0] != "__init__" else None
            for node in ast.walk(ast.parse(open(path).read())):
                if not isinstance(node, ast.ImportFrom):
                    continue
                if node.level:
                    base = package[:len(package) - node.level + 1]
                    target = base + [m for m in (node.module or "").split(".") if m]
                    names = [target[0]] if target else [a.name for a in node.names]
                elif node.module and node.module.split(".")[0] == "granmpi":
                    names = node.module.split(".")[1:2] or [a.name for a in node.names]
                else:
                    continue
                found += [(unit, t, os.path.relpath(path, ROOT)) for t in names if t != unit]
    return found


def test_every_unit_has_a_layer():
    units = {u for u, _, _ in imports() if u} | {t for _, t, _ in imports()}
    assert units - set(LAYER) == set(), "add these to LAYERS and docs/architecture.md"
    # and the layer table names nothing that is gone
    present = {n[:-3] if n.endswith(".py") else n for n in os.listdir(ROOT)
               if n.endswith(".py") or os.path.isdir(os.path.join(ROOT, n, ""))}
    assert set(LAYER) - present - {"__version__"} == set()


def test_imports_go_downwards_only():
    upward = [(f, u, t) for u, t, f in imports() if u is not None
              and LAYER[t] >= LAYER[u] and (u, t) not in SAME]
    assert upward == [], "imports at or above the importer's layer: " + repr(upward)


@pytest.mark.serial_only
def test_the_readers_need_neither_mpi_nor_petsc():
    code = ("import sys\nimport granmpi.io.schema, granmpi.post, granmpi.theory\n"
            "bad = [m for m in ('mpi4py', 'petsc4py', 'slepc4py') if m in sys.modules]\n"
            "assert not bad, bad\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
