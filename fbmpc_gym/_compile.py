"""Compile C source to shared libraries, cached on disk: the one run-time build-and-cache core
of the package (the CasADi-generated solvers of :mod:`fbmpc_gym.agents.codegen`; the env's plant
loop is an extension module built at install time instead).

A library is keyed by the SHA-256 of its parts (:func:`cache_key`: a format tag, the compiler's
identity (path and version line), the flags and the source text, plus whatever else the caller
adds) and lives at ``<cache_dir>/<name>_<key16>.so`` (``cache_dir`` defaults to the user cache
dir). A second request, in this or any other process, only loads the file. Writes are atomic
(compile into a temporary directory inside the cache directory, then ``os.replace``), so
concurrent processes building the same library at worst compile it twice.

Loading a library runs its code, and a library is found by its file name alone, so the cache
directory must be one nobody else can write to: :func:`cache_directory` creates it user-only
(0700) and refuses a directory owned by another user or writable by group or others, and
:func:`check_library_file` refuses such a library file.

No CasADi or agents import here: it stays a leaf of the package.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import platform
import shutil
import stat
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "CACHE_FORMAT",
    "CompilationError",
    "SharedLibrary",
    "build_library",
    "cache_directory",
    "cache_key",
    "check_library_file",
    "compile_shared_library",
    "compiler_identity",
    "cpu_identity",
    "default_cache_dir",
    "find_compiler",
]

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


def cache_directory(cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """The cache directory, created user-only (mode 0700) if missing, and checked to be safe
    to load libraries from.

    A cached library is loaded (and its code run) by file name alone, so anyone who can put a
    file into the directory could run code in our process: the directory must belong to the
    current user and be writable by nobody else.

    :param cache_dir: the directory; None -> :func:`default_cache_dir`.
    :return: the directory.
    :raises CompilationError: if it cannot be created, is owned by another user, or is
        writable by its group or by others (the message names the directory and the fix).
    """
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    try:
        directory.mkdir(mode=0o700, parents=True, exist_ok=True)
        info = directory.stat()
    except OSError as exc:
        raise CompilationError(f"cache_dir: cannot create the cache directory {directory}: {exc}") from exc
    getuid = getattr(os, "getuid", None)  # absent on Windows, where POSIX modes do not apply
    if getuid is None:
        return directory
    if info.st_uid != getuid():
        raise CompilationError(
            f"cache_dir: refusing to load compiled libraries from {directory}: it is owned by "
            f"uid {info.st_uid}, not by the current user (uid {getuid()}); pass a directory of "
            "your own as cache_dir"
        )
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise CompilationError(
            f"cache_dir: refusing to load compiled libraries from {directory}: it is writable by "
            f"its group or by others (mode {stat.S_IMODE(info.st_mode):03o}); make it user-only "
            f"(chmod 700 {directory}) or pass another cache_dir"
        )
    return directory


def check_library_file(path: Path) -> None:
    """Check that the cached library ``path`` is safe to load: owned by the current user and
    writable by nobody else (the directory's check does not cover a file planted in it, or
    one whose mode was changed after it was built).

    :raises CompilationError: naming the file, its owner or mode, and the fix.
    """
    getuid = getattr(os, "getuid", None)
    if getuid is None:  # Windows: POSIX ownership and modes do not apply
        return
    try:
        info = path.stat()
    except OSError as exc:
        raise CompilationError(f"cache_dir: cannot read the cached library {path}: {exc}") from exc
    if info.st_uid != getuid():
        raise CompilationError(
            f"cache_dir: refusing to load the compiled library {path}: it is owned by uid "
            f"{info.st_uid}, not by the current user (uid {getuid()}); delete it (rm {path}) "
            "and it is built again")
    if info.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise CompilationError(
            f"cache_dir: refusing to load the compiled library {path}: it is writable by its "
            f"group or by others (mode {stat.S_IMODE(info.st_mode):03o}); delete it (rm {path}) "
            "and it is built again")


@functools.lru_cache(maxsize=8)
def compiler_identity(compiler_path: str) -> str:
    """The machine, the compiler's path and the first line of its ``--version`` (part of
    every cache key: a home directory shared by x86 and ARM hosts keeps one build of each)."""
    prefix = platform.machine() + "|" + compiler_path
    try:
        out = subprocess.run(
            [compiler_path, "--version"], capture_output=True, text=True, timeout=30, check=False
        )
        return prefix + "|" + out.stdout.splitlines()[0] if out.stdout else prefix
    except (OSError, subprocess.SubprocessError):
        return prefix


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


def cache_key(*parts: str) -> str:
    """SHA-256 hex digest of the parts (each terminated by a NUL byte)."""
    h = hashlib.sha256()
    for part in parts:
        h.update(part.encode())
        h.update(b"\0")
    return h.hexdigest()


def find_compiler(compiler: str) -> str:
    """Full path of ``compiler``. :raises CompilationError: if it is not on PATH."""
    path = shutil.which(compiler)
    if path is None:
        raise CompilationError(f"C compiler {compiler!r} not found on PATH")
    return path


def build_library(
    source: str, path: Path, compiler_path: str, flags: tuple[str, ...], optional_flags: tuple[str, ...] = ()
) -> float:
    """Compile ``source`` into the shared library ``path`` (atomically replaced).

    :param flags: compiler flags (``-shared -fPIC`` included by the caller).
    :param optional_flags: flags also passed, but dropped (one retry) if the compiler fails
        naming them in its error output (``march`` for ``-march=native``), e.g. on a compiler
        that cannot probe the CPU.
    :return: the wall time, s.
    :raises CompilationError: if the compiler fails or the directory is unwritable.
    """
    t0 = time.perf_counter()
    name = path.stem
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=path.parent, prefix=".build_") as tmp:
            src = Path(tmp) / f"{name}.c"
            src.write_text(source)
            out = Path(tmp) / f"{name}.so"
            command = [compiler_path, *flags, *optional_flags, "-o", str(out), str(src), "-lm"]
            try:
                result = subprocess.run(command, capture_output=True, text=True, check=False)
                if result.returncode != 0 and any(
                    flag.lstrip("-").split("=")[0] in result.stderr for flag in optional_flags
                ):
                    # rejected an optional flag (not any other failure, such as running out of
                    # memory, which must not leave a build without it under this key)
                    command = [compiler_path, *flags, "-o", str(out), str(src), "-lm"]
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
        raise CompilationError(f"could not build in {path.parent}: {exc}") from exc
    return time.perf_counter() - t0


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
    :param cache_dir: cache directory; None -> :func:`default_cache_dir` (checked by
        :func:`cache_directory`).
    :raises CompilationError: if the compiler is missing or fails, the library cannot load, or
        the cache directory is not safe to load from.
    """
    compiler_path = find_compiler(compiler)
    all_flags = (*flags, "-shared", "-fPIC")
    key = cache_key(CACHE_FORMAT, compiler_identity(compiler_path), " ".join(all_flags), source)
    directory = cache_directory(cache_dir)
    path = directory / f"{name}_{key[:16]}.so"
    if path.is_file():
        check_library_file(path)
        try:
            return SharedLibrary(path, _load(path), key, True, 0.0)
        except OSError:
            pass  # a corrupt or foreign file: rebuild it below
    elapsed = build_library(source, path, compiler_path, all_flags)
    _LOADED.pop(str(path), None)  # a rebuilt file: load the new one
    try:
        return SharedLibrary(path, _load(path), key, False, elapsed)
    except OSError as exc:
        raise CompilationError(f"compiled {path} but could not load it: {exc}") from exc
