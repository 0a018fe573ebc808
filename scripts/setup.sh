#!/usr/bin/env bash
# Idempotent set-up on Debian 12 (as root): the system's PETSc, SLEPc, MPI and
# parallel HDF5 Python packages (and numba, which compiles the packing's inner
# loops), a .venv that sees them, granmpi in editable mode.
# Cluster users with their own PETSc skip this: see README.md.
set -euo pipefail
cd "$(dirname "$0")/.."

DEBS="python3-petsc4py python3-slepc4py python3-mpi4py python3-h5py-mpi openmpi-bin
      python3-numpy python3-scipy python3-matplotlib python3-numba python3-pytest python3-venv
      python3-pygments"
missing=""
for p in $DEBS; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing="$missing $p"
done
if [ -n "$missing" ]; then
  echo "setup: installing Debian packages:$missing"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq $missing >/dev/null
fi

if [ ! -x .venv/bin/python ]; then
  echo "setup: creating .venv (with the system's site packages)"
  /usr/bin/python3 -m venv --system-site-packages .venv
fi

# Debian's petsc4py/slepc4py live under PETSC_DIR/SLEPC_DIR; a .pth file puts
# them on the venv's path without the petsc-dev alternatives links.
site=$(.venv/bin/python -c "import sysconfig; print(sysconfig.get_paths()['purelib'])")
pth="$site/granmpi-debian-petsc.pth"
: > "$pth.new"
for d in /usr/lib/petscdir/petsc*/*-real/lib/python3/dist-packages \
         /usr/lib/slepcdir/slepc*/*-real/lib/python3/dist-packages; do
  [ -d "$d" ] && echo "$d" >> "$pth.new"
done
mv "$pth.new" "$pth"

if ! .venv/bin/python -c "import granmpi" 2>/dev/null || [ pyproject.toml -nt .venv/.granmpi-installed ]; then
  echo "setup: installing granmpi in editable mode"
  # --no-deps: pip must never replace Debian's numpy/scipy/h5py that petsc4py was built with
  .venv/bin/pip install -q --no-deps --no-build-isolation -e .
  touch .venv/.granmpi-installed
fi
# the viewer-format readers the export tests read back with (pure Python, pinned,
# --no-deps so that pip never touches Debian's numpy/scipy/h5py)
VIEWER_READERS="meshio==5.3.5 rich==13.9.4 markdown-it-py==3.0.0 mdurl==0.1.2 ase==3.23.0"
if ! .venv/bin/python -c "import meshio, ase.io; assert meshio.__version__ == '5.3.5' and ase.__version__ == '3.23.0'" 2>/dev/null; then
  echo "setup: installing $VIEWER_READERS"
  .venv/bin/pip install -q --no-deps $VIEWER_READERS
fi
# the linter make test runs first (pinned; --no-deps: a standalone binary in a wheel)
RUFF="ruff==0.8.6"
if [ "$(.venv/bin/ruff --version 2>/dev/null)" != "ruff 0.8.6" ]; then
  echo "setup: installing $RUFF"
  .venv/bin/pip install -q --no-deps $RUFF
fi
.venv/bin/python -c "from petsc4py import PETSc; from slepc4py import SLEPc; import mpi4py, granmpi, h5py; assert h5py.get_config().mpi, 'h5py without MPI'" \
  || { echo "setup: the environment does not import petsc4py/slepc4py/h5py-mpi" >&2; exit 1; }
