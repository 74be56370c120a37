"""Build of the package's C extensions (the package metadata is in pyproject.toml): the env's
plant loop ``fbmpc_gym.envs._step`` and the MPC agents' pre-solve stage
``fbmpc_gym.agents._presolve``.

The flags keep the arithmetic exactly as written (no reassociation, no fused multiply-add), so
that each matches its numpy oracle (``tests/plant_oracle.py``, ``tests/agents/presolve_oracle.py``)
bit for bit. The loop reads
mjData and mjContact through the headers that ship with the ``mujoco`` wheel of the build
environment (a build requirement in pyproject.toml); at run time the package checks that they
are those of the MuJoCo it loads.
"""

import importlib.util
from pathlib import Path

from setuptools import Extension, setup
from setuptools.command.build_ext import build_ext
from setuptools.errors import CCompilerError, CompileError, ExecError, LinkError, PlatformError

C_FLAGS = ["-std=c11", "-O2", "-fno-fast-math", "-ffp-contract=off"]
"""Flags of both extensions (after Python's own CFLAGS, so that they win)."""

COMPILER_HELP = (
    "fbmpc-gym: building its C extensions (fbmpc_gym/envs/_step.c, the env's plant loop, and "
    "fbmpc_gym/agents/_presolve.c, the MPC agents' pre-solve stage) failed. Installing from source needs a C compiler and the Python "
    "headers: on Debian/Ubuntu `apt-get install gcc python3-dev`, on Fedora `dnf install gcc "
    "python3-devel`, on macOS `xcode-select --install`; or set CC to a working compiler. Then "
    "install again. The compiler said: {error}"
)


MUJOCO_HELP = (
    "fbmpc-gym: building the env's plant loop (fbmpc_gym/envs/_step.c) needs the MuJoCo C "
    "headers of the mujoco Python package (its include/mujoco/mujoco.h), and {problem}. Install "
    "mujoco first (`python -m pip install mujoco`); a build without isolation "
    "(`pip install --no-build-isolation -e .`) then uses the mujoco of the environment."
)


def mujoco_include_dir() -> str:
    """The ``include`` directory of the importable ``mujoco`` package (not imported: only its
    location is looked up)."""
    spec = importlib.util.find_spec("mujoco")
    if spec is None or not spec.submodule_search_locations:
        raise SystemExit(MUJOCO_HELP.format(problem="no mujoco package is installed here"))
    for location in spec.submodule_search_locations:
        include = Path(location) / "include"
        if (include / "mujoco" / "mujoco.h").is_file():
            return str(include)
    raise SystemExit(MUJOCO_HELP.format(
        problem=f"the mujoco package at {list(spec.submodule_search_locations)} has none"))


PLANT_LOOP = "fbmpc_gym.envs._step"
"""The extension that reads MuJoCo's headers."""


class BuildPlantLoop(build_ext):
    """``build_ext`` that names the fix when there is no working C compiler, and gives the plant
    loop MuJoCo's headers."""

    def run(self) -> None:
        try:
            super().run()
        except (CCompilerError, CompileError, ExecError, LinkError, PlatformError) as exc:
            raise SystemExit(COMPILER_HELP.format(error=exc)) from None

    def build_extension(self, ext: Extension) -> None:
        if ext.name == PLANT_LOOP:
            # looked up here, not at import: `setup.py --help` and sdists need no MuJoCo
            ext.include_dirs = [*ext.include_dirs, mujoco_include_dir()]
        try:
            super().build_extension(ext)
        except (CCompilerError, CompileError, ExecError, LinkError, PlatformError) as exc:
            raise SystemExit(COMPILER_HELP.format(error=exc)) from None


setup(
    ext_modules=[
        Extension(PLANT_LOOP, sources=["fbmpc_gym/envs/_step.c"], extra_compile_args=C_FLAGS,
                  include_dirs=["fbmpc_gym"], depends=["fbmpc_gym/_layout.h", "fbmpc_gym/_pyargs.h"]),
        Extension("fbmpc_gym.agents._presolve", sources=["fbmpc_gym/agents/_presolve.c"],
                  extra_compile_args=C_FLAGS, include_dirs=["fbmpc_gym"],
                  depends=["fbmpc_gym/_layout.h", "fbmpc_gym/_pyargs.h"]),
    ],
    cmdclass={"build_ext": BuildPlantLoop},
)
