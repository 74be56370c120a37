"""The package's C extension modules, built when the package is installed, set up through
ctypes and called once per step through their own Python functions: the plant loop (``fbmpc_gym.envs._step``) and the MPC agents' pre-solve stage
(``fbmpc_gym.agents._presolve``).

A module's structs are declared once, in C, as an X-macro that also emits a layout table
(name, offset, kind of every field); :func:`c_struct` builds the ctypes mirror from that table
and checks it field by field, so the Python side never restates a layout.

No agents or envs import here: it stays a leaf of the package.
"""

from __future__ import annotations

import ctypes
import importlib
import types

__all__ = ["c_struct", "load_extension"]


class _CField(ctypes.Structure):
    """A row of a layout table (``fbmpc_field`` in the C sources)."""

    _fields_ = [("name", ctypes.c_char_p), ("offset", ctypes.c_int64), ("kind", ctypes.c_int64)]


_C_KINDS = {ord("p"): ctypes.c_void_p, ord("i"): ctypes.c_int64, ord("d"): ctypes.c_double}


def c_struct(lib: ctypes.CDLL, symbol: str) -> type[ctypes.Structure]:
    """The ctypes mirror of a C struct, built from the layout table the library exports under
    ``symbol`` (names, kinds and offsets), and checked field by field against it.

    :raises RuntimeError: if ctypes would lay the struct out otherwise.
    """
    fn = getattr(lib, symbol)
    fn.argtypes, fn.restype = [], ctypes.POINTER(_CField)
    table = fn()
    rows = []
    while table[len(rows)].name is not None:
        row = table[len(rows)]
        rows.append((row.name.decode(), _C_KINDS[row.kind], row.offset))
    size = table[len(rows)].offset
    names = frozenset(n for n, _, _ in rows)

    def set_field(self: ctypes.Structure, name: str, value: object) -> None:
        # a field the C side lacks (a stale build) would otherwise become a Python attribute
        if name not in names:
            raise AttributeError(f"{symbol} has no field {name!r}: the C extension is older "
                                 "than its Python side; rebuild it (pip install -e .)")
        ctypes.Structure.__setattr__(self, name, value)

    mirror = type(symbol, (ctypes.Structure,), {"_fields_": [(n, t) for n, t, _ in rows],
                                                "__setattr__": set_field})
    for name, _, offset in rows:
        if getattr(mirror, name).offset != offset:
            raise RuntimeError(f"{symbol}: field {name} at offset {offset} in C but "
                               f"{getattr(mirror, name).offset} in ctypes")
    if ctypes.sizeof(mirror) != size:
        raise RuntimeError(f"{symbol}: {size} bytes in C but {ctypes.sizeof(mirror)} in ctypes")
    return mirror


def missing_message(module: str, source: str, what: str) -> str:
    """The error text for an extension module that is not built: how to build it."""
    return (
        f"{what} {module} is not built. It is a C extension ({source}) compiled when the "
        "package is installed: run `python -m pip install -e .` (or `pip install .`) in the "
        "source tree, which needs a C compiler and the Python headers (Debian/Ubuntu: "
        "`apt-get install gcc python3-dev`)"
    )


def load_extension(module: str, message: str) -> tuple[types.ModuleType, ctypes.CDLL]:
    """The extension module ``module`` (dotted name), and the same file as a ctypes library
    (the very file the import loaded, so both share one copy of its code and data): the
    module's Python functions are the per-step calls, the library's symbols the set-up.

    :raises ImportError: if it is not built (``message``, then the import's own error).
    """
    try:
        loaded = importlib.import_module(module)
    except ImportError as exc:
        raise ImportError(f"{message} ({exc})") from exc
    return loaded, ctypes.CDLL(loaded.__file__)
