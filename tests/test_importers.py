"""Tests of granmpi.io.importers: reading and writing configuration files."""

import ast
import pathlib

import numpy as np
import pytest

from granmpi.errors import InputError
from granmpi.io.importers import (read_configuration, write_extxyz,
                                  write_lammps_data)

BOX = np.array([10.0, 12.5, 7.25])


def _random_configuration(n=50, box=BOX, seed=0):
    rng = np.random.default_rng(seed)
    return rng.random((n, 3)) * box


def _write(path, text):
    path.write_text(text)
    return path


def _expect_error(path, *words, box=None):
    """read_configuration(path) raises InputError naming the file and words."""
    with pytest.raises(InputError) as info:
        read_configuration(path, box=box)
    message = str(info.value)
    assert pathlib.Path(path).name in message, message
    for word in words:
        assert word.lower() in message.lower(), message
    return message


def _lammps_text(atoms, style_comment="", bounds="0 4 xlo xhi\n0 4 ylo yhi\n"
                 "0 4 zlo zhi\n", natoms=None, extra_header=""):
    natoms = len(atoms.strip().splitlines()) if natoms is None else natoms
    return (f"title line, ignored: 3 atoms\n\n{natoms} atoms\n1 atom types\n"
            f"{bounds}{extra_header}\nAtoms{style_comment}\n\n{atoms}")


ATOMS_3 = "1 1 0.5 0.5 0.5\n2 1 1.5 1.5 1.5\n3 1 2.5 2.5 2.5\n"
XYZ_HEAD = 'Lattice="4 0 0 0 4 0 0 0 4" Properties=species:S:1:pos:R:3\n'


# ------------------------------------------------------------- round trips

