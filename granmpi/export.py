"""Viewer files from a granmpi file: XDMF, extended XYZ, LAMMPS dump (in progress)."""

from .errors import InputError

__all__ = ["export_file"]


def export_file(comm, path, fmt, modes=(), results=(), out=None, force=False):
    raise InputError("granmpi export is not implemented yet")
