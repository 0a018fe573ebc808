"""granmpi as a library in a user's script: a stage that raises leaves no PETSc object
alive, so the script ends cleanly whether it catches the InputError or lets it escape;
a warning computed from global values is printed once (by rank 0), a rank-local one by
its rank, named. Each case runs a script of its own under mpirun -n 1 and -n 2."""

import os
import subprocess
import sys

import pytest

ENV = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
           OMP_NUM_THREADS="1")

SCRIPT = """
import sys
from mpi4py import MPI
from granmpi import stages
from granmpi.config import MDConfig, PackConfig
from granmpi.errors import InputError
from granmpi.log import RANK_LOCAL, get_logger

comm, (how, path) = MPI.COMM_WORLD, sys.argv[1:]
log = get_logger(comm)
stages.pack(comm, PackConfig(n=100, seed=1), path, log, force=True)
# stable but inaccurate: a warning from global values
stages.md(comm, path, MDConfig(model="stokes", dt=0.2, steps=20, equil=10,
                               sample_every=10, observe=("energy",)), log, force=True)
log.warning("this rank's own problem", extra=RANK_LOCAL)
# refused once the Hessian, the damping and the observers exist
bad = MDConfig(model="stokes", dt=50.0, steps=20, equil=10, sample_every=10,
               observe=("energy",))
if how == "catch":
    try:
        stages.md(comm, path, bad, log, force=True)
    except InputError as exc:
        caught = exc  # kept alive to the end, with its traceback
        # every rank caught it; one line (two ranks printing at once may share a line)
        ranks = comm.allreduce(1)
        if comm.rank == 0:
            print(f"caught on {ranks} ranks:", exc, flush=True)
else:
    stages.md(comm, path, bad, log, force=True)
"""


@pytest.mark.serial_only
@pytest.mark.parametrize("ranks", [1, 2])
@pytest.mark.parametrize("how", ["catch", "escape"])
def test_a_failing_stage_in_a_script_ends_cleanly(tmp_path, ranks, how):
    script = tmp_path / "user.py"
    script.write_text(SCRIPT)
    cmd = ["mpirun", "--oversubscribe", "-n", str(ranks), sys.executable, str(script), how,
           str(tmp_path / "p.h5")]
    r = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=300)
    out = r.stdout + r.stderr
    assert r.returncode == (0 if how == "catch" else 1), out
    for crash in ("Segmentation", "SEGV", "signal 11", "Caught signal", "PETSC ERROR"):
        assert crash not in out, out
    if how == "catch":
        assert f"caught on {ranks} ranks: dt = 50 is above the stability limit" in r.stdout, out
    else:
        assert "InputError: dt = 50 is above the stability limit" in r.stderr
    # a warning from global values once, by rank 0; a rank-local one by each rank, named
    lines = r.stderr.splitlines()
    assert len([x for x in lines if "but inaccurate" in x]) == 1, r.stderr
    local = sorted(x for x in lines if "this rank's own problem" in x)
    if ranks == 1:
        assert local == ["this rank's own problem"]
    else:
        assert local == ["[0] this rank's own problem", "[1] this rank's own problem"]
