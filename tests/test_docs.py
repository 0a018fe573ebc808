"""The generated documentation is current, and it documents every parameter."""

import os
import sys

from granmpi import params

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "scripts"))

import gen_docs as docs  # noqa: E402


def test_make_docs_output_equals_the_committed_files():
    assert docs.stale() == [], "run make docs"


def test_every_parameter_is_in_the_options_reference_or_the_job_keys():
    options = open(os.path.join(ROOT, "docs", "options.md")).read()
    jobs = open(os.path.join(ROOT, "docs", "jobs.md")).read()
    for p in params.SPEC:
        documented = []
        if p.stages and p.flag is not None:
            option = p.option
            documented.append((f"`{option}`" if option.startswith("-")
                               else f"`{option}` (positional)") in options)
        if p.toml:
            section, key = p.toml.split(".")
            documented.append(f"| `[{section}]` | `{key}` |" in jobs)
        assert documented and all(documented), p.name


def test_options_reference_has_every_command():
    text = open(os.path.join(ROOT, "docs", "options.md")).read()
    for command in ("pack", "modes", "md", "sample", "run", "jobs render", "export", "consolidate"):
        assert f"## `granmpi {command}`" in text, command
