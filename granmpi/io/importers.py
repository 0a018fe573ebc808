"""Read and write particle configurations in orthorhombic periodic boxes.

The one entry point for input is :func:`read_configuration`, which picks the
format from the file name:

``.xyz``, ``.extxyz``
    Extended XYZ.  Line 1 holds the number of atoms N, line 2 is a comment of
    ``key=value`` pairs that must include ``Lattice="a1 a2 a3 b1 b2 b3 c1 c2
    c3"`` (rows are cell vectors; the cell must be diagonal) and may include
    ``Origin="x y z"`` (the lower box corner, default 0) and ``Properties=``
    (column layout, e.g. ``species:S:1:pos:R:3``; without it the columns are
    ``species x y z``).  Then N atom lines.  Only the first frame is
    allowed: anything after the N atom lines is an error.  The ``pbc`` key is
    not read; the box is always taken as periodic.
LAMMPS data (``.data``, ``.lmp``, or a name starting with ``data.``)
    Line 1 is a title and is ignored.  The header must give ``N atoms``,
    ``xlo xhi``, ``ylo yhi`` and ``zlo zhi``; a ``xy xz yz`` line must be all
    zeros.  The ``Atoms`` section is read in style ``atomic`` (``id type x y
    z [ix iy iz]``) or ``sphere`` (``id type diameter density x y z [ix iy
    iz]``), chosen by the comment on its header line (``Atoms # sphere``),
    atomic if there is none.  Atoms are returned sorted by id; image flags
    are checked but not applied.  Every other section is skipped.  Text
    after ``#`` is ignored on every line.
``.npy``
    A real (N, 3) array; the box side lengths must be passed as ``box``
    (the ``--box`` option of the command line).  The lower corner is 0.

A known extension wins over the ``data.`` prefix (``data.xyz`` is XYZ).

Positions come back shifted so that the lower box corner is at the origin
and wrapped into ``[0, L)``: coordinates less than ``tol = 1e-9 * L``
outside the box are wrapped periodically, anything further out is an error.
Every problem raises :class:`~granmpi.errors.InputError` with a message that
names the file and, for text files, the line.  Overlaps are not checked here.

:func:`write_extxyz` and :func:`write_lammps_data` write files this module
reads back exactly (17 significant digits), for tests and benchmarks.
"""

from __future__ import annotations

import os
import re
from contextlib import contextmanager
from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np

from ..errors import InputError

__all__ = ["read_configuration", "write_extxyz", "write_lammps_data"]

_AXES = "xyz"
_SUPPORTED = (".xyz or .extxyz (extended XYZ), .data, .lmp or data.* "
              "(LAMMPS data), .npy (NumPy (N, 3) array, needs --box)")
#: Relative tolerance for coordinates on or just beyond the box faces.
_WRAP_TOL = 1e-9
#: Relative size below which off-diagonal Lattice entries count as zero.
_TILT_TOL = 1e-12
_MIN_PARTICLES = 2

# LAMMPS atom styles: column of x, allowed column counts, column layout.
_LAMMPS_STYLES = {
    "atomic": (2, (5, 8), "id type x y z [ix iy iz]"),
    "sphere": (4, (7, 10), "id type diameter density x y z [ix iy iz]"),
}
_LAMMPS_BOUNDS = {"xlo xhi": 0, "ylo yhi": 1, "zlo zhi": 2}
_LAMMPS_GENERAL_TRICLINIC = ("avec", "bvec", "cvec", "abc origin")


@dataclass
class _Raw:
    """A parsed configuration before shifting, wrapping and range checks."""

    positions: np.ndarray            # (N, 3) coordinates as read
    lo: np.ndarray                   # (3,) lower box corner
    lengths: np.ndarray              # (3,) box side lengths
    box_source: str                  # where the box came from, for messages
    lines: Optional[np.ndarray] = None   # 1-based line of each particle
    ids: Optional[np.ndarray] = None     # LAMMPS atom id of each particle


# ---------------------------------------------------------------- public API

