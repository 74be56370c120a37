"""Loading a trained SB3 run without running code from its files: the pickled entries of
model.zip are rebuilt or refused, and a damaged model.zip is one line before any run."""

from __future__ import annotations

import base64
import json
import pickle
import shutil
import zipfile
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

import fbmpc_gym  # noqa: E402
from fbmpc_gym import cli  # noqa: E402
from fbmpc_gym.agents.rl import load_policy, pretrained_dir  # noqa: E402


class _Payload:
    """Unpickling it creates the file ``marker`` (what a malicious model.zip could do)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _run_copy(tmp_path: Path) -> Path:
    run = tmp_path / "run"
    shutil.copytree(pretrained_dir("ppo_force"), run)
    return run


def _rewrite_data(run: Path, change) -> None:
    """Rewrite the ``data`` member of ``run/model.zip`` through ``change(dict)``."""
    source = run / "model.zip"
    members = {}
    with zipfile.ZipFile(source) as archive:
        for name in archive.namelist():
            members[name] = archive.read(name)
    data = json.loads(members["data"])
    change(data)
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(source, "w") as archive:
        for name, content in members.items():
            archive.writestr(name, content)


def _pickled(marker: Path) -> dict:
    blob = base64.b64encode(pickle.dumps(_Payload(marker))).decode()
    return {":type:": "<class 'tuple'>", ":serialized:": blob}


def test_model_zip_with_an_added_pickle_is_refused_in_one_line(tmp_path, capsys):
    run = _run_copy(tmp_path)
    marker = tmp_path / "payload-ran"
    _rewrite_data(run, lambda data: data.update(evil=_pickled(marker)))
    out = tmp_path / "out"
    code = cli.main(["episode", "--controller", f"ppo:{run}", "--max-steps", "2", "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and not marker.exists() and not out.exists()
    assert err == (f"fbmpc episode: error: path: {run / 'model.zip'} stores the entries ['evil'] "
                   "as pickles, which SB3 would unpickle, running code from the file; pass "
                   "allow_pickle=True (fbmpc --allow-pickle, or FBMPC_ALLOW_PICKLE=1) only for a "
                   "model you trust")


def test_model_zip_pickles_sb3_writes_are_rebuilt_not_unpickled(tmp_path):
    """A payload in place of an entry SB3 always pickles (the policy class) never runs: the
    entries inference needs come from config.yaml and the env."""
    run = _run_copy(tmp_path)
    marker = tmp_path / "payload-ran"
    _rewrite_data(run, lambda data: data["policy_class"].update(_pickled(marker)))
    env = gym.make(fbmpc_gym.ENV_ID, state_variant="force")
    policy = load_policy(run, env)
    assert not marker.exists()
    obs, _ = env.reset(seed=0)
    action, _ = policy.predict(obs)
    assert action.shape == env.action_space.shape and np.all(np.isfinite(action))
    with pytest.raises(Exception):  # noqa: B017 - the opt-in unpickles as SB3 does: a file object
        load_policy(run, env, allow_pickle=True)
    assert marker.exists()


def test_safe_load_acts_like_the_unpickled_model():
    env = gym.make(fbmpc_gym.ENV_ID, state_variant="force")
    safe = load_policy(pretrained_dir("ppo_force"), env)
    trusted = load_policy(pretrained_dir("ppo_force"), env, allow_pickle=True)
    assert safe.model.observation_space == trusted.model.observation_space
    assert safe.model.action_space == trusted.model.action_space
    obs, _ = env.reset(seed=1)
    for _ in range(12):
        action, _ = safe.predict(obs)
        np.testing.assert_array_equal(action, trusted.predict(obs)[0])
        obs, *_ = env.step(action)


@pytest.mark.parametrize("command", [
    ["episode", "--max-steps", "2"],
    ["study", "--pid", "on", "--tilts", "0", "--seeds", "1", "--max-steps", "2", "--workers", "1",
     "--no-progress"],
])
def test_truncated_model_zip_is_one_line_before_any_run(tmp_path, capsys, command):
    run = _run_copy(tmp_path)
    zipped = run / "model.zip"
    zipped.write_bytes(zipped.read_bytes()[:50_000])  # head -c 50000
    option = "--controller" if command[0] == "episode" else "--controllers"
    out = tmp_path / "out"
    assert cli.main([*command, option, f"ppo:{run}", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"fbmpc {command[0]}: error: path: {zipped} is not a readable SB3 "
                          "model.zip (truncated or corrupt")
    assert len(err.splitlines()) == 1 and not out.exists()