@pytest.mark.parametrize("name", ["conf.xyz", "conf.extxyz"])
def test_extxyz_round_trip(tmp_path, name):
    positions = _random_configuration()
    write_extxyz(tmp_path / name, positions, BOX)
    got, box = read_configuration(tmp_path / name)
    assert got.dtype == np.float64 and got.shape == (50, 3)
    np.testing.assert_allclose(got, positions, rtol=0, atol=1e-12)
    np.testing.assert_allclose(box, BOX, rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", ["conf.data", "conf.lmp", "data.conf"])
def test_lammps_round_trip(tmp_path, name):
    positions = _random_configuration(seed=1)
    write_lammps_data(tmp_path / name, positions, BOX)
    got, box = read_configuration(str(tmp_path / name))
    assert box.shape == (3,) and box.dtype == np.float64
    np.testing.assert_allclose(got, positions, rtol=0, atol=1e-12)
    np.testing.assert_allclose(box, BOX, rtol=0, atol=1e-12)


@pytest.mark.parametrize("box_arg, expected", [
    ([10.0, 12.5, 7.25], BOX),
    ((9.0,), np.full(3, 9.0)),
    (9.0, np.full(3, 9.0)),
    ("10, 12.5 7.25", BOX),
])
def test_npy_round_trip(tmp_path, box_arg, expected):
    positions = _random_configuration(seed=2, box=np.full(3, 7.0))
    np.save(tmp_path / "conf.npy", positions)
    got, box = read_configuration(tmp_path / "conf.npy", box=box_arg)
    np.testing.assert_allclose(got, positions, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(box, expected)


def test_npy_integer_array_is_converted(tmp_path):
    np.save(tmp_path / "conf.npy", np.array([[0, 0, 0], [1, 2, 3]]))
    got, _ = read_configuration(tmp_path / "conf.npy", box=[4])
    assert got.dtype == np.float64
    np.testing.assert_array_equal(got, [[0, 0, 0], [1, 2, 3]])


def test_writers_accept_cube_side(tmp_path):
    positions = _random_configuration(n=5, box=np.full(3, 3.0))
    write_extxyz(tmp_path / "c.xyz", positions, 3.0)
    write_lammps_data(tmp_path / "c.data", positions, [3.0])
    for name in ("c.xyz", "c.data"):
        got, box = read_configuration(tmp_path / name)
        np.testing.assert_array_equal(box, [3.0, 3.0, 3.0])
        np.testing.assert_allclose(got, positions, rtol=0, atol=1e-12)


def test_writer_rejects_bad_shape(tmp_path):
    with pytest.raises(InputError, match="shape"):
        write_extxyz(tmp_path / "c.xyz", np.zeros((4, 2)), BOX)
    with pytest.raises(InputError, match="box"):
        write_lammps_data(tmp_path / "c.data", np.zeros((4, 3)), [1, 2])


# ----------------------------------------------------------- LAMMPS details

def test_lammps_full_file_with_other_sections(tmp_path):
    text = """LAMMPS data file # with a comment

4 atoms   # count
2 atom types
0 bonds

-5.0 5.0 xlo xhi
-5.0 5.0 ylo yhi
-5.0 5.0 zlo zhi
0 0 0 xy xz yz

Masses

1 1.0
2 2.0   # heavy

Atoms # atomic

3 2 1.0 2.0 3.0 0 1 -1
1 1 -5.0 -5.0 -5.0 0 0 0   # at the lower corner
4 1 4.5 -4.5 0.0 2 0 0
2 1 0.0 0.0 0.0 0 0 0

Velocities

1 0.1 0.2 0.3
2 0.0 0.0 0.0
3 1.0 1.0 1.0
4 -1.0 -1.0 -1.0

Bond Coeffs

1 1.0 1.0
"""
    got, box = read_configuration(_write(tmp_path / "data.packing", text))
    np.testing.assert_array_equal(box, [10.0, 10.0, 10.0])
    # sorted by id, shifted by -xlo, image flags not applied
    np.testing.assert_allclose(got, [[0, 0, 0], [5, 5, 5], [6, 7, 8],
                                     [9.5, 0.5, 5]], rtol=0, atol=1e-12)


def test_lammps_sphere_style(tmp_path):
    atoms = ("2 1 1.4 1.0 2.0 2.0 2.0 0 0 0\n"
             "1 1 1.0 1.0 0.5 0.5 0.5 0 0 1\n")
    path = _write(tmp_path / "s.data", _lammps_text(atoms, " # sphere"))
    got, box = read_configuration(path)
    np.testing.assert_allclose(got, [[0.5, 0.5, 0.5], [2, 2, 2]])
    np.testing.assert_array_equal(box, [4, 4, 4])


def test_lammps_sphere_without_image_flags(tmp_path):
    atoms = "1 1 1.0 1.0 0.5 0.5 0.5\n2 1 1.0 1.0 3.0 1.0 2.0\n"
    path = _write(tmp_path / "s.lmp", _lammps_text(atoms, " # sphere"))
    got, _ = read_configuration(path)
    np.testing.assert_allclose(got, [[0.5, 0.5, 0.5], [3, 1, 2]])


def test_lammps_wraps_points_on_the_upper_face(tmp_path):
    atoms = "1 1 4.0 0.5 0.5\n2 1 1.0 4.000000001 -0.000000001\n"
    got, box = read_configuration(_write(tmp_path / "w.data",
                                         _lammps_text(atoms)))
    assert np.all(got >= 0) and np.all(got < box)
    np.testing.assert_allclose(got, [[0, 0.5, 0.5], [1, 0, 4]], atol=1e-8)


# --------------------------------------------------------------- XYZ details

def test_extxyz_properties_column_order(tmp_path):
    text = ("3\nProperties=id:I:1:radius:R:1:pos:R:3:species:S:1 "
            "pbc=\"T T T\" Lattice='5 0 0 0 6 0 0 0 7' Time=1.5\n"
            "1 0.5 1.0 2.0 3.0 A\n"
            "2 0.5 4.0 5.0 6.5 B\n"
            "3 0.7 0.0 0.0 0.0 A\n")
    got, box = read_configuration(_write(tmp_path / "p.extxyz", text))
    np.testing.assert_array_equal(box, [5, 6, 7])
    np.testing.assert_allclose(got, [[1, 2, 3], [4, 5, 6.5], [0, 0, 0]])


def test_extxyz_origin_and_unquoted_keys(tmp_path):
    text = ("2\nOrigin=\"-1 -2 -3\" Lattice={2 0 0 0 4 0 0 0 6} flag\n"
            "H -1.0 -2.0 -3.0\n"
            "H 0.5 1.5 2.5\n")
    got, box = read_configuration(_write(tmp_path / "o.xyz", text))
    np.testing.assert_array_equal(box, [2, 4, 6])
    np.testing.assert_allclose(got, [[0, 0, 0], [1.5, 3.5, 5.5]])


def test_extxyz_tiny_off_diagonal_is_accepted(tmp_path):
    text = ("2\nLattice=\"4 1e-14 0 0 4 0 0 0 4\"\n"
            "H 1 1 1\nH 2 2 2\n")
    _, box = read_configuration(_write(tmp_path / "t.xyz", text))
    np.testing.assert_array_equal(box, [4, 4, 4])


def test_extxyz_wraps_within_tolerance(tmp_path):
    text = (f"2\n{XYZ_HEAD}"
            "H 4.000000001 2 -0.000000001\n"
            "H 1 2 3\n")
    got, box = read_configuration(_write(tmp_path / "w.xyz", text))
    assert np.all(got >= 0) and np.all(got < box)
    assert got[0, 0] < 1e-8 and got[0, 2] > 4 - 1e-8


# --------------------------------------------------------------- bad input

def test_missing_file(tmp_path):
    _expect_error(tmp_path / "absent.xyz", "not found")
    _expect_error(tmp_path / "absent.npy", "not found", box=[1])


def test_directory_instead_of_file(tmp_path):
    (tmp_path / "dir.data").mkdir()
    _expect_error(tmp_path / "dir.data", "directory")


def test_not_utf8_text(tmp_path):
    path = tmp_path / "bin.xyz"
    path.write_bytes(b"\xff\xfe\x00binary")
    _expect_error(path, "cannot read")


def test_unknown_extension_lists_supported(tmp_path):
    path = _write(tmp_path / "conf.pdb", "whatever")
    _expect_error(path, "unknown", ".xyz", ".extxyz", ".data", ".lmp",
                  "data.", ".npy")


def test_box_only_for_npy(tmp_path):
    path = tmp_path / "c.xyz"
    write_extxyz(path, _random_configuration(n=3), BOX)
    _expect_error(path, "--box", ".npy", box=BOX)
    lammps = tmp_path / "c.data"
    write_lammps_data(lammps, _random_configuration(n=3), BOX)
    _expect_error(lammps, "--box", ".npy", box=[5.0])


def test_npy_without_box(tmp_path):
    np.save(tmp_path / "c.npy", _random_configuration(n=3))
    _expect_error(tmp_path / "c.npy", "--box")


@pytest.mark.parametrize("box_arg", [[1, 2], [1, -2, 3], [0], ["a"],
                                     [[1, 2, 3]], [np.inf], "1 x 2"])
def test_npy_bad_box(tmp_path, box_arg):
    np.save(tmp_path / "c.npy", np.zeros((3, 3)))
    with pytest.raises(InputError, match="--box"):
        read_configuration(tmp_path / "c.npy", box=box_arg)


@pytest.mark.parametrize("array, word", [
    (np.zeros((4, 2)), "shape"),
    (np.zeros(12), "shape"),
    (np.array([["a", "b", "c"]] * 3), "dtype"),
    (np.zeros((1, 3)), "at least 2"),
    (np.array([[0, 0, 0], [0, np.nan, 0]]), "non-finite"),
    (np.array([[0, 0, 0], [0, 0, 0], [2.5, 0, 0], [3, 0, 0]]), "outside"),
])
def test_npy_bad_content(tmp_path, array, word):
    np.save(tmp_path / "c.npy", array)
    _expect_error(tmp_path / "c.npy", word, box=[2.0])


def test_npy_not_an_array_file(tmp_path):
    path = _write(tmp_path / "c.npy", "1 2 3\n4 5 6\n")
    _expect_error(path, "not a valid .npy", box=[10])


@pytest.mark.parametrize("text, words", [
    ("", ["empty"]),
    ("three\n" + XYZ_HEAD, ["line 1", "integer"]),
    ("3 atoms\n" + XYZ_HEAD, ["line 1"]),
    ("1\n" + XYZ_HEAD + "H 1 1 1\n", ["line 1", "at least 2"]),
    ("2\n", ["line 2", "Lattice"]),
    ("2\nProperties=species:S:1:pos:R:3\nH 1 1 1\nH 2 2 2\n",
     ["line 2", "Lattice"]),
    ('2\nLattice="4 0 0 0 4 0 0 0"\nH 1 1 1\nH 2 2 2\n',
     ["line 2", "9 numbers"]),
    ('2\nLattice="4 0 0 0 4 0 0 0 four"\nH 1 1 1\nH 2 2 2\n',
     ["line 2", "not a number"]),
    ('2\nLattice="4 0 0 1 4 0 0 0 4"\nH 1 1 1\nH 2 2 2\n',
     ["line 2", "triclinic"]),
    ('2\nLattice="4 0 0 0 4 0 0 0 4\nH 1 1 1\nH 2 2 2\n',
     ["line 2", "quotes"]),
    ('2\nLattice="4 0 0 0 inf 0 0 0 4"\nH 1 1 1\nH 2 2 2\n',
     ["line 2", "not finite"]),
    ('2\nLattice="4 0 0 0 -4 0 0 0 4"\nH 1 1 1\nH 2 2 2\n',
     ["not positive", "along y"]),
    ('2\nLattice="4 0 0 0 4 0 0 0 4" Origin="0 0"\nH 1 1 1\nH 2 2 2\n',
     ["line 2", "Origin"]),
    ("3\n" + XYZ_HEAD + "H 1 1 1\nH 2 2 2\n", ["declares 3", "only 2"]),
    ("2\n" + XYZ_HEAD + "H 1 1 1\nH 2 2\n", ["line 4", "columns"]),
    ("2\n" + XYZ_HEAD + "H 1 1 1\nH 2 2 2 0.5\n", ["line 4", "columns"]),
    ("2\n" + XYZ_HEAD + "H 1 1 1\nH 2 y 2\n", ["line 4", "y coordinate"]),
    ("2\n" + XYZ_HEAD + "H 1 1 1\nH 2 2 2\nH 3 3 3\n",
     ["line 5", "single-frame"]),
    ("2\n" + XYZ_HEAD + "H 1 1 1\nH 2 nan 2\n", ["non-finite", "line 4"]),
    ("3\n" + XYZ_HEAD + "H 1 1 1\nH 5 1 1\nH 1 1 -1\n",
     ["2 particle(s) outside", "index 1", "line 4"]),
    ("2\nLattice=\"4 0 0 0 4 0 0 0 4\" Properties=species:S:1:x:R:3\n"
     "H 1 1 1\nH 2 2 2\n", ["line 2", "pos:R:3"]),
    ("2\nLattice=\"4 0 0 0 4 0 0 0 4\" Properties=species:S:1:pos:R\n"
     "H 1 1 1\nH 2 2 2\n", ["line 2", "triples"]),
    ("2\nLattice=\"4 0 0 0 4 0 0 0 4\" Properties=species:S:1:pos:I:3\n"
     "H 1 1 1\nH 2 2 2\n", ["line 2", "pos:R:3"]),
])
def test_extxyz_bad_content(tmp_path, text, words):
    _expect_error(_write(tmp_path / "bad.xyz", text), *words)


def test_extxyz_blank_trailing_lines_are_fine(tmp_path):
    text = "2\n" + XYZ_HEAD + "H 1 1 1\nH 2 2 2\n\n  \n"
    got, _ = read_configuration(_write(tmp_path / "ok.xyz", text))
    assert got.shape == (2, 3)


@pytest.mark.parametrize("text, words", [
    ("", ["empty"]),
    (_lammps_text(ATOMS_3, extra_header="0.5 0 0 xy xz yz\n"),
     ["line 8", "triclinic"]),
    (_lammps_text(ATOMS_3, extra_header="4 0 0 avec\n"), ["triclinic"]),
    (_lammps_text(ATOMS_3, bounds="0 4 xlo xhi\n0 4 ylo yhi\n"),
     ["zlo zhi", "missing"]),
    ("title\n\n0 4 xlo xhi\n0 4 ylo yhi\n0 4 zlo zhi\n\nAtoms\n\n" + ATOMS_3,
     ["atoms", "missing"]),
    (_lammps_text(ATOMS_3, natoms=1), ["line 3", "at least 2"]),
    (_lammps_text(ATOMS_3, natoms=4), ["only 3 atom lines", "line 3"]),
    (_lammps_text(ATOMS_3 + "\nVelocities\n\n1 0 0 0\n", natoms=4),
     ["only 3 atom lines"]),
    (_lammps_text(ATOMS_3, natoms=2), ["line 13", "more atom lines"]),
    (_lammps_text("1 1 0.5 0.5 0.5\n2 1 1.5 1.5\n"),
     ["line 12", "columns", "atomic"]),
    (_lammps_text("1 1 0.5 0.5 0.5\n2 1 1 1 1.5 1.5 1.5\n"),
     ["line 12", "# sphere"]),
    (_lammps_text("1 1 0.5 0.5 0.5\n2 1 1.5 1.5 1.5 0 0\n"),
     ["line 12", "columns"]),
    (_lammps_text("1 1 0.5 0.5 0.5\n2 1 1.5 one 1.5\n"),
     ["line 12", "y coordinate", "'one'"]),
    (_lammps_text("1 1 0.5 0.5 0.5\n2.5 1 1.5 1.5 1.5\n"),
     ["line 12", "atom id"]),
    (_lammps_text("1 1 0.5 0.5 0.5\n2 1 1.5 1.5 1.5 0 0 x\n"),
     ["line 12", "image flag"]),
    (_lammps_text("1 1 d 1 0.5 0.5 0.5\n2 1 1 1 1.5 1.5 1.5\n", " # sphere"),
     ["line 11", "diameter"]),
    (_lammps_text(ATOMS_3, " # full"), ["line 9", "'full'", "not supported"]),
    (_lammps_text("1 1 0.5 0.5 0.5\n1 1 1.5 1.5 1.5\n"),
     ["atom id 1", "twice", "line 12"]),
    (_lammps_text(ATOMS_3).replace("Atoms", "Masses"), ["no 'Atoms'"]),
    (_lammps_text(ATOMS_3) + "\nAtoms\n\n" + ATOMS_3, ["second 'Atoms'"]),
    (_lammps_text(ATOMS_3, bounds="0 4 xlo xhi\n4 0 ylo yhi\n0 4 zlo zhi\n"),
     ["line 6", "not finite and positive"]),
    (_lammps_text(ATOMS_3, bounds="0 4 xlo xhi\n0 inf ylo yhi\n"
                                  "0 4 zlo zhi\n"), ["line 6"]),
    (_lammps_text(ATOMS_3, bounds="0 4 xlo xhi\n0 ylo yhi\n0 4 zlo zhi\n"),
     ["line 6", "2 number"]),
    (_lammps_text("1 1 0.5 0.5 0.5\n2 1 1.5 inf 1.5\n"),
     ["non-finite", "line 12"]),
    (_lammps_text("2 1 0.5 0.5 0.5\n1 1 1.5 4.5 1.5\n3 1 -1 0 0\n"),
     ["2 particle(s) outside", "index 0", "atom id 1", "line 12"]),
])
def test_lammps_bad_content(tmp_path, text, words):
    _expect_error(_write(tmp_path / "bad.data", text), *words)


def test_module_does_not_import_mpi():
    source = pathlib.Path(__file__).parents[1] / "granmpi" / "io" / "importers.py"
    imported = set()
    for node in ast.walk(ast.parse(source.read_text())):
        if isinstance(node, ast.Import):
            imported.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
    assert "numpy" in imported
    assert not imported & {"mpi4py", "petsc4py", "h5py"}