def read_configuration(path, box=None) -> Tuple[np.ndarray, np.ndarray]:
    """Read particle positions and the periodic box from ``path``.

    Parameters
    ----------
    path : str or os.PathLike
        An extended XYZ, LAMMPS data or ``.npy`` file (see the module
        docstring for the formats and how the name selects one).
    box : sequence of 1 or 3 positive floats, or str, optional
        Box side lengths, for ``.npy`` input only (required there).  One
        value means a cube.  A string such as ``"10 10 12"`` is split on
        whitespace and commas.

    Returns
    -------
    positions : numpy.ndarray, float64, shape (N, 3)
        Coordinates relative to the lower box corner, in ``[0, L)``.
    box : numpy.ndarray, float64, shape (3,)
        Side lengths ``L`` of the orthorhombic periodic box.

    Raises
    ------
    InputError
        If the file is missing, unreadable, of unknown type or malformed,
        holds fewer than 2 particles, has a non-finite or non-positive box,
        a triclinic cell, non-finite coordinates or particles outside the
        box; or if ``box`` is missing for ``.npy`` input or given for any
        other format.
    """
    path = os.fspath(path)
    fmt = _detect_format(path)
    if fmt != "npy" and box is not None:
        raise InputError(f"{path}: --box is only for .npy input; this file "
                         "defines its own box, so leave --box out")
    if fmt == "npy":
        raw = _load_npy(path, box)
    elif fmt == "extxyz":
        raw = _parse_extxyz(path, _read_lines(path))
    else:
        raw = _parse_lammps(path, _read_lines(path))
    return _finalize(path, raw)


def write_extxyz(path, positions, box) -> None:
    """Write ``positions`` in the box ``[0, L)`` as an extended XYZ file.

    Every particle gets species ``X``; numbers keep 17 significant digits so
    :func:`read_configuration` gives them back exactly.  Positions are
    written as given, without range checks.
    """
    pos, lengths = _check_output(positions, box)
    lx, ly, lz = (_fmt(v) for v in lengths)
    header = (f"{len(pos)}\n"
              f'Lattice="{lx} 0 0 0 {ly} 0 0 0 {lz}" '
              'Properties=species:S:1:pos:R:3 pbc="T T T"')
    rows = ("X %.17g %.17g %.17g\n" % tuple(p) for p in pos)
    _write_text(path, header + "\n", rows)


def write_lammps_data(path, positions, box) -> None:
    """Write ``positions`` in the box ``[0, L)`` as a LAMMPS data file.

    Atom style ``atomic``, one atom type of mass 1, ids 1..N in the order
    given, 17 significant digits.  Positions are written as given, without
    range checks.
    """
    pos, lengths = _check_output(positions, box)
    bounds = "".join(f"0 {_fmt(length)} {ax}lo {ax}hi\n"
                     for ax, length in zip(_AXES, lengths))
    header = (f"LAMMPS data file written by granmpi\n\n"
              f"{len(pos)} atoms\n1 atom types\n\n{bounds}\n"
              "Masses\n\n1 1\n\nAtoms # atomic\n\n")
    rows = ("%d 1 %.17g %.17g %.17g\n" % (i + 1, *p)
            for i, p in enumerate(pos))
    _write_text(path, header, rows)


# ------------------------------------------------------------ common helpers

def _detect_format(path: str) -> str:
    name = os.path.basename(path).lower()
    ext = os.path.splitext(name)[1]
    if ext in (".xyz", ".extxyz"):
        return "extxyz"
    if ext in (".data", ".lmp"):
        return "lammps"
    if ext == ".npy":
        return "npy"
    if name.startswith("data."):
        return "lammps"
    raise InputError(f"{path}: unknown file type; supported are {_SUPPORTED}")


def _err(path: str, message: str, line: Optional[int] = None) -> InputError:
    """The InputError of ``message`` about ``path`` (and its ``line``)."""
    where = path if line is None else f"{path}, line {line}"
    return InputError(f"{where}: {message}")


@contextmanager
def _reading(path: str):
    """Turn a missing file, a folder or an unreadable file into an InputError naming it."""
    try:
        yield
    except FileNotFoundError:
        raise _err(path, "file not found") from None
    except IsADirectoryError:
        raise _err(path, "is a directory, not a file") from None
    except OSError as exc:
        raise _err(path, f"cannot read: {exc.strerror or exc}") from None


def _read_lines(path: str) -> List[str]:
    """All lines of a text file, without line ends (split on newlines only)."""
    with _reading(path):
        try:
            with open(path, encoding="utf-8") as fh:
                return [line.rstrip("\n") for line in fh]
        except UnicodeDecodeError:
            raise _err(path, "cannot read: not a UTF-8 text file") from None


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _to_float(path: str, line: int, token: str, what: str) -> float:
    try:
        return float(token)
    except ValueError:
        raise _err(path, f"{what} is not a number: {token!r}", line) from None


