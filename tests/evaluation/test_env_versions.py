"""The env versions in the harness: v1 by default, ``--env-id`` picks v0, every record and
table names its env id, and a study directory or a table holds the runs of one id."""

from __future__ import annotations

import csv
import dataclasses
import json

import pytest

import fbmpc_gym
from fbmpc_gym import cli
from fbmpc_gym.evaluation.registry import ControllerSpec
from fbmpc_gym.evaluation.studies import StudyConfig, run_study
from fbmpc_gym.evaluation.tables import aggregate
from fakes import ZeroTorquePolicy

_SEEN: list[tuple[str, int]] = []


def _version_probe(env):
    _SEEN.append((env.spec.id, env.unwrapped.version))
    return ZeroTorquePolicy(env)


PROBE = {"probe": ControllerSpec("probe", "classical", _version_probe)}


def _config(out_dir, **changes) -> StudyConfig:
    return StudyConfig(out_dir=str(out_dir), controllers=("probe",), pid=(True,), tilts=(0.0,),
                       seeds=(0,), max_steps=5, **changes)


def test_a_study_runs_v1_records_its_env_id_and_keeps_the_versions_apart(tmp_path):
    _SEEN.clear()
    v1 = run_study(_config(tmp_path / "v1"), specs=PROBE, progress=False)
    assert _SEEN == [(fbmpc_gym.ENV_ID, 1)] and fbmpc_gym.ENV_ID.endswith("-v1")
    record = v1.records[0]
    assert record["env_id"] == record["study"]["env_id"] == fbmpc_gym.ENV_ID
    with open(tmp_path / "v1" / "runs.csv") as handle:
        assert [row["env_id"] for row in csv.DictReader(handle)] == [fbmpc_gym.ENV_ID]
    assert f"Env: `{fbmpc_gym.ENV_ID}`" in (tmp_path / "v1" / "table.md").read_text()
    assert json.loads((tmp_path / "v1" / "table.json").read_text())["env_id"] == fbmpc_gym.ENV_ID
    # v0 in the same directory is refused, with the way to resume it
    with pytest.raises(ValueError, match=f"another study.*pass --env-id {fbmpc_gym.ENV_ID}"):
        run_study(_config(tmp_path / "v1", env_id=fbmpc_gym.ENV_ID_V0), specs=PROBE, progress=False)
    v0 = run_study(_config(tmp_path / "v0", env_id=fbmpc_gym.ENV_ID_V0), specs=PROBE, progress=False)
    assert _SEEN[-1] == (fbmpc_gym.ENV_ID_V0, 0)
    assert aggregate(v0.records).env_id == fbmpc_gym.ENV_ID_V0
    with pytest.raises(ValueError, match="come from several envs"):
        aggregate([*v1.records, *v0.records])


def test_the_commands_take_env_id_and_default_to_v1(tmp_path, capsys):
    parser = cli.build_parser()
    for command in (["study", "--out", "x"], ["episode"], ["experiment", "horizon"],
                    ["train", "--out", "x"]):
        assert parser.parse_args(command).env_id == fbmpc_gym.ENV_ID
        assert parser.parse_args([*command, "--env-id", fbmpc_gym.ENV_ID_V0]).env_id == fbmpc_gym.ENV_ID_V0
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["study", "--env-id", "fbmpc_gym/IiwaPolishing-v9", "--out", str(tmp_path)])
    assert exit_info.value.code == 2 and "invalid choice" in capsys.readouterr().err
    out = tmp_path / "episode"
    assert cli.main(["episode", "--controller", "hold", "--tilt", "0", "--max-steps", "3",
                     "--env-id", fbmpc_gym.ENV_ID_V0, "--out", str(out)]) == 0
    record = json.loads(next(out.glob("*.json")).read_text())
    assert record["env_id"] == fbmpc_gym.ENV_ID_V0


def test_training_reads_the_section_of_its_env_id():
    pytest.importorskip("yaml")
    from fbmpc_gym.training.trainer import TrainConfig, load_hyperparams

    assert TrainConfig().env_id == fbmpc_gym.ENV_ID
    sections = [load_hyperparams("ppo", env_id=e) for e in fbmpc_gym.ENV_IDS]
    assert all(s == sections[0] for s in sections)
    config = dataclasses.replace(TrainConfig(), env_id=fbmpc_gym.ENV_ID_V0)
    assert config.env_id == fbmpc_gym.ENV_ID_V0
