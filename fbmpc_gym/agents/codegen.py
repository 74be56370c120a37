"""Compile CasADi functions to C shared libraries, cached on disk.

A function is keyed by the SHA-256 of its CasADi serialization (which fixes the model, every
constant baked into the expression graph and the solver options that shape it), the CasADi
version, the compiler's identity, the compiler flags and :data:`CACHE_FORMAT`. The library is
``<cache_dir>/<name>_<key16>.so`` and exports the C symbol ``<name>_<key16>`` (a unique symbol
per library, so two libraries never clash in one process). A second construction, in this or
any other process, finds the file and only loads it (``casadi.external``): no C code is even
generated.

Writes are atomic (compile to a temporary file in the cache directory, then ``os.replace``), so
concurrent processes building the same function at worst compile it twice.
"""

from __future__ import annotations

import functools
import hashlib
import os
import platform
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import casadi as ca

__all__ = [
    "CACHE_FORMAT",
    "CompilationError",
    "CompiledLibrary",
    "compilation_count",
    "compile_function",
    "default_cache_dir",
    "function_key",
]

CACHE_FORMAT = "fbmpc-codegen-1"
"""Bumped whenever the way libraries are generated or named changes."""

_COMPILATIONS = 0


class CompilationError(RuntimeError):
    """The C compiler is missing or failed; the message carries the compiler's output."""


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


def default_cache_dir() -> Path:
    """``platformdirs.user_cache_dir("fbmpc_gym")`` (e.g. ``~/.cache/fbmpc_gym`` on Linux)."""
    try:
        import platformdirs

        return Path(platformdirs.user_cache_dir("fbmpc_gym"))
    except ImportError:  # pragma: no cover - platformdirs is a dependency
        return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "fbmpc_gym"


@functools.lru_cache(maxsize=8)
def _compiler_identity(compiler_path: str) -> str:
    try:
        out = subprocess.run(
            [compiler_path, "--version"], capture_output=True, text=True, timeout=30, check=False
        )
        return compiler_path + "|" + out.stdout.splitlines()[0] if out.stdout else compiler_path
    except (OSError, subprocess.SubprocessError):
        return compiler_path


@functools.lru_cache(maxsize=8)
def cpu_identity(compiler_path: str) -> str:
    """What ``-march=native`` resolves to on this machine: the compiler's target CPU and the
    CPU's feature flags (from /proc/cpuinfo where it exists).

    Part of the cache key of native builds, so that a cache directory shared between machines
    (a network home) never hands one CPU a library with another CPU's instructions.
    """
    parts = [platform.machine()]
    try:
        out = subprocess.run(
            [compiler_path, "-march=native", "-Q", "--help=target"],
            capture_output=True, text=True, timeout=30, check=False,
        )
        parts += [line.split()[-1] for line in out.stdout.splitlines()
                  if line.strip().startswith(("-march=", "-mtune=")) and len(line.split()) > 1]
    except (OSError, subprocess.SubprocessError):
        pass
    try:
        with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as cpuinfo:
            for line in cpuinfo:
                if line.startswith(("flags", "Features")):
                    parts.append(hashlib.sha256(line.encode()).hexdigest()[:16])
                    break
    except OSError:
        pass
    return "|".join(parts)


def function_key(fn: ca.Function, *, compiler_id: str, flags: tuple[str, ...], extra_source: str = "") -> str:
    """SHA-256 hex key of a function + CasADi version + compiler + flags + cache format.

    :param fn: the CasADi function (its serialization is hashed).
    :param compiler_id: compiler path and version line (and the CPU for native builds).
    :param flags: compiler flags.
    :param extra_source: hand-written C compiled with it.
    """
    h = hashlib.sha256()
    for part in (CACHE_FORMAT, ca.__version__, compiler_id, " ".join(flags), extra_source, fn.serialize()):
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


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
    global _COMPILATIONS
    compiler_path = shutil.which(compiler)
    if compiler_path is None:
        raise CompilationError(f"C compiler {compiler!r} not found on PATH")
    flags: tuple[str, ...] = (optimization_flag, "-shared", "-fPIC")
    compiler_id = _compiler_identity(compiler_path)
    if native_cpu:
        flags += ("-march=native",)
        compiler_id += "|" + cpu_identity(compiler_path)
    key = function_key(fn, compiler_id=compiler_id, flags=flags, extra_source=extra_source)
    symbol = f"{name}_{key[:16]}"
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    library = directory / f"{symbol}.so"
    if library.is_file():
        try:
            return ca.external(symbol, str(library)), CompiledLibrary(library, symbol, key, True, 0.0)
        except RuntimeError:
            pass  # a corrupt or foreign file: rebuild it below
    t0 = time.perf_counter()
    directory.mkdir(parents=True, exist_ok=True)
    # Rename by wrapping: the symbol carries the key, the wrapped graph is unchanged.
    args = fn.mx_in()
    named = ca.Function(symbol, args, fn.call(args), fn.name_in(), fn.name_out())
    generator = ca.CodeGenerator(f"{symbol}.c", {"with_header": False})
    generator.add(named)
    code = generator.dump() + extra_source.replace("@SYMBOL@", symbol)
    with tempfile.TemporaryDirectory(dir=directory, prefix=".build_") as tmp:
        source = Path(tmp) / f"{symbol}.c"
        source.write_text(code)
        output = Path(tmp) / f"{symbol}.so"
        command = [compiler_path, *flags, "-o", str(output), str(source), "-lm"]
        try:
            result = subprocess.run(command, capture_output=True, text=True, check=False)
            if result.returncode != 0 and native_cpu:
                # a compiler without -march=native (or one that cannot probe this CPU)
                command.remove("-march=native")
                result = subprocess.run(command, capture_output=True, text=True, check=False)
        except OSError as exc:
            raise CompilationError(f"could not run {command[0]}: {exc}") from exc
        if result.returncode != 0 or not output.is_file():
            raise CompilationError(
                f"{' '.join(command)} failed with code {result.returncode}:\n{result.stderr[-2000:]}"
            )
        os.replace(output, library)
    _COMPILATIONS += 1
    elapsed = time.perf_counter() - t0
    try:
        loaded = ca.external(symbol, str(library))
    except RuntimeError as exc:
        raise CompilationError(f"compiled {library} but casadi.external could not load it: {exc}") from exc
    return loaded, CompiledLibrary(library, symbol, key, False, elapsed)
