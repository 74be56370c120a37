"""Compile CasADi functions to C shared libraries, cached on disk.

A function is keyed by the SHA-256 of its CasADi serialization (which fixes the model, every
constant baked into the expression graph and the solver options that shape it), the CasADi
version, the compiler's identity, the compiler flags and :data:`CACHE_FORMAT`. The library is
``<cache_dir>/<name>_<key16>.so`` and exports the C symbol ``<name>_<key16>`` (a unique symbol
per library, so two libraries never clash in one process). A second construction, in this or
any other process, finds the file and only loads it (``casadi.external``): no C code is even
generated.

Building and caching are :mod:`fbmpc_gym._compile`'s (shared with the env's C helpers): writes
are atomic, so concurrent processes building the same function at worst compile it twice.
"""

from __future__ import annotations

import ctypes
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import casadi as ca
import numpy as np

from fbmpc_gym._compile import (
    CompilationError,
    build_library,
    cache_directory,
    cache_key,
    check_library_file,
    compiler_identity,
    cpu_identity,
    default_cache_dir,
    find_compiler,
)

__all__ = [
    "BoundFunction",
    "CACHE_FORMAT",
    "CompilationError",
    "CompiledLibrary",
    "compilation_count",
    "compile_function",
    "cpu_identity",
    "default_cache_dir",
    "function_key",
    "work_sizes",
]

CACHE_FORMAT = "fbmpc-codegen-1"
"""Bumped whenever the way libraries are generated or named changes."""

_COMPILATIONS = 0


@dataclass(frozen=True)
class CompiledLibrary:
    """Where a compiled function lives and how it was obtained."""

    path: Path
    """The shared library."""
    symbol: str
    """The exported CasADi function name."""
    key: str
    """Full SHA-256 hex digest the cache is keyed by."""
    from_cache: bool
    """True if the library existed and was only loaded (no code generation, no compilation)."""
    compile_time_s: float
    """Code generation plus compilation wall time in s (0.0 on a cache hit)."""


def compilation_count() -> int:
    """Number of C compilations run by this process (a cache hit does not count)."""
    return _COMPILATIONS


def function_key(fn: ca.Function, *, compiler_id: str, flags: tuple[str, ...], extra_source: str = "") -> str:
    """SHA-256 hex key of a function + CasADi version + compiler + flags + cache format.

    :param fn: the CasADi function (its serialization is hashed).
    :param compiler_id: compiler path and version line (and the CPU for native builds).
    :param flags: compiler flags.
    :param extra_source: hand-written C compiled with it.
    """
    return cache_key(CACHE_FORMAT, ca.__version__, compiler_id, " ".join(flags), extra_source, fn.serialize())


def compile_function(
    fn: ca.Function,
    *,
    name: str,
    cache_dir: str | os.PathLike[str] | None = None,
    optimization_flag: str = "-O1",
    compiler: str = "gcc",
    native_cpu: bool = False,
    extra_source: str = "",
) -> tuple[ca.Function, CompiledLibrary]:
    """Compile ``fn`` (or load it from the cache) and return it as a ``casadi.external``.

    :param fn: the function to compile (SX or MX).
    :param name: C identifier prefix of the exported symbol and file name.
    :param cache_dir: directory of the cache; None -> :func:`default_cache_dir`.
    :param optimization_flag: e.g. ``"-O1"``; passed to the compiler.
    :param compiler: compiler executable name or path (gcc-compatible command line).
    :param native_cpu: add ``-march=native`` (the cache key then includes :func:`cpu_identity`).
        If the compiler rejects it, the library is built without it.
    :param extra_source: hand-written C appended to the generated code (part of the key); every
        ``@SYMBOL@`` in it is replaced by the exported symbol, so it can call the function.
    :return: (the loaded external function, a :class:`CompiledLibrary` record).
    :raises CompilationError: if the compiler is missing or fails, or the library cannot load.
    """
    memo_key = (id(fn), name, None if cache_dir is None else os.fspath(cache_dir), optimization_flag,
                compiler, native_cpu, extra_source)
    loaded = _LOADED.get(memo_key)
    if loaded is not None and loaded[0] is fn:
        return loaded[1], loaded[2]
    external, record = _compile_function(fn, name=name, cache_dir=cache_dir,
                                         optimization_flag=optimization_flag, compiler=compiler,
                                         native_cpu=native_cpu, extra_source=extra_source)
    _LOADED[memo_key] = (fn, external, record)  # fn kept alive, so its id stays its own
    if len(_LOADED) > _LOADED_MAX:
        del _LOADED[next(iter(_LOADED))]
    return external, record


_LOADED: dict[tuple, tuple[ca.Function, ca.Function, CompiledLibrary]] = {}
"""This process's compiled functions, by the function object compiled: an agent model shared
between agents (see ``fbmpc_gym.agents.mpc``) is generated, hashed and loaded once."""
_LOADED_MAX = 64


