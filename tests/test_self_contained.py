"""Every writing command leaves one self-contained file; a copy without its generation
files is a clear error everywhere.

References: the same commands run with --no-consolidate in another folder, their
files read in place through their links (every dataset bitwise); the folder's
listing; the file read from a copy made alone in another folder while the
original folder is moved away (so no absolute link and no name beside the
original can resolve).
"""

import os
import shutil
import signal
import subprocess
import sys

import h5py
import numpy as np
import pytest

from granmpi.cli import main
from granmpi.io.schema import GENERATION_MARK, MissingGenerationError, open_result

from filetools import run_child, tree, write_on_root

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "analysis"))

import aggregate  # noqa: E402
import md_report  # noqa: E402
import packing_report  # noqa: E402


def _datasets(path):
    """({dataset path: value}, {object path: sorted attribute names}) of every object,
    links followed, read with plain h5py."""
    objects = tree(path)
    return ({key: value for key, (_, value) in objects.items() if value is not None},
            {key: sorted(attrs) for key, (attrs, _) in objects.items()})


def _same(a, b):
    (data, attrs), (other, other_attrs) = a, b
    assert attrs == other_attrs
    assert data.keys() == other.keys()
    for key, value in data.items():
        assert value.dtype == other[key].dtype, key
        assert np.array_equal(value, other[key], equal_nan=value.dtype.kind == "f"), key


def _read_alone(path, scratch, name):
    """Copy ``path`` alone into ``scratch/name/``, move the folder of ``path`` away, read
    every dataset of the copy (or the error it raises), move the folder back (rank 0)."""
    folder = os.path.dirname(path)
    alone = os.path.join(scratch, name)
    os.makedirs(alone)
    copy = shutil.copy(path, alone)
    os.rename(folder, folder + ".away")
    try:
        return _datasets(copy)
    finally:
        os.rename(folder + ".away", folder)


def _generations(folder):
    return [n for n in os.listdir(folder) if GENERATION_MARK in n]


STEPS = [
    ("pack", ["pack", "-n", "150", "--seed", "3", "-o", "{f}"]),
    ("modes", ["modes", "{f}", "--nev", "6", "--store-vectors"]),
    ("md", ["md", "{f}", "--model", "stokes", "--steps", "300", "--equil", "0",
            "--sv-every", "100", "--psi-every", "100", "--q-max", "3"]),
    ("sample", ["sample", "{f}", "--model", "normal", "--samples", "4", "--q-max", "3"]),
    ("modes-force", ["modes", "{f}", "--nev", "4", "--store-vectors", "--force"]),
]


def test_every_command_leaves_a_file_that_reads_alone(comm, shared_tmp):
    folded, kept = (os.path.join(shared_tmp, name) for name in ("fold", "keep"))
    scratch = os.path.join(shared_tmp, "elsewhere")
    if comm.rank == 0:
        for folder in (folded, kept, scratch):
            os.makedirs(folder)
    comm.Barrier()
    a, b = os.path.join(folded, "p.h5"), os.path.join(kept, "p.h5")
    for step, args in STEPS:
        assert main([x.format(f=a) for x in args]) == 0
        assert main([x.format(f=b) for x in args] + ["--no-consolidate"]) == 0
        if comm.rank == 0:
            assert os.listdir(folded) == ["p.h5"], step  # no generation, checkpoint, temporary
            assert step == "pack" or _generations(kept), step  # --no-consolidate keeps them
            _same(_read_alone(a, scratch, step), _datasets(b))
        comm.Barrier()
    # a job: one self-contained file at its end, the same datasets as without the fold
    job = write_on_root(comm, os.path.join(shared_tmp, "job.toml"),
                        '[job]\noutput = "j_s{seed}.h5"\n[packing]\nn = 120\n[modes]\nnev = 5\n'
                        '[observe]\nquantities = ["modes", "energy", "sv"]\nq_max = 3.0\n'
                        '[exact]\nmodels = ["stokes"]\nsamples = 3\n')
    assert main(["run", job, "--seed", "1", "--output-dir", folded]) == 0
    assert main(["run", job, "--seed", "1", "--output-dir", kept, "--no-consolidate"]) == 0
    if comm.rank == 0:
        assert sorted(os.listdir(folded)) == ["j_s1.h5", "p.h5"]
        _same(_read_alone(os.path.join(folded, "j_s1.h5"), scratch, "job"),
              _datasets(os.path.join(kept, "j_s1.h5")))
    comm.Barrier()


def _dangling(comm, shared_tmp):
    """(a copy of a file made with --no-consolidate, alone in another folder whose original
    folder has gone, the original's folder) (collective)."""
    kept = os.path.join(shared_tmp, "keep")
    lone = os.path.join(shared_tmp, "lone")
    if comm.rank == 0:
        os.makedirs(kept)
        os.makedirs(lone)
    comm.Barrier()
    path = os.path.join(kept, "p.h5")
    assert main(["pack", "-n", "120", "--seed", "2", "-o", path]) == 0
    assert main(["modes", path, "--nev", "4", "--store-vectors", "--no-consolidate"]) == 0
    copy = os.path.join(lone, "p.h5")
    if comm.rank == 0:
        shutil.copy(path, copy)
        shutil.rmtree(kept)
    comm.Barrier()
    return copy, kept


def _says_what_and_how(text, copy):
    # the packing's datasets are in the one generation file (the modes in the copy itself)
    assert f"{copy}: /packing/box (and 2 more datasets)" in text, text
    assert f"p.h5{GENERATION_MARK}" in text and "missing" in text, text
    assert "granmpi consolidate" in text and "Traceback" not in text, text


