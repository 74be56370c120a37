"""One home per constant: the env id, the state variants, the presets and the env's numbers are
written once and imported elsewhere (docstrings may quote them)."""

from __future__ import annotations

import ast
from pathlib import Path

import fbmpc_gym
from fbmpc_gym import cli, envs
from fbmpc_gym.envs import polishing_env
from fbmpc_gym.evaluation import registry, studies
from fbmpc_gym.training import callbacks, trainer

import fakes

PACKAGE_DIR = Path(fbmpc_gym.__file__).parent
# The files of the evaluation side: they take the env's facts from the env.
CONSUMERS = sorted([*(PACKAGE_DIR / "evaluation").glob("*.py"), *(PACKAGE_DIR / "training").glob("*.py"),
                    PACKAGE_DIR / "cli.py", PACKAGE_DIR / "agents" / "rl.py",
                    PACKAGE_DIR / "__init__.py"])
ENV_NUMBERS = {
    polishing_env.MAX_TILT_DEG: "MAX_TILT_DEG",
    polishing_env.CONTROL_DT: "CONTROL_DT",
    envs.plant_config.SIM_DT: "SIM_DT",
}


def _code_constants(path: Path) -> list[ast.AST]:
    """The constants and tuples of ``path`` outside docstrings."""
    tree = ast.parse(path.read_text())
    docstrings = {
        id(node.body[0].value) for node in ast.walk(tree)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
        and node.body and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    strings = {
        id(n.value) for n in ast.walk(tree)  # attribute docstrings: a bare string statement
        if isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant)
    }
    return [n for n in ast.walk(tree) if isinstance(n, (ast.Constant, ast.Tuple))
            and id(n) not in docstrings | strings]


def _literal_tuple(node: ast.AST) -> tuple | None:
    if isinstance(node, ast.Tuple) and all(isinstance(e, ast.Constant) for e in node.elts):
        return tuple(e.value for e in node.elts)
    return None


def test_the_env_id_and_the_variants_are_written_once_in_the_package():
    ids, variants, presets = [], [], []
    for path in sorted(PACKAGE_DIR.rglob("*.py")):
        for node in _code_constants(path):
            name = str(path.relative_to(PACKAGE_DIR))
            if isinstance(node, ast.Constant) and node.value == fbmpc_gym.ENV_ID:
                ids.append(name)
            if _literal_tuple(node) == envs.STATE_VARIANTS:
                variants.append(name)
            if _literal_tuple(node) == tuple(envs.PRESETS):
                presets.append(name)
    assert ids == ["__init__.py"]
    assert variants == ["envs/polishing_env.py"]
    assert presets == []  # the keys of envs.PRESETS


def test_the_evaluation_side_writes_none_of_the_envs_numbers():
    found = []
    for path in CONSUMERS:
        for node in _code_constants(path):
            if isinstance(node, ast.Constant) and type(node.value) is float and node.value in ENV_NUMBERS:
                found.append(f"{path.name}:{node.lineno} {ENV_NUMBERS[node.value]}")
            if isinstance(node, ast.Constant) and node.value == fbmpc_gym.EPISODE_STEPS and path.name != "__init__.py":
                found.append(f"{path.name}:{node.lineno} EPISODE_STEPS")
    assert found == []


def test_the_imported_constants_are_the_envs_objects():
    assert trainer.ENV_ID is registry.ENV_ID is callbacks.ENV_ID is fbmpc_gym.ENV_ID
    assert trainer.STATE_VARIANTS is registry.STATE_VARIANTS is polishing_env.STATE_VARIANTS
    assert trainer.PRESETS is studies.PRESETS is cli.PRESETS is envs.PRESETS
    assert studies.MAX_TILT_DEG is cli.MAX_TILT_DEG is callbacks.MAX_TILT_DEG is polishing_env.MAX_TILT_DEG
    assert fakes.FakePolishingEnv().dt == polishing_env.CONTROL_DT
