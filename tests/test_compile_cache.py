"""The compiled-library cache: created user-only, and never loaded from a directory that
another user owns or that others can write to (a library is loaded by file name alone)."""

from __future__ import annotations

import os
import shutil
import stat
import sys
import subprocess

import pytest

from fbmpc_gym import _compile

needs_gcc = pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not available")
posix_only = pytest.mark.skipif(not hasattr(os, "getuid"), reason="POSIX ownership and modes")

_SOURCE = "int fbmpc_cache_probe(void) { return 42; }\n"


@posix_only
def test_new_cache_directory_is_user_only(tmp_path):
    directory = tmp_path / "a" / "cache"
    assert _compile.cache_directory(directory) == directory
    assert stat.S_IMODE(directory.stat().st_mode) == 0o700


@posix_only
def test_default_cache_directory_is_created_user_only(tmp_path):
    """platformdirs puts the default cache under XDG_CACHE_HOME: a fresh one gets mode 0700."""
    code = (
        "import stat; from fbmpc_gym import _compile; d = _compile.cache_directory(); "
        "print(d); print(oct(stat.S_IMODE(d.stat().st_mode)))"
    )
    env = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "xdg")}
    done = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                          timeout=60, check=True)
    path, mode = done.stdout.split()
    assert path.startswith(str(tmp_path / "xdg")) and mode == "0o700"


@needs_gcc
@posix_only
@pytest.mark.parametrize("mode", [0o777, 0o770, 0o702])
def test_library_in_a_directory_others_can_write_is_not_loaded(tmp_path, mode):
    good = tmp_path / "good"
    built = _compile.compile_shared_library(_SOURCE, name="probe", flags=("-O0",), cache_dir=good)
    assert built.library.fbmpc_cache_probe() == 42
    shared = tmp_path / "shared"
    shared.mkdir()
    shutil.copy(built.path, shared / built.path.name)  # the right name, planted by someone
    shared.chmod(mode)
    with pytest.raises(_compile.CompilationError,
                       match=rf"refusing to load .*{shared.name}.*writable by its group or by others"):
        _compile.compile_shared_library(_SOURCE, name="probe", flags=("-O0",), cache_dir=shared)
    assert str(shared / built.path.name) not in _compile._LOADED


@needs_gcc
@posix_only
def test_library_in_another_users_directory_is_not_loaded(tmp_path, monkeypatch):
    built = _compile.compile_shared_library(_SOURCE, name="probe", flags=("-O0",), cache_dir=tmp_path)
    _compile._LOADED.pop(str(built.path), None)
    monkeypatch.setattr(os, "getuid", lambda: tmp_path.stat().st_uid + 1)
    with pytest.raises(_compile.CompilationError, match=r"owned by uid \d+, not by the current user"):
        _compile.compile_shared_library(_SOURCE, name="probe", flags=("-O0",), cache_dir=tmp_path)
    assert str(built.path) not in _compile._LOADED


@posix_only
def test_casadi_cache_uses_the_same_check(tmp_path):
    ca = pytest.importorskip("casadi")
    from fbmpc_gym.agents import codegen

    x = ca.SX.sym("x")
    tmp_path.chmod(0o777)
    with pytest.raises(_compile.CompilationError, match="writable by its group or by others"):
        codegen.compile_function(ca.Function("f", [x], [2 * x]), name="probe", cache_dir=tmp_path)


@needs_gcc
@posix_only
@pytest.mark.parametrize("mode", [0o666, 0o664, 0o646])
def test_library_file_others_can_write_is_not_loaded(tmp_path, mode):
    """The user's own 0700 directory, but a library in it that others can write."""
    cache = tmp_path / "cache"
    built = _compile.compile_shared_library(_SOURCE, name="probe", flags=("-O0",), cache_dir=cache)
    _compile._LOADED.pop(str(built.path), None)
    built.path.chmod(mode)
    with pytest.raises(_compile.CompilationError,
                       match=rf"refusing to load the compiled library {built.path}: it is writable "
                             rf"by its group or by others \(mode {mode:03o}\); delete it"):
        _compile.compile_shared_library(_SOURCE, name="probe", flags=("-O0",), cache_dir=cache)
    assert str(built.path) not in _compile._LOADED


@needs_gcc
@posix_only
def test_library_file_of_another_user_is_not_loaded(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    built = _compile.compile_shared_library(_SOURCE, name="probe", flags=("-O0",), cache_dir=cache)
    _compile._LOADED.pop(str(built.path), None)
    owner = cache.stat().st_uid
    real_stat = type(built.path).stat

    def stat(path, *args, **kwargs):  # the library (not its directory) owned by someone else
        info = real_stat(path, *args, **kwargs)
        if path == built.path:
            return os.stat_result((info.st_mode, info.st_ino, info.st_dev, info.st_nlink,
                                   owner + 1, *tuple(info)[5:]))
        return info

    monkeypatch.setattr(type(built.path), "stat", stat)
    with pytest.raises(_compile.CompilationError,
                       match=rf"refusing to load the compiled library {built.path}: it is owned by "
                             rf"uid {owner + 1}, not by the current user"):
        _compile.compile_shared_library(_SOURCE, name="probe", flags=("-O0",), cache_dir=cache)


@posix_only
def test_casadi_cache_checks_each_library_file(tmp_path):
    ca = pytest.importorskip("casadi")
    from fbmpc_gym.agents import codegen

    x = ca.SX.sym("x")
    _, library = codegen.compile_function(ca.Function("f", [x], [2 * x]), name="probe",
                                          cache_dir=tmp_path, optimization_flag="-O0")
    library.path.chmod(0o666)
    # the same function built again (a new object, so not this process's memo): from the disk
    with pytest.raises(_compile.CompilationError, match="refusing to load the compiled library"):
        codegen.compile_function(ca.Function("f", [x], [2 * x]), name="probe", cache_dir=tmp_path,
                                 optimization_flag="-O0")


@posix_only
@pytest.mark.parametrize("command", [
    ["episode", "--controller", "force", "--max-steps", "50"],
    ["study", "--controllers", "hold,force", "--pid", "on", "--tilts", "0", "--seeds", "1",
     "--max-steps", "50", "--workers", "1", "--no-progress"],
])
def test_cli_refuses_an_unsafe_compile_cache_before_any_run(tmp_path, monkeypatch, capsys, command):
    """No uncompiled solver exists to fall back to: one error naming the directory and the
    fix, exit 2, before --out is made (not a traceback per run, nor a study of failed runs)."""
    from fbmpc_gym import cli

    cache = tmp_path / "xdg" / "fbmpc_gym"
    cache.mkdir(parents=True)
    cache.chmod(0o777)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    out = tmp_path / "out"
    assert cli.main([*command, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"fbmpc {command[0]}: error: compile cache: the MPC controllers ['force'] ")
    assert f"writable by its group or by others (mode 777); make it user-only (chmod 700 {cache})" in err
    assert len(err.splitlines()) == 1 and not out.exists()