def _to_int(path: str, line: int, token: str, what: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise _err(path, f"{what} is not an integer: {token!r}",
                   line) from None


def _check_count(path: str, n: int, line: Optional[int] = None) -> None:
    if n < _MIN_PARTICLES:
        raise _err(path, f"found {n} particle(s); at least "
                         f"{_MIN_PARTICLES} are needed", line)


def _coerce_box(box, what: str) -> np.ndarray:
    """Box side lengths from 1 or 3 positive numbers (1 means a cube)."""
    parts = box.replace(",", " ").split() if isinstance(box, str) else box
    usage = f"{what} must be 1 or 3 positive numbers, got {box!r}"
    try:
        arr = np.asarray(parts, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError(usage) from None
    if arr.ndim > 1 or arr.size not in (1, 3):
        raise InputError(usage)
    arr = np.resize(arr.reshape(-1), 3)
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise InputError(usage)
    return arr


def _describe(raw: _Raw, i: int) -> str:
    """How to find particle ``i`` of ``raw`` in its file."""
    text = f"index {i}"
    if raw.ids is not None:
        text += f", atom id {raw.ids[i]}"
    if raw.lines is not None:
        text += f", line {raw.lines[i]}"
    return text


def _finalize(path: str, raw: _Raw) -> Tuple[np.ndarray, np.ndarray]:
    """Check ``raw``, shift its lower corner to 0 and wrap it into [0, L)."""
    pos, lengths = raw.positions, raw.lengths
    _check_count(path, len(pos))
    if not (np.all(np.isfinite(lengths)) and np.all(np.isfinite(raw.lo))):
        raise _err(path, f"box from {raw.box_source} is not finite: "
                         f"lower corner {raw.lo.tolist()}, sides "
                         f"{lengths.tolist()}")
    if np.any(lengths <= 0):
        axis = int(np.argmax(lengths <= 0))
        raise _err(path, f"box side along {_AXES[axis]} from "
                         f"{raw.box_source} is not positive: "
                         f"{lengths[axis]!r}")
    finite = np.isfinite(pos).all(axis=1)
    if not finite.all():
        bad = np.flatnonzero(~finite)
        raise _err(path, f"{len(bad)} particle(s) have non-finite coordinates;"
                         f" first is {_describe(raw, bad[0])}: "
                         f"{pos[bad[0]].tolist()}")
    shifted = pos - raw.lo
    tol = _WRAP_TOL * lengths
    outside = ((shifted < -tol) | (shifted >= lengths + tol)).any(axis=1)
    if outside.any():
        bad = np.flatnonzero(outside)
        ranges = ", ".join(f"{ax} in [{lo!r}, {lo + length!r})" for ax, lo,
                           length in zip(_AXES, raw.lo, lengths))
        raise _err(path, f"{len(bad)} particle(s) outside the box ({ranges},"
                         f" tolerance {_WRAP_TOL:g} * L); first is "
                         f"{_describe(raw, bad[0])} at {pos[bad[0]].tolist()}")
    return _wrap(shifted, lengths), lengths.copy()


def _wrap(shifted: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Map coordinates in [-tol, L + tol) onto [0, L)."""
    out = np.where(shifted >= lengths, shifted - lengths, shifted)
    out = np.where(out < 0, out + lengths, out)
    # -tiny + L can round to L itself; that point is the image of 0.
    out = np.where(out >= lengths, 0.0, out)
    return np.ascontiguousarray(out, dtype=np.float64)


# ------------------------------------------------------------------- .npy

def _load_npy(path: str, box) -> _Raw:
    if box is None:
        raise _err(path, ".npy input carries no box; give its side lengths "
                         "with --box L (cube) or --box Lx Ly Lz")
    lengths = _coerce_box(box, "--box")
    with _reading(path):
        try:
            arr = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise _err(path, f"not a valid .npy file ({exc})") from None
    if not isinstance(arr, np.ndarray):      # an .npz archive named .npy
        arr.close()
        raise _err(path, "not a valid .npy file (it is an .npz archive)")
    if arr.dtype.kind not in "iuf":
        raise _err(path, f"array has dtype {arr.dtype}; expected real numbers")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise _err(path, f"expected an (N, 3) array, got shape {arr.shape}")
    _check_count(path, arr.shape[0])
    return _Raw(positions=arr.astype(np.float64), lo=np.zeros(3),
                lengths=lengths, box_source="--box")


# ----------------------------------------------------------- extended XYZ

_KEY_VALUE = re.compile(r"""
      ([A-Za-z_][\w.:-]*)                          # key
      \s*=\s*
      ("[^"]*" | '[^']*' | \{[^}]*\} | [^\s"'{}]+)  # value
    | (\S+)                                        # anything else
    """, re.VERBOSE)


def _parse_comment(path: str, text: str) -> dict:
    """``key=value`` pairs of an extended XYZ comment line, keys lower-cased.

    Values may be bare or quoted with "", '' or {}; bare words are flags.
    """
    info = {}
    for match in _KEY_VALUE.finditer(text):
        key, value, word = match.groups()
        if word is not None:
            if any(c in word for c in "=\"'{}"):
                raise _err(path, f"cannot parse {word!r} in the comment line "
                                 "(unbalanced quotes?)", 2)
            info[word.lower()] = "T"
            continue
        if value[0] in "\"'{":
            value = value[1:-1]
        info[key.lower()] = value
    return info


def _numbers(path: str, text: str, count: int, key: str) -> np.ndarray:
    fields = text.replace(",", " ").split()
    if len(fields) != count:
        raise _err(path, f"{key} needs {count} numbers, found {len(fields)}: "
                         f"{text!r}", 2)
    return np.array([_to_float(path, 2, f, f"{key} entry") for f in fields])


def _xyz_cell(path: str, info: dict) -> Tuple[np.ndarray, np.ndarray]:
    """Lower corner and side lengths from the Lattice and Origin keys."""
    if "lattice" not in info:
        raise _err(path, 'no Lattice="..." key in the comment line; the '
                         "periodic box is required", 2)
    cell = _numbers(path, info["lattice"], 9, "Lattice").reshape(3, 3)
    if not np.all(np.isfinite(cell)):
        raise _err(path, f"Lattice is not finite: {info['lattice']!r}", 2)
    diag = np.diag(cell).copy()
    scale = np.max(np.abs(diag))
    off = cell - np.diag(diag)
    tilted = (off != 0) & ~(np.abs(off) < _TILT_TOL * scale)
    if tilted.any():
        row, col = np.argwhere(tilted)[0]
        raise _err(path, "triclinic cells are not supported: Lattice row "
                         f"{row + 1}, column {col + 1} is {off[row, col]!r}; "
                         "only diagonal (orthorhombic) cells can be read", 2)
    origin = (_numbers(path, info["origin"], 3, "Origin")
              if "origin" in info else np.zeros(3))
    return origin, diag


def _xyz_columns(path: str, info: dict) -> Tuple[int, int]:
    """Column of x and number of columns, from the Properties key."""
    if "properties" not in info:
        return 1, 4                                 # species x y z
    spec = info["properties"].split(":")
    if len(spec) % 3:
        raise _err(path, "Properties must be name:type:count triples, got "
                         f"{info['properties']!r}", 2)
    column, pos_column = 0, None
    for k in range(0, len(spec), 3):
        name, kind, count_text = spec[k:k + 3]
        count = _to_int(path, 2, count_text, f"Properties count of {name!r}")
        if count < 1 or kind.upper() not in ("S", "R", "I", "L"):
            raise _err(path, f"bad Properties entry {name}:{kind}:{count_text}"
                             " (type must be S, R, I or L, count >= 1)", 2)
        if name.lower() == "pos":
            if kind.upper() != "R" or count != 3:
                raise _err(path, "Properties must describe pos as pos:R:3, "
                                 f"got pos:{kind}:{count_text}", 2)
            pos_column = column
        column += count
    if pos_column is None:
        raise _err(path, "Properties has no pos:R:3 entry", 2)
    return pos_column, column


def _parse_xyz_count(path: str, lines: List[str]) -> int:
    if not lines:
        raise _err(path, "file is empty")
    fields = lines[0].split()
    if len(fields) != 1:
        raise _err(path, "expected the number of atoms alone, got "
                         f"{lines[0]!r}", 1)
    n = _to_int(path, 1, fields[0], "number of atoms")
    _check_count(path, n, 1)
    if len(lines) < 2:
        raise _err(path, "missing comment line 2 with Lattice=\"...\"")
    return n


def _parse_extxyz(path: str, lines: List[str]) -> _Raw:
    n = _parse_xyz_count(path, lines)
    info = _parse_comment(path, lines[1])
    lo, lengths = _xyz_cell(path, info)
    xcol, ncols = _xyz_columns(path, info)
    layout = ("species x y z" if "properties" not in info
              else f"Properties={info['properties']}")
    body = lines[2:2 + n]
    if len(body) < n:
        raise _err(path, f"line 1 declares {n} atoms but only {len(body)} "
                         f"atom lines follow (the file ends at line "
                         f"{len(lines)})")
    positions = np.empty((n, 3))
    for k, text in enumerate(body):
        line = k + 3
        fields = text.split()
        if len(fields) != ncols:
            hint = ("" if "properties" in info else
                    "; describe other layouts with Properties=")
            raise _err(path, f"expected {ncols} columns ({layout}), found "
                             f"{len(fields)}{hint}", line)
        for axis in range(3):
            positions[k, axis] = _to_float(path, line, fields[xcol + axis],
                                           f"{_AXES[axis]} coordinate")
    for line in range(n + 3, len(lines) + 1):
        if lines[line - 1].strip():
            raise _err(path, f"unexpected content after the {n} atoms "
                             "declared on line 1 (only single-frame files "
                             "are supported)", line)
    return _Raw(positions=positions, lo=lo, lengths=lengths,
                box_source="Lattice on line 2",
                lines=np.arange(3, n + 3))


# ------------------------------------------------------------ LAMMPS data

def _split_code(text: str) -> List[str]:
    """Fields of a LAMMPS data line with its ``#`` comment removed."""
    return text.split("#", 1)[0].split()


def _lammps_header(path: str, lines: List[str]) -> Tuple[dict, int]:
    """Parse the header; return its keywords and the index where it ends.

    The header runs from line 2 (line 1 is the title) to the first
    non-blank line that does not start with a number: a section name.
    """
    header = {"bounds": {}}
    index = 1
    while index < len(lines):
        fields = _split_code(lines[index])
        if fields and not _is_number(fields[0]):
            break
        if fields:
            _lammps_header_line(path, index + 1, fields, header)
        index += 1
    if "atoms" not in header:
        raise _err(path, "missing 'N atoms' line in the header")
    for name in _LAMMPS_BOUNDS:
        if name not in header["bounds"]:
            raise _err(path, f"missing '{name}' line in the header")
    return header, index


def _lammps_header_line(path: str, line: int, fields: List[str],
                        header: dict) -> None:
    split = next((k for k, f in enumerate(fields) if not _is_number(f)),
                 len(fields))
    values, keyword = fields[:split], " ".join(fields[split:])
    if not keyword:
        raise _err(path, f"header line has no keyword: {' '.join(fields)!r}",
                   line)
    if keyword in _LAMMPS_GENERAL_TRICLINIC:
        raise _err(path, f"triclinic boxes are not supported ('{keyword}')",
                   line)
    expected = {"atoms": 1, "xy xz yz": 3}.get(keyword)
    if keyword in _LAMMPS_BOUNDS:
        expected = 2
    if expected is None:
        return                       # atom types, bonds, ...: not needed
    if len(values) != expected:
        raise _err(path, f"'{keyword}' needs {expected} number(s) before it, "
                         f"found {len(values)}", line)
    if keyword == "atoms":
        header["atoms"] = (_to_int(path, line, values[0], "number of atoms"),
                           line)
        _check_count(path, header["atoms"][0], line)
        return
    numbers = [_to_float(path, line, v, keyword.split()[0]) for v in values]
    if keyword == "xy xz yz":
        if any(v != 0 for v in numbers):
            raise _err(path, "triclinic boxes are not supported: tilt "
                             f"factors xy xz yz = {numbers}", line)
        return
    lo, hi = numbers
    if not np.isfinite([lo, hi]).all() or not hi > lo:
        raise _err(path, f"box along {keyword[0]} is not finite and positive "
                         f"({keyword} = {lo!r} {hi!r})", line)
    header["bounds"][keyword] = (lo, hi)


def _find_atoms_section(path: str, lines: List[str],
                        start: int) -> Tuple[int, str]:
    """Index of the ``Atoms`` header line and the atom style it names."""
    found = [k for k in range(start, len(lines))
             if _split_code(lines[k]) == ["Atoms"]]
    if not found:
        raise _err(path, "no 'Atoms' section")
    if len(found) > 1:
        raise _err(path, f"a second 'Atoms' section (the first is on line "
                         f"{found[0] + 1})", found[1] + 1)
    index = found[0]
    comment = lines[index].partition("#")[2].split()
    style = comment[0].lower() if comment else "atomic"
    if style not in _LAMMPS_STYLES:
        raise _err(path, f"atom style {style!r} is not supported (use "
                         f"{' or '.join(_LAMMPS_STYLES)})", index + 1)
    return index, style


def _parse_atom_line(path: str, line: int, fields: List[str],
                     style: str) -> Tuple[int, List[float]]:
    xcol, counts, layout = _LAMMPS_STYLES[style]
    if len(fields) not in counts:
        hint = ("" if style != "atomic" or len(fields) not in
                _LAMMPS_STYLES["sphere"][1]
                else "; if these are sphere atoms, write 'Atoms # sphere'")
        raise _err(path, f"expected {counts[0]} or {counts[1]} columns for "
                         f"atom style {style} ({layout}), found "
                         f"{len(fields)}{hint}", line)
    atom_id = _to_int(path, line, fields[0], "atom id")
    for column in range(2, xcol):                  # sphere: diameter, density
        _to_float(path, line, fields[column], layout.split()[column])
    xyz = [_to_float(path, line, fields[xcol + a], f"{_AXES[a]} coordinate")
           for a in range(3)]
    for column in range(xcol + 3, len(fields)):    # image flags
        _to_int(path, line, fields[column], "image flag")
    return atom_id, xyz


def _read_atoms(path: str, lines: List[str], index: int, style: str,
                natoms: int, count_line: int):
    """Atom ids, coordinates and line numbers of the Atoms section."""
    ids = np.empty(natoms, dtype=np.int64)
    positions = np.empty((natoms, 3))
    numbers = np.empty(natoms, dtype=np.int64)
    k, cursor = 0, index + 1
    while k < natoms:
        fields = _split_code(lines[cursor]) if cursor < len(lines) else None
        if fields is None or (fields and not _is_number(fields[0])):
            raise _err(path, f"the Atoms section (line {index + 1}) has only "
                             f"{k} atom lines but line {count_line} declares "
                             f"{natoms} atoms")
        if fields:
            ids[k], positions[k] = _parse_atom_line(path, cursor + 1, fields,
                                                    style)
            numbers[k] = cursor + 1
            k += 1
        cursor += 1
    for after in range(cursor, len(lines)):       # next non-blank line
        fields = _split_code(lines[after])
        if fields and _is_number(fields[0]):
            raise _err(path, "more atom lines than the "
                             f"{natoms} atoms declared on line {count_line}",
                       after + 1)
        if fields:
            break
    return ids, positions, numbers


def _parse_lammps(path: str, lines: List[str]) -> _Raw:
    if not lines:
        raise _err(path, "file is empty")
    header, body = _lammps_header(path, lines)
    natoms, count_line = header["atoms"]
    index, style = _find_atoms_section(path, lines, body)
    ids, positions, numbers = _read_atoms(path, lines, index, style,
                                          natoms, count_line)
    order = np.argsort(ids, kind="stable")
    ids, positions, numbers = ids[order], positions[order], numbers[order]
    repeated = np.flatnonzero(ids[1:] == ids[:-1])
    if repeated.size:
        first = repeated[0]
        raise _err(path, f"atom id {ids[first]} appears twice (lines "
                         f"{numbers[first]} and {numbers[first + 1]})",
                   numbers[first + 1])
    bounds = np.array([header["bounds"][name] for name in _LAMMPS_BOUNDS])
    return _Raw(positions=positions, lo=bounds[:, 0],
                lengths=bounds[:, 1] - bounds[:, 0],
                box_source="the xlo xhi / ylo yhi / zlo zhi lines",
                lines=numbers, ids=ids)


# ---------------------------------------------------------------- writing

def _fmt(value: float) -> str:
    return "%.17g" % value


def _check_output(positions, box) -> Tuple[np.ndarray, np.ndarray]:
    pos = np.asarray(positions, dtype=np.float64)
    if pos.ndim != 2 or pos.shape[1] != 3:
        raise InputError(f"positions must have shape (N, 3), got {pos.shape}")
    return pos, _coerce_box(box, "box")


def _write_text(path, header: str, rows) -> None:
    path = os.fspath(path)
    try:
        with open(path, "w", encoding="utf-8") as fh:
            fh.write(header)
            fh.writelines(rows)
    except OSError as exc:
        raise InputError(f"{path}: cannot write: {exc.strerror or exc}") \
            from None
