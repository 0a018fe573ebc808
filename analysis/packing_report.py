#!/usr/bin/env python3
"""Print the quality report of granmpi packing files, one block per file.

    python analysis/packing_report.py out/*.h5 [--csv table.csv]

Needs only h5py and numpy (no MPI, no PETSc). Checks each file's schema and
recomputes z from the stored contacts, so a report never trusts a stale
attribute.
"""

import argparse
import csv
import glob
import sys

import h5py

from granmpi.io.schema import MissingGenerationError, check_schema, contact_counts

FIELDS = ("n", "n_initial", "n_rattlers", "phi_final", "z", "pressure",
          "energy_per_particle", "max_force", "q6", "minimization_iterations",
          "minimization_seconds")


def read_report(path):
    """The quality numbers of one packing file as a dict."""
    with h5py.File(path, "r") as f:
        check_schema(f, path, ValueError)  # MissingGenerationError without its generations
        g = f["packing"]
        n = g["positions"].shape[0]
        m = g["contacts"].shape[0]
        row = {k: g.attrs[k].item() if hasattr(g.attrs[k], "item") else g.attrs[k]
               for k in FIELDS if k in g.attrs}
        row.update(path=path, n=n, z_from_contacts=2.0 * m / n, n_ranks=int(f.attrs["n_ranks"]),
                   command=str(f.attrs["command"]))
        counts = contact_counts(f)
        row["min_contacts_found"] = int(counts.min()) if n else 0
    return row


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="+", help="packing files (globs allowed)")
    parser.add_argument("--csv", help="also write the numbers to this CSV file")
    args = parser.parse_args(argv)
    paths = sorted({p for pattern in args.files for p in (glob.glob(pattern) or [pattern])})
    rows, status = [], 0
    for path in paths:
        try:
            row = read_report(path)
        except MissingGenerationError as exc:  # a copy without its generation files
            print(f"packing_report: {exc}", file=sys.stderr)
            status = 2
            continue
        except (OSError, ValueError, KeyError) as exc:
            print(f"{path}: cannot read: {exc}", file=sys.stderr)
            status = max(status, 1)
            continue
        rows.append(row)
        print(f"{path}  ({row['command']}, {row['n_ranks']} ranks)")
        print(f"  N = {row['n']} of {row.get('n_initial')} ({row.get('n_rattlers')} rattlers), "
              f"phi = {row.get('phi_final', float('nan')):.4f}")
        print(f"  z = {row['z_from_contacts']:.4f}, pressure = {row.get('pressure'):.6e}, "
              f"energy/particle = {row.get('energy_per_particle'):.6e}")
        print(f"  largest force = {row.get('max_force'):.3e}, Q6 = {row.get('q6'):.4f}, "
              f"fewest contacts = {row['min_contacts_found']}")
    if args.csv and rows:
        with open(args.csv, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
    return status


if __name__ == "__main__":
    raise SystemExit(main())
