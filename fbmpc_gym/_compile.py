"""Compile a small C source to a shared library, cached on disk (the env's C helpers).

The library is keyed by the SHA-256 of :data:`CACHE_FORMAT`, the compiler's identity (path and
version line), the compiler flags and the source text, and lives at
``<cache_dir>/<name>_<key16>.so`` (``cache_dir`` defaults to the user cache dir, the same one
as :mod:`fbmpc_gym.agents.codegen`). A second request, in this or any other process, only loads
the file. Writes are atomic (compile into a temporary directory inside the cache directory, then
``os.replace``), so concurrent processes building the same library at worst compile it twice.

This follows the scheme of :mod:`fbmpc_gym.agents.codegen` (which compiles CasADi functions);
the few shared lines are duplicated rather than imported, because importing the agents package
from the env would pull in CasADi and the agents' modules for every env user.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = ["CACHE_FORMAT", "CompilationError", "SharedLibrary", "compile_shared_library"]

CACHE_FORMAT = "fbmpc-c-1"
"""Bumped whenever the way libraries are built or named changes."""

_LOADED: dict[str, ctypes.CDLL] = {}


class CompilationError(RuntimeError):
    """The C compiler is missing or failed, or the library cannot be loaded; the message
    carries the compiler's output."""


@dataclass(frozen=True)
class SharedLibrary:
    """A compiled and loaded library and how it was obtained."""

    path: Path
    """The shared library file."""
    library: ctypes.CDLL
    """The loaded library (one handle per path and process)."""
    key: str
    """Full SHA-256 hex digest the cache is keyed by."""
    from_cache: bool
    """True if the file existed and was only loaded (no compilation)."""
    compile_time_s: float
    """Compilation wall time, s (0.0 on a cache hit)."""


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


def _load(path: Path) -> ctypes.CDLL:
    key = str(path)
    lib = _LOADED.get(key)
    if lib is None:
        lib = ctypes.CDLL(key)
        _LOADED[key] = lib
    return lib


def compile_shared_library(
    source: str,
    *,
    name: str,
    flags: tuple[str, ...],
    compiler: str = "gcc",
    cache_dir: str | os.PathLike[str] | None = None,
) -> SharedLibrary:
    """Compile ``source`` (C) to a shared library, or load it from the cache.

    :param source: the C source text.
    :param name: file-name prefix (a C identifier).
    :param flags: compiler flags besides ``-shared -fPIC`` (e.g. optimisation, floating point).
    :param compiler: compiler executable name or path (gcc-compatible command line).
    :param cache_dir: cache directory; None -> :func:`default_cache_dir`.
    :raises CompilationError: if the compiler is missing or fails, or the library cannot load.
    """
    compiler_path = shutil.which(compiler)
    if compiler_path is None:
        raise CompilationError(f"C compiler {compiler!r} not found on PATH")
    all_flags = (*flags, "-shared", "-fPIC")
    h = hashlib.sha256()
    for part in (CACHE_FORMAT, _compiler_identity(compiler_path), " ".join(all_flags), source):
        h.update(part.encode())
        h.update(b"\0")
    key = h.hexdigest()
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    path = directory / f"{name}_{key[:16]}.so"
    if path.is_file():
        try:
            return SharedLibrary(path, _load(path), key, True, 0.0)
        except OSError:
            pass  # a corrupt or foreign file: rebuild it below
    t0 = time.perf_counter()
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=directory, prefix=".build_") as tmp:
            src = Path(tmp) / f"{name}.c"
            src.write_text(source)
            out = Path(tmp) / f"{name}.so"
            command = [compiler_path, *all_flags, "-o", str(out), str(src), "-lm"]
            try:
                result = subprocess.run(command, capture_output=True, text=True, check=False)
            except OSError as exc:
                raise CompilationError(f"could not run {command[0]}: {exc}") from exc
            if result.returncode != 0 or not out.is_file():
                raise CompilationError(
                    f"{' '.join(command)} failed with code {result.returncode}:\n"
                    f"{result.stderr[-2000:]}"
                )
            os.replace(out, path)
    except OSError as exc:  # unwritable cache directory and the like
        raise CompilationError(f"could not build in {directory}: {exc}") from exc
    elapsed = time.perf_counter() - t0
    _LOADED.pop(str(path), None)  # a rebuilt file: load the new one
    try:
        return SharedLibrary(path, _load(path), key, False, elapsed)
    except OSError as exc:
        raise CompilationError(f"compiled {path} but could not load it: {exc}") from exc
