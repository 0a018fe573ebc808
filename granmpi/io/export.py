"""Viewer files from a granmpi file: XDMF (ParaView, VisIt), extended XYZ (OVITO, ASE), LAMMPS dump.

h5py and numpy only (through ``granmpi.io.schema``); ``granmpi export`` runs it
on rank 0. Per particle it writes the contact count, and from every
``/results/<model>/<method>`` group (or those of ``results``) the averaged
Psi_i (``psi``, and ``psi_current`` of nonlinear runs), the instantaneous Psi_i
and the velocity of the stored steady-state snapshot (``psi_snapshot``,
``velocity_snapshot``), and the displacement field e_l of each requested
mode l (a row of ``/modes/eigenvectors``, as (N, 3)).

XDMF (Xdmf3 XML, ``FILE-stem.xdmf`` beside FILE): the positions and the result
datasets are referenced in place (``FILE.h5:/results/...``), so a viewer reads
them from the HDF5 file, in parallel if it can; what is derived (the
Polyvertex connectivity, the contact counts, a mode reshaped to (N, 3)) is
written into the XML as text. Extended XYZ and the LAMMPS dump copy every
field as text, with the periodic box.

Every field is read and checked before anything is written, and the output
appears by rename: a missing field or mode is an InputError and leaves no
partial file.
"""

import os
from xml.sax.saxutils import escape, quoteattr

import numpy as np

from ..errors import InputError
from .schema import contact_counts, open_result, result_groups

__all__ = ["FORMATS", "PER_PARTICLE", "Field", "collect_fields", "export_file", "default_output"]

FORMATS = {"xdmf": ".xdmf", "extxyz": ".extxyz", "lammps-dump": ".dump"}
# per-particle datasets of a results group -> the name of their field
PER_PARTICLE = (("psi_snapshot", "psi_instantaneous"), ("psi", "psi_average"),
                ("psi_current", "psi_current_average"), ("velocity_snapshot", "velocity"))


class Field:
    """One per-particle field: (N,) or (N, 3) values, and its dataset path when stored whole."""

    def __init__(self, name, values, h5path=None):
        self.name, self.values, self.h5path = name, np.asarray(values), h5path

    @property
    def components(self):
        return 1 if self.values.ndim == 1 else self.values.shape[1]


def default_output(path, fmt):
    return os.path.splitext(path)[0] + FORMATS[fmt]


def collect_fields(f, path, modes=(), results=()):
    """(positions, box, [Field]) of an open granmpi file; InputError for a missing one."""
    positions = f["packing/positions"][()]
    box = f["packing/box"][()]
    n = len(positions)
    fields = [Field("contacts", contact_counts(f))]
    groups = result_groups(f)
    if results:
        have = {f"{model}/{method}": (model, method, g) for model, method, g in groups}
        missing = [r for r in results if r not in have]
        if missing:
            raise InputError(f"{path} has no /results/{missing[0]} (it has: "
                             f"{', '.join(sorted(have)) or 'no results'})")
        groups = [have[r] for r in results]
    for model, method, g in groups:
        for key, label in PER_PARTICLE:
            if key in g and len(g[key].shape) and g[key].shape[0] == n:
                fields.append(Field(f"{model}_{method}_{label}", g[key][()],
                                    f"/results/{model}/{method}/{key}"))
    if modes:
        if "modes/eigenvectors" not in f:
            raise InputError(f"--mode {modes[0]}: {path} has no stored eigenvectors "
                             f"(/modes/eigenvectors): run 'granmpi modes {path} "
                             "--store-vectors' first")
        vectors = f["modes/eigenvectors"]
        for mode in modes:
            if not 0 <= mode < vectors.shape[0]:
                raise InputError(f"--mode {mode}: {path} stores modes 0 to "
                                 f"{vectors.shape[0] - 1}")
            fields.append(Field(f"mode_{mode}", vectors[mode].reshape(n, 3)))
    return positions, box, fields


def export_file(comm, path, fmt, modes=(), results=(), out=None, force=False):
    """Write the viewer file of ``path`` on rank 0; returns its path (collective)."""
    problem, written = None, None
    if comm.Get_rank() == 0:
        try:
            written = _export(path, fmt, modes, results, out, force)
        except InputError as exc:
            problem = str(exc)
    problem, written = comm.bcast((problem, written), root=0)
    if problem:
        raise InputError(problem)
    return written


def _export(path, fmt, modes, results, out, force):
    if fmt not in FORMATS:
        raise InputError(f"--format must be one of {', '.join(FORMATS)}, got {fmt!r}")
    out = out or default_output(path, fmt)
    if os.path.abspath(out) == os.path.abspath(path):
        raise InputError(f"--out {out} is the input file")
    if os.path.exists(out) and not force:
        raise InputError(f"{out} exists; pass --force to overwrite it")
    if not os.path.isdir(os.path.dirname(os.path.abspath(out))):
        raise InputError(f"output folder of {out} does not exist")
    with open_result(path) as f:
        positions, box, fields = collect_fields(f, path, list(modes), list(results))
    writer = {"xdmf": _xdmf, "extxyz": _extxyz, "lammps-dump": _lammps_dump}[fmt]
    text = writer(path, out, positions, box, fields)
    tmp = f"{out}.tmp-{os.getpid()}"
    try:
        with open(tmp, "w") as fh:
            fh.write(text)
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return out


