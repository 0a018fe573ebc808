"""README.md's quickstart runs as written, and its links point at files that exist.

The shell blocks of the README's "Quickstart" section are taken from README.md
itself and run with bash, in order, in a fresh folder that sees the
repository's ``.venv``, ``analysis`` and ``jobs`` through symbolic links (so
the commands, written for the repository's root, run unchanged and leave
nothing behind). It spawns ``mpirun`` itself, so it runs only serially.
"""

import os
import re
import subprocess

import h5py
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(ROOT, "README.md")


def section(text, title):
    """The text of the ``## title`` section of a markdown file (up to the next ``## ``)."""
    start = text.index(f"\n## {title}\n")
    end = text.find("\n## ", start + 1)
    return text[start:end if end >= 0 else len(text)]


def shell_blocks(text):
    """The bodies of the ```sh fenced blocks of ``text``, in order."""
    return re.findall(r"^```sh\n(.*?)^```$", text, flags=re.M | re.S)


def test_readme_starts_with_make_demo_and_make_test():
    first = shell_blocks(open(README).read())[0].splitlines()
    assert [line.split()[:2] for line in first] == [["make", "demo"], ["make", "test"]]


def test_readme_is_short_and_its_links_exist():
    text = open(README).read()
    assert len(text.splitlines()) <= 200
    for target in re.findall(r"\]\(([^)#]+)\)", text):
        if "://" in target:
            continue
        assert os.path.exists(os.path.join(ROOT, target)), target


@pytest.mark.serial_only
@pytest.mark.slow
def test_readme_quickstart_runs_as_written(tmp_path):
    blocks = shell_blocks(section(open(README).read(), "Quickstart"))
    assert len(blocks) >= 2 and 5 <= sum(len(b.strip().splitlines()) for b in blocks) <= 8
    for name in (".venv", "analysis", "jobs"):
        os.symlink(os.path.join(ROOT, name), tmp_path / name)
    env = dict(os.environ, OMP_NUM_THREADS="1", OMPI_ALLOW_RUN_AS_ROOT="1",
               OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1", MPLBACKEND="Agg")
    for block in blocks:
        run = subprocess.run(["bash", "-euo", "pipefail", "-c", block], cwd=tmp_path, env=env,
                             capture_output=True, text=True, timeout=600)
        assert run.returncode == 0, f"{block}\n{run.stdout[-3000:]}\n{run.stderr[-3000:]}"
    with h5py.File(tmp_path / "p2000.h5", "r") as f:
        assert "results/normal/md" in f and "results/normal/exact" in f
        assert len(f["modes/eigenvalues"]) == 50 and "eigenvectors" in f["modes"]
    assert (tmp_path / "md.png").stat().st_size > 0
    assert (tmp_path / "figures" / "fig3_collapse.png").exists()
    assert not list(tmp_path.glob("p2000.h5.grp-*"))  # folded by granmpi consolidate


@pytest.mark.serial_only
def test_api_example_runs(tmp_path):
    text = open(os.path.join(ROOT, "docs", "api.md")).read()
    code = re.findall(r"^```python\n(.*?)^```$", text, flags=re.M | re.S)[0]
    (tmp_path / "example.py").write_text(code)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    run = subprocess.run([os.path.join(ROOT, ".venv", "bin", "python"), "example.py"],
                         cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stderr[-3000:]
    assert "normal exact" in run.stdout and "K_l / theory" in run.stdout
