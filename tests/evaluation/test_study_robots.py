"""Studies across robots: the robot as a grid dimension (RunKey, store, tables), records saved
before it existed read as the iiwa's, and a CLI mini-study on two arms."""

import json

import pytest

from fbmpc_gym import cli
from fbmpc_gym.evaluation.store import RunKey, read_records
from fbmpc_gym.evaluation.studies import StudyConfig
from fbmpc_gym.evaluation.tables import aggregate


def _record(controller="force", pid=True, tilt=0.0, seed=0, robot=None, e_force=2.0):
    record = {"controller": controller, "pid": pid, "tilt_deg": tilt, "seed": seed,
              "status": "ok", "reason": None,
              "metrics": {"position_mae_mm": 1.0, "force_mae_n": e_force, "force_max_n": 60.0,
                          "break_pct": 0.0, "torque_mae_nm": 0.5, "n_samples": 10}}
    if robot is not None:
        record["robot"] = robot
    return record


def test_a_record_without_robot_is_the_iiwa_with_its_old_file_name():
    legacy = _record()
    key = RunKey.from_record(legacy)
    assert key.robot == "iiwa14"
    assert key.stem == "force_pid-on_tilt+0.0_seed000"
    assert key == RunKey("force", True, 0.0, 0)
    other = RunKey("force", True, 0.0, 0, "ur5")
    assert other.stem == "ur5_force_pid-on_tilt+0.0_seed000"
    assert other.label() == "ur5 force pid-on +0° s0"
    assert RunKey.from_record(other.as_dict()) == other


def test_legacy_iiwa_tables_are_unchanged(tmp_path):
    legacy = [_record(seed=s, e_force=1.0 + s) for s in range(3)]
    tagged = [{**r, "robot": "iiwa14"} for r in legacy]
    assert aggregate(legacy).to_markdown() == aggregate(tagged).to_markdown()
    assert "Table III" in aggregate(legacy).to_markdown()
    assert "Across robots" not in aggregate(legacy).to_markdown()
    # the store reads a record file without robot
    runs = tmp_path / "runs"
    runs.mkdir()
    (runs / "force_pid-on_tilt+0.0_seed000.json").write_text(json.dumps(legacy[0]))
    records, skipped = read_records(tmp_path)
    assert skipped == [] and len(records) == 1


def test_tables_group_by_robot():
    records = [_record(robot="ur5", e_force=3.0), _record(robot="ur5", seed=1, e_force=5.0),
               _record(e_force=1.0), _record(robot="ur5", pid=False, e_force=9.0)]
    table = aggregate(records)
    assert table.robots == ["ur5", "iiwa14"]
    ur5 = table.group("force", True, "ur5")
    assert ur5.n_ok == 2 and ur5.metrics["force_mae_n"].mean == pytest.approx(4.0)
    assert table.group("force", True).metrics["force_mae_n"].mean == pytest.approx(1.0)
    delta = [d for d in table.deltas if d.metric == "force_mae_n"]
    assert [(d.robot, d.mean) for d in delta] == [("ur5", pytest.approx(5.0))]
    markdown = table.to_markdown()
    assert "| ur5 | force | on | 1.00 ± 0.00 | 4.00 ± 1.00 | 60.00 | 0.00 |" in markdown
    assert "| iiwa14 | force | on |" in markdown
    assert {row["robot"] for row in table.rows()} == {"ur5", "iiwa14"}


def test_config_robots_dimension_and_errors():
    config = StudyConfig(out_dir="x", robots=("panda", "ur5"), controllers=("force",),
                         pid=(True,), tilts=(0.0, 6.0), seeds=(0,))
    assert config.n_runs == 4
    assert [k.robot for k in config.keys()] == ["panda", "panda", "ur5", "ur5"]
    assert StudyConfig.parse_robots("panda, ur3") == ("panda", "ur3")
    with pytest.raises(ValueError, match=r"--robots must be one of \('iiwa14', 'panda'.*'ur4'"):
        StudyConfig.parse_robots("panda,ur4")
    with pytest.raises(ValueError, match="robots must not repeat"):
        StudyConfig(out_dir="x", robots=("ur5", "ur5"))
    with pytest.raises(ValueError, match="robots must be one of"):
        StudyConfig(out_dir="x", robots=("drake",))


def test_cli_study_on_two_robots(tmp_path, capsys):
    out = tmp_path / "arms"
    assert cli.main(["study", "--robots", "ur5,iiwa14", "--controllers", "impedance",
                     "--pid", "on", "--tilts", "0", "--seeds", "1", "--max-steps", "1600",
                     "--workers", "1", "--no-progress", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "--robots ur5,iiwa14" in text and "| ur5 | impedance | on |" in text
    records = {r["robot"]: r for r in read_records(out)[0]}
    assert set(records) == {"ur5", "iiwa14"}
    assert all(r["status"] == "ok" for r in records.values())
    assert (out / "runs" / "ur5_impedance_pid-on_tilt+0.0_seed000.json").is_file()
    assert (out / "runs" / "impedance_pid-on_tilt+0.0_seed000.json").is_file()
    assert "robot" in (out / "runs.csv").read_text().splitlines()[0]
    assert cli.main(["study", "--robots", "ur4", "--out", str(tmp_path / "x")]) == 2
    assert "--robots must be one of" in capsys.readouterr().err
    assert cli.main(["episode", "--robot", "drake", "--out", str(tmp_path / "y")]) == 2
    assert "--robot must be one of" in capsys.readouterr().err