# ------------------------------------------------------------------ XDMF

def _xdmf_number_type(values):
    """The XDMF number type of ``values``: 8-byte integers or floats."""
    if values.dtype.kind in "iub":
        return 'NumberType="Int" Precision="8"'
    return 'NumberType="Float" Precision="8"'


def _xdmf_inline(values, indent):
    """An XDMF DataItem holding ``values`` as text in the XML."""
    dims = " ".join(str(d) for d in values.shape)
    body = _text_rows(values.reshape(len(values), -1), np.int64 if values.dtype.kind in "iub"
                      else np.float64)
    return (f'{indent}<DataItem Dimensions="{dims}" {_xdmf_number_type(values)} Format="XML">\n'
            f"{body}\n{indent}</DataItem>")


def _xdmf_linked(h5file, h5path, values, indent):
    """An XDMF DataItem that points at the dataset ``h5path`` of ``h5file``."""
    dims = " ".join(str(d) for d in values.shape)
    return (f'{indent}<DataItem Dimensions="{dims}" {_xdmf_number_type(values)} Format="HDF">'
            f"{escape(h5file)}:{escape(h5path)}</DataItem>")


def _text_rows(table, dtype):
    """Text rows of a 2-d table; floats with 17 significant digits (round-trip exact)."""
    table = np.asarray(table, dtype=dtype)
    fmt = "%d" if dtype is np.int64 else "%.17g"
    return "\n".join(" ".join(fmt % x for x in row) for row in table)


def _xdmf(path, out, positions, box, fields):
    n = len(positions)
    h5file = os.path.relpath(os.path.abspath(path), os.path.dirname(os.path.abspath(out)))
    ind = "        "
    parts = ['<?xml version="1.0" ?>',
             f"<!-- granmpi export of {escape(os.path.basename(path))}: {n} particles in the "
             f"periodic box {' x '.join('%.17g' % b for b in box)} (lower corner at 0) -->",
             '<Xdmf Version="3.0">', "  <Domain>",
             '    <Grid Name="particles" GridType="Uniform">',
             f'      <Topology TopologyType="Polyvertex" NumberOfElements="{n}" '
             'NodesPerElement="1">',
             _xdmf_inline(np.arange(n, dtype=np.int64).reshape(n, 1), ind),
             "      </Topology>", '      <Geometry GeometryType="XYZ">',
             _xdmf_linked(h5file, "/packing/positions", positions, ind), "      </Geometry>"]
    for field in fields:
        kind = "Scalar" if field.components == 1 else "Vector"
        parts.append(f"      <Attribute Name={quoteattr(field.name)} AttributeType=\"{kind}\" "
                     'Center="Node">')
        if field.h5path is not None:
            parts.append(_xdmf_linked(h5file, field.h5path, field.values, ind))
        else:
            parts.append(_xdmf_inline(field.values, ind))
        parts.append("      </Attribute>")
    parts += ["    </Grid>", "  </Domain>", "</Xdmf>", ""]
    return "\n".join(parts)


# ------------------------------------------------------------------ text formats

def _columns(positions, fields):
    table = [np.asarray(positions, dtype=np.float64)]
    for field in fields:
        table.append(np.asarray(field.values, dtype=np.float64).reshape(len(positions), -1))
    return np.hstack(table)


def _text_table(first, table, fields):
    """Rows of ``first`` (strings) then the table; integer fields printed as integers."""
    kinds = ["f"] * 3
    for field in fields:
        kinds += ["d" if field.values.dtype.kind in "iub" else "f"] * field.components
    fmts = ["%d" if k == "d" else "%.17g" for k in kinds]
    return "\n".join(first[i] + " " + " ".join(fmt % x for fmt, x in zip(fmts, row))
                     for i, row in enumerate(table))


def _extxyz(path, out, positions, box, fields):
    props = ["species:S:1", "pos:R:3"]
    for field in fields:
        kind = "I" if field.values.dtype.kind in "iub" else "R"
        props.append(f"{field.name}:{kind}:{field.components}")
    lattice = " ".join("%.17g" % (box[i] if i == j else 0.0) for i in range(3) for j in range(3))
    header = (f'Lattice="{lattice}" Properties={":".join(props)} pbc="T T T" '
              f'source="{os.path.basename(path)}"')
    n = len(positions)
    body = _text_table(["X"] * n, _columns(positions, fields), fields)
    return f"{n}\n{header}\n{body}\n"


def _lammps_dump(path, out, positions, box, fields):
    n = len(positions)
    names = ["x", "y", "z"]
    for field in fields:
        if field.components == 1:
            names.append(field.name)
        else:
            names += [f"{field.name}_{c}" for c in "xyz"][:field.components]
    head = ["ITEM: TIMESTEP", "0", "ITEM: NUMBER OF ATOMS", str(n), "ITEM: BOX BOUNDS pp pp pp"]
    head += [f"0 {b:.17g}" for b in box]
    head.append("ITEM: ATOMS id type " + " ".join(names))
    body = _text_table([f"{i + 1} 1" for i in range(n)], _columns(positions, fields), fields)
    return "\n".join(head) + "\n" + body + "\n"