def _compile_function(fn: ca.Function, *, name: str, cache_dir: str | os.PathLike[str] | None,
                      optimization_flag: str, compiler: str, native_cpu: bool,
                      extra_source: str) -> tuple[ca.Function, CompiledLibrary]:
    global _COMPILATIONS
    compiler_path = find_compiler(compiler)
    flags: tuple[str, ...] = (optimization_flag, "-shared", "-fPIC")
    optional: tuple[str, ...] = ()
    compiler_id = compiler_identity(compiler_path)
    if native_cpu:
        optional = ("-march=native",)
        compiler_id += "|" + cpu_identity(compiler_path)
    key = function_key(fn, compiler_id=compiler_id, flags=flags + optional, extra_source=extra_source)
    symbol = f"{name}_{key[:16]}"
    directory = cache_directory(cache_dir)
    library = directory / f"{symbol}.so"
    if library.is_file():
        check_library_file(library)
        try:
            return ca.external(symbol, str(library)), CompiledLibrary(library, symbol, key, True, 0.0)
        except RuntimeError:
            pass  # a corrupt or foreign file: rebuild it below
    # Rename by wrapping: the symbol carries the key, the wrapped graph is unchanged.
    args = fn.mx_in()
    named = ca.Function(symbol, args, fn.call(args), fn.name_in(), fn.name_out())
    generator = ca.CodeGenerator(f"{symbol}.c", {"with_header": False})
    generator.add(named)
    code = generator.dump() + extra_source.replace("@SYMBOL@", symbol)
    # -march=native is dropped (one retry) by a compiler that rejects it
    elapsed = build_library(code, library, compiler_path, flags, optional)
    _COMPILATIONS += 1
    try:
        loaded = ca.external(symbol, str(library))
    except RuntimeError as exc:
        raise CompilationError(f"compiled {library} but casadi.external could not load it: {exc}") from exc
    return loaded, CompiledLibrary(library, symbol, key, False, elapsed)


def work_sizes(lib: ctypes.CDLL, symbol: str) -> tuple[int, int, int, int]:
    """The sizes (each >= 1) of the argument and result pointer arrays and of the integer and
    real work arrays that the CasADi-generated function ``symbol`` of ``lib`` is called with."""
    sizes = [ctypes.c_longlong() for _ in range(4)]
    getattr(lib, symbol + "_work")(*(ctypes.byref(v) for v in sizes))
    sz_arg, sz_res, sz_iw, sz_w = (max(int(v.value), 1) for v in sizes)
    return sz_arg, sz_res, sz_iw, sz_w


class BoundFunction:
    """A compiled CasADi function bound, once, to float64 arrays: its inputs read from
    ``inputs`` and its one output written to ``output``.

    C code calls it through :attr:`address` with :attr:`arg`, :attr:`res`, :attr:`iw` and
    :attr:`w` (the CasADi calling convention ``f(arg, res, iw, w, 0)``); Python calls the
    instance. Either way it is the same machine code.

    :param function: the CasADi function (one output).
    :param name: C identifier prefix of its library (:func:`compile_function`).
    :param inputs: one C-contiguous float64 array per input, of the input's size.
    :param output: a C-contiguous float64 array of the output's size.
    :param compile_options: ``cache_dir``, ``optimization_flag``, ``compiler``, ``native_cpu``
        of :func:`compile_function`.
    """

    def __init__(self, function: ca.Function, *, name: str, inputs: Sequence[np.ndarray],
                 output: np.ndarray, **compile_options) -> None:
        for k, array in enumerate((*inputs, output)):
            size = function.nnz_in(k) if k < len(inputs) else function.nnz_out(0)
            if not (array.dtype == np.float64 and array.flags.c_contiguous and array.size == size):
                raise ValueError(f"{name}: array {k} must be C-contiguous float64 of size {size}")
        if len(inputs) != function.n_in() or function.n_out() != 1:
            raise ValueError(f"{name}: {function.n_in()} inputs and 1 output expected")
        self.function, self.library = compile_function(function, name=name, **compile_options)
        self._lib = ctypes.CDLL(str(self.library.path))
        symbol = getattr(self._lib, self.library.symbol)
        sz_arg, sz_res, sz_iw, sz_w = work_sizes(self._lib, self.library.symbol)
        self.inputs, self.output = tuple(inputs), output  # kept alive: C holds their addresses
        self.arg = (ctypes.c_void_p * sz_arg)(*(a.ctypes.data for a in inputs))
        self.res = (ctypes.c_void_p * sz_res)(output.ctypes.data)
        self.iw = np.zeros(sz_iw, dtype=np.int64)
        self.w = np.zeros(sz_w)
        self.address: int = ctypes.cast(symbol, ctypes.c_void_p).value
        """The C function's address."""
        symbol.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        symbol.restype = ctypes.c_int
        self._call_args = (self.arg, self.res, self.iw.ctypes.data, self.w.ctypes.data, 0)
        self._symbol = symbol

    def __call__(self) -> np.ndarray:
        """Evaluate from the current contents of the input arrays; returns :attr:`output`."""
        if self._symbol(*self._call_args) != 0:
            raise RuntimeError(f"{self.library.symbol} returned an error")
        return self.output