def test_a_copy_without_its_generation_files_is_a_clear_error(comm, shared_tmp, capsys):
    copy, _ = _dangling(comm, shared_tmp)
    if comm.rank == 0:
        with pytest.raises(MissingGenerationError) as info:
            open_result(copy)
        _says_what_and_how(str(info.value), copy)
        with h5py.File(copy, "r") as f:  # the reference: plain h5py cannot read it
            with pytest.raises(KeyError):
                f["packing/positions"][()]
    comm.Barrier()
    before = open(copy, "rb").read()
    for args in (["modes", copy, "--nev", "3", "--force"],
                 ["sample", copy, "--model", "stokes", "--samples", "2"],
                 ["md", copy, "--model", "stokes", "--steps", "300", "--equil", "0",
                  "--sv-every", "100", "--psi-every", "100", "--q-max", "3"],
                 ["export", copy, "--format", "extxyz"], ["consolidate", copy]):
        assert main(args) == 2, args
        err = capsys.readouterr().err
        if comm.rank == 0:
            assert f"granmpi {args[0]}: error: {copy}:" in err, err
            _says_what_and_how(err, copy)
        comm.Barrier()
    assert open(copy, "rb").read() == before  # nothing written
    assert sorted(os.listdir(os.path.dirname(copy))) == ["p.h5"]
    if comm.rank == 0:
        summary = os.path.join(shared_tmp, "summary.h5")
        for script, args in ((aggregate, [copy, "-o", summary]), (md_report, [copy]),
                             (packing_report, [copy])):
            assert script.main(args) == 2, script
            _says_what_and_how(capsys.readouterr().err, copy)
        assert not os.path.exists(summary)
    comm.Barrier()


@pytest.mark.serial_only
def test_the_analysis_scripts_exit_2_without_a_traceback(comm, shared_tmp):
    copy, _ = _dangling(comm, shared_tmp)
    for script, extra in (("aggregate.py", ["-o", os.path.join(shared_tmp, "s.h5")]),
                          ("paper_figures.py", ["--out", shared_tmp]), ("md_report.py", []),
                          ("packing_report.py", [])):
        run = subprocess.run([sys.executable, os.path.join(ROOT, "analysis", script), copy,
                              *extra], capture_output=True, text=True, timeout=300)
        assert run.returncode == 2, (script, run.stderr)
        _says_what_and_how(run.stderr, copy)


def test_campaign_report_names_a_result_file_whose_generations_went(comm, shared_tmp, capsys):
    import campaign_report

    job = write_on_root(comm, os.path.join(shared_tmp, "job.toml"),
                        '[job]\noutput = "r_s{seed}.h5"\n[packing]\nn = 100\n'
                        '[observe]\nquantities = ["energy", "sv"]\nq_max = 3.0\n'
                        '[exact]\nmodels = ["stokes"]\nsamples = 3\n')
    assert main(["run", job, "--output-dir", shared_tmp, "--no-consolidate"]) == 0
    if comm.rank == 0:
        path, summary = os.path.join(shared_tmp, "r_s0.h5"), os.path.join(shared_tmp, "s.h5")
        assert aggregate.main([path, "-o", summary]) == 0  # read beside its generations
        assert campaign_report.main([summary]) == 0
        capsys.readouterr()
        for name in _generations(shared_tmp):  # then they go: the summary names the file
            os.remove(os.path.join(shared_tmp, name))
        assert campaign_report.main([summary]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"campaign_report: {path}: /") and "Traceback" not in err, err
        assert "granmpi consolidate" in err and f"r_s0.h5{GENERATION_MARK}" in err, err
    comm.Barrier()


CHILD = r"""
import sys
import granmpi.io.generations as generations
from granmpi.cli import main
from filetools import die, die_at_copy

path, where = sys.argv[1], sys.argv[2]

fold = generations.consolidate  # the copy of the fold at the end of the command

def dying(src, out):
    if where == "mid-copy":  # the second top-level group half copied
        die_at_copy(2)
    elif where == "before-rename":
        generations.os.replace = die
    fold(src, out)
    if where == "after-rename":  # renamed, the generation files not yet removed
        die()

generations.consolidate = dying
main(["sample", path, "--model", "normal", "--samples", "3", "--q-max", "3"])
print("finished")
"""


@pytest.mark.serial_only
@pytest.mark.parametrize("where", ["mid-copy", "before-rename", "after-rename"])
def test_a_kill_during_the_final_fold_leaves_a_complete_file(tmp_path, where):
    start, ref = tmp_path / "start", tmp_path / "ref"
    for folder in (start, ref, tmp_path / "run"):
        folder.mkdir()
    path = str(start / "p.h5")
    assert main(["pack", "-n", "150", "--seed", "5", "-o", path]) == 0
    assert main(["modes", path, "--nev", "5", "--store-vectors"]) == 0
    shutil.copy(path, ref)
    target = shutil.copy(path, tmp_path / "run")
    # the reference: the same command, its file read in place through its links
    assert main(["sample", str(ref / "p.h5"), "--model", "normal", "--samples", "3",
                 "--q-max", "3", "--no-consolidate"]) == 0
    expected = _datasets(str(ref / "p.h5"))
    proc = run_child(CHILD, target, where)
    assert proc.returncode == -signal.SIGKILL, proc.stdout + proc.stderr
    assert "self-contained" not in proc.stdout + proc.stderr  # killed inside the fold
    with open_result(str(target)):  # readable, links and all
        pass
    _same(_datasets(str(target)), expected)  # the command's results, whole
    run = tmp_path / "run"
    assert len(_generations(str(run))) == 1  # nothing removed before the rename finished
    # the next consolidate finishes the job: the temporary and the generation go
    assert main(["consolidate", str(target)]) == 0
    assert os.listdir(run) == ["p.h5"]
    _same(_datasets(str(target)), expected)
