"""The generated parts of the documentation, from the code: ``make docs``.

    .venv/bin/python scripts/gen_docs.py           # rewrite every generated file that is stale
    .venv/bin/python scripts/gen_docs.py --check   # list the stale ones, exit 1 if any
                                                   # (a test runs it)

What is generated, and from what:

- ``docs/options.md``: every option of every ``granmpi`` command, from the
  argparse parsers of :func:`granmpi.cli.build_parser` (built from
  :data:`granmpi.params.SPEC`), and the job-file keys without a command-line
  option;
- the table of job-file keys in ``docs/jobs.md`` (:func:`granmpi.params.docs_text`);
- the tables of ``docs/campaign-cost.md`` (``benchmarks/campaign_cost.py`` on
  ``jobs/paper/*.toml`` with :mod:`granmpi.cost`);
- ``jobs/campaign-{slurm,pbs,mpirun}.sh``: what ``granmpi jobs render`` writes for
  the paper's N = 16000 (500 samples, 32 ranks, 24 hours).

No PETSc or MPI import. It lives outside the package because it reads the
command line's parsers, and nothing in granmpi imports the command line.
"""

import argparse
import importlib.util
import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

from granmpi import params  # noqa: E402
OPTIONS = "docs/options.md"
TEMPLATE_JOB = "jobs/paper/N16000.toml"

_OPTIONS_HEAD = """# Options of every command

Generated from `granmpi/params.py` (through the command line's parsers) by
`make docs` (`scripts/gen_docs.py`); a test checks that it is current. Units
are sigma, m and k; defaults are the paper's values. `granmpi COMMAND --help`
prints the same. Single-dash options (`-granmpi_...`, `-log_view`) go to PETSc
and SLEPc ([`usage.md`](usage.md)). Job files set the same parameters by key
([`jobs.md`](jobs.md)); the keys that have no command-line option are listed at
the end.
"""


def _cell(text):
    return " ".join(str(text).split()).replace("|", "\\|")


def _option_rows(parser):
    rows = ["| option | meaning |", "|---|---|"]
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        if action.option_strings:
            name = ", ".join(f"`{o}`" for o in action.option_strings)
            if action.nargs != 0:
                meta = action.metavar or (
                    "{" + ",".join(map(str, action.choices)) + "}" if action.choices
                    else action.dest.upper())
                name += f" `{meta}`"
        else:
            name = f"`{action.metavar or action.dest}` (positional)"
        text = action.help or ""
        if "%(default)" in text:
            text = text % dict(default=action.default)
        rows.append(f"| {name} | {_cell(text)} |")
    return rows


def _subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return action
    return None


def options_page():
    """The text of docs/options.md."""
    from granmpi.cli import build_parser

    out = [_OPTIONS_HEAD]
    top = build_parser()

    def walk(parser, words):
        sub = _subparsers(parser)
        if sub is None:
            out.extend([f"## `granmpi {' '.join(words)}`", "",
                        _cell(parser.description or ""), "", *_option_rows(parser), ""])
            return
        for name, child in sub.choices.items():
            walk(child, words + [name])

    walk(top, [])
    out.extend(["## Job-file keys without a command-line option", "",
                "| key | default | meaning |", "|---|---|---|"])
    for p in params.SPEC:
        if p.toml and p.flag is None or p.toml and not p.stages:
            default = (p.shown if p.toml_default is None
                       else f"`{params.toml_value(p.toml_default)}`")
            out.append(f"| `{p.toml}` | {default} | {_cell(p.help)} |")
    return "\n".join(out) + "\n"


def _campaign_tables(text):
    spec = importlib.util.spec_from_file_location(
        "campaign_cost", os.path.join(ROOT, "benchmarks", "campaign_cost.py"))
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    head, sep, rest = text.partition(module.BEGIN)
    if not sep or module.END not in rest:
        raise ValueError("docs/campaign-cost.md: no generated-table markers")
    return f"{head}{module.BEGIN}\n{module.tables()}\n{module.END}{rest.split(module.END, 1)[1]}"


def _template(scheduler):
    from granmpi.job import load_job, render

    out = f"jobs/campaign-{scheduler}.sh"
    return render(TEMPLATE_JOB, load_job(os.path.join(ROOT, TEMPLATE_JOB)), scheduler, 500, 32,
                  24, out)


def generated():
    """{repo-relative path: the text it should have} for every generated file."""
    def read(path):
        with open(os.path.join(ROOT, path)) as f:
            return f.read()

    files = {OPTIONS: options_page(),
             "docs/jobs.md": params.docs_text(read("docs/jobs.md")),
             "docs/campaign-cost.md": _campaign_tables(read("docs/campaign-cost.md"))}
    for scheduler in ("slurm", "pbs", "mpirun"):
        files[f"jobs/campaign-{scheduler}.sh"] = _template(scheduler)
    return files


def stale():
    """The generated files whose committed text differs from what the code makes."""
    out = []
    for path, text in generated().items():
        full = os.path.join(ROOT, path)
        if not os.path.exists(full) or open(full).read() != text:
            out.append(path)
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(prog="scripts/gen_docs.py", description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="list stale files; change nothing")
    args = ap.parse_args(argv)
    old = stale()
    if args.check:
        for path in old:
            print(f"stale: {path} (run make docs)")
        return 1 if old else 0
    for path, text in generated().items():
        if path in old:
            with open(os.path.join(ROOT, path) + ".tmp", "w") as f:
                f.write(text)
            if path.endswith(".sh"):
                os.chmod(os.path.join(ROOT, path) + ".tmp", 0o755)
            os.replace(os.path.join(ROOT, path) + ".tmp", os.path.join(ROOT, path))
            print(f"rewrote {path}")
    if not old:
        print("every generated file is up to date")
    return 0


if __name__ == "__main__":
    sys.exit(main())
