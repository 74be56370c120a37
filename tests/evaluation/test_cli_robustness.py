"""The CLI never reports a success it did not have: unwritable outputs are one-line errors
with a non-zero exit code, corrupt run files are named and counted, and `study` exposes the
contact model and the SB3 controller forms."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from fbmpc_gym import cli
from fbmpc_gym.evaluation.registry import ControllerSpec
from fbmpc_gym.evaluation.store import load_records, read_records
from fbmpc_gym.evaluation.studies import StudyConfig, run_study
from fakes import FakePolishingEnv, ZeroTorquePolicy

SHORT = 1600  # steps: 3.2 s, so the metrics have circle-phase samples
PROC_DIR = Path("/proc")
needs_proc = pytest.mark.skipif(not PROC_DIR.is_dir(), reason="needs /proc (no file can be created in it)")


def fbmpc(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    return subprocess.run([sys.executable, "-m", "fbmpc_gym.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


# --------------------------------------------------------------------------- episode --video
@needs_proc
def test_video_into_a_directory_nobody_can_write_is_an_error(tmp_path):
    """Before: ffmpeg failed on its own stderr, and the CLI printed "wrote …" with exit 0."""
    video = PROC_DIR / "fbmpc-no-such-video.mp4"
    done = fbmpc("episode", "--controller", "hold", "--max-steps", "10", "--width", "32",
                 "--height", "24", "--video", str(video), cwd=tmp_path)
    assert done.returncode == 2, done.stdout
    assert "wrote" not in done.stdout and "Traceback" not in done.stderr
    assert f"--video: cannot write '{video}'" in done.stderr
    assert not video.exists()


def test_video_under_a_file_is_an_error(tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    video = tmp_path / "afile" / "x.mp4"
    assert cli.main(["episode", "--controller", "hold", "--max-steps", "10", "--video", str(video)]) == 2
    captured = capsys.readouterr()
    assert "wrote" not in captured.out
    assert f"--video: cannot write '{video}': '{tmp_path / 'afile'}' is a file, not a directory" in captured.err


def test_video_the_encoder_did_not_write_is_an_error(tmp_path, capsys, monkeypatch):
    """An encoder that dies after the up-front check leaves no file: exit 1, not "wrote"."""
    from fbmpc_gym.evaluation import episodes, video

    def silent_recorder(env, policy, path, *, seed, options, max_steps, metrics_config, **_):
        return episodes.run_episode(env, policy, seed=seed, options=options, max_steps=max_steps,
                                    metrics_config=metrics_config)

    monkeypatch.setattr(video, "record_video", silent_recorder)
    path = tmp_path / "v.mp4"
    assert cli.main(["episode", "--controller", "hold", "--max-steps", "10", "--video", str(path)]) == 1
    captured = capsys.readouterr()
    assert "wrote" not in captured.out
    assert f"--video: no video was written to '{path}'" in captured.err


# --------------------------------------------------------------------------- study --out
STUDY = ["study", "--controllers", "hold", "--pid", "on", "--tilts", "0", "--seeds", "1",
         "--workers", "1", "--max-steps", "10", "--no-progress"]


def test_study_out_that_is_a_file_is_an_error(tmp_path):
    (tmp_path / "afile").write_text("")
    done = fbmpc(*STUDY, "--out", "afile", cwd=tmp_path)
    assert done.returncode == 2
    assert done.stderr.strip() == ("fbmpc study: error: --out: cannot write to 'afile': it is a "
                                   "file, not a directory")


@needs_proc
def test_study_out_that_cannot_be_created_is_an_error(tmp_path, capsys):
    out = PROC_DIR / "fbmpc-study"
    assert cli.main([*STUDY, "--out", str(out)]) == 2
    assert f"--out: cannot write to '{out}'" in capsys.readouterr().err


@pytest.mark.skipif(not hasattr(os, "getuid") or os.getuid() == 0, reason="root writes anywhere")
def test_study_out_in_a_read_only_directory_is_an_error(tmp_path, capsys):
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    try:
        assert cli.main([*STUDY, "--out", str(locked / "study")]) == 2
        assert "Permission denied" in capsys.readouterr().err
    finally:
        locked.chmod(0o700)


def test_episode_out_that_is_a_file_is_an_error(tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    assert cli.main(["episode", "--controller", "hold", "--max-steps", "10",
                     "--out", str(tmp_path / "afile")]) == 2
    assert "--out: cannot write to" in capsys.readouterr().err


# --------------------------------------------------------------------------- table
def _fake_study(out: Path) -> None:
    config = StudyConfig(out_dir=str(out), controllers=("zero",), pid=(True,), tilts=(4.0, 0.0),
                         seeds=(0, 1), max_steps=SHORT)
    run_study(config, specs={"zero": ControllerSpec("zero", "classical", ZeroTorquePolicy)},
              env_factory=lambda spec, pid, cfg: FakePolishingEnv(state_variant=spec.state_variant),
              progress=False)


def test_table_names_and_counts_a_corrupt_run_file(tmp_path, capsys):
    out = tmp_path / "study"
    _fake_study(out)
    runs = sorted((out / "runs").glob("*.json"))
    assert len(runs) == 4
    runs[1].write_text('{"controller": "zero", "pid": tr')  # a run cut short while written
    assert cli.main(["table", str(out)]) == 0
    captured = capsys.readouterr()
    assert f"fbmpc table: warning: skipped {runs[1]}: not valid JSON" in captured.err
    assert "Runs aggregated: 3; failed (left out): 0; unreadable run files skipped: 1." in captured.out
    md = (out / "table.md").read_text()
    assert "unreadable run files skipped: 1" in md and str(runs[1]) in md
    assert json.loads((out / "table.json").read_text())["skipped_files"] == [str(runs[1])]


def test_table_skips_and_names_a_run_file_with_a_wrong_type(tmp_path, capsys, monkeypatch):
    """A tilt "zero" or a metric "abc" is skipped with a warning naming the file, as corrupt
    JSON is, not an exit 2 "could not convert string to float" without a file."""
    from fbmpc_gym.evaluation import plots

    monkeypatch.setattr(plots, "save_study_figures", lambda *args, **kwargs: [])
    out = tmp_path / "study"
    _fake_study(out)
    runs = sorted((out / "runs").glob("*.json"))
    bad_tilt, bad_metric = runs[0], runs[2]
    bad_tilt.write_text(json.dumps({**json.loads(bad_tilt.read_text()), "tilt_deg": "zero"}))
    record = json.loads(bad_metric.read_text())
    bad_metric.write_text(json.dumps({**record, "metrics": {**record["metrics"], "force_mae_n": "abc"}}))
    assert cli.main(["table", str(out)]) == 0
    captured = capsys.readouterr()
    assert (f"fbmpc table: warning: skipped {bad_tilt}: not a run record (tilt_deg must be a "
            "finite number, got 'zero')") in captured.err
    assert (f"fbmpc table: warning: skipped {bad_metric}: not a run record (metrics['force_mae_n'] "
            "must be a finite number or null, got 'abc')") in captured.err
    assert "Runs aggregated: 2; failed (left out): 0; unreadable run files skipped: 2." in captured.out


def test_read_records_reasons_and_load_records_warns(tmp_path):
    runs = tmp_path / "runs"
    runs.mkdir()
    (runs / "a.json").write_text(json.dumps({"controller": "c", "pid": True, "tilt_deg": 0.0, "seed": 0}))
    (runs / "b.json").write_text("[1, 2]")
    (runs / "c.json").write_text(json.dumps({"controller": "c", "pid": True}))
    (runs / "d.json").write_bytes(b"\xff\xfe")
    records, skipped = read_records(tmp_path)
    assert len(records) == 1
    reasons = {p.name: r for p, r in skipped}
    assert reasons["b.json"].startswith("not a run record (no controller, pid, tilt_deg, seed)")
    assert reasons["c.json"] == "not a run record (no tilt_deg, seed)"
    assert reasons["d.json"].startswith("not valid JSON")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert len(load_records(tmp_path)) == 1
    assert sorted(Path(str(w.message).split()[1].rstrip(":")).name for w in caught) == ["b.json", "c.json", "d.json"]
    assert all(w.category is UserWarning for w in caught)


# --------------------------------------------------------------------------- study options
def test_study_help_lists_the_sb3_forms_the_pickle_warning_and_contact(capsys):
    from fbmpc_gym.agents.rl import ALGOS
    from fbmpc_gym.envs import CONTACT_MODELS

    with pytest.raises(SystemExit):
        cli.main(["study", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for algo in ALGOS:
        assert f"{algo}:PATH" in text
    assert "rebuilt from config.yaml and the env, not unpickled" in text and "models you trust" in text
    assert f"--contact {{{','.join(CONTACT_MODELS)}}}" in text and "--allow-pickle" in text


_SEEN_CONTACT: list[str] = []


def _contact_probe(env):
    _SEEN_CONTACT.append(env.unwrapped.contact)
    return ZeroTorquePolicy(env)


def test_study_contact_reaches_the_env_and_keeps_studies_apart(tmp_path, capsys):
    _SEEN_CONTACT.clear()
    probe = {"probe": ControllerSpec("probe", "classical", _contact_probe)}
    soft = StudyConfig(out_dir=str(tmp_path), controllers=("probe",), pid=(True,), tilts=(0.0,),
                       seeds=(0,), max_steps=5, contact="mujoco_soft")
    outcome = run_study(soft, specs=probe, progress=False)
    assert outcome.n_new == 1 and _SEEN_CONTACT == ["mujoco_soft"]
    assert outcome.records[0]["study"]["contact"] == "mujoco_soft"
    assert json.loads((tmp_path / "study.json").read_text())["contact"] == "mujoco_soft"
    default = StudyConfig(**{**soft.__dict__, "contact": None})
    with pytest.raises(ValueError, match="holds run .* of another study"):
        run_study(default, specs=probe, progress=False)
    with pytest.raises(ValueError, match=r"contact must be one of \(None, 'viscoelastic', 'mujoco_soft'\)"):
        StudyConfig(out_dir="x", contact="rigid")
    with pytest.raises(SystemExit) as exit_info:
        cli.main([*STUDY, "--contact", "rigid", "--out", str(tmp_path)])
    assert exit_info.value.code == 2 and "invalid choice: 'rigid'" in capsys.readouterr().err


def test_default_contact_still_resumes_runs_saved_before_the_option(tmp_path):
    """Runs saved before --contact existed have no contact in their fingerprint."""
    config = StudyConfig(out_dir=str(tmp_path), controllers=("zero",), pid=(True,), tilts=(0.0,),
                         seeds=(0,), max_steps=SHORT)
    assert "contact" not in config.fingerprint()
    _fake_study(tmp_path)
    again = StudyConfig(**{**config.__dict__, "tilts": (4.0, 0.0), "seeds": (0, 1)})
    outcome = run_study(again, specs={"zero": ControllerSpec("zero", "classical", ZeroTorquePolicy)},
                        env_factory=lambda spec, pid, cfg: FakePolishingEnv(), progress=False)
    assert outcome.n_skipped == 4 and outcome.n_new == 0


@pytest.mark.parametrize("controller, pid, outcome", [
    ("force", "on", "terminated"), ("impedance", "on", "ok"),
])
def test_mujoco_soft_contact_limit_documented_in_the_readme(tmp_path, capsys, controller, pid, outcome):
    """README (Contact model): the force-feedback MPC with the PID ends early on mujoco_soft
    (at the 500 N force limit or a joint limit); the impedance baseline completes."""
    pytest.importorskip("casadi")
    assert cli.main(["episode", "--controller", controller, "--pid", pid, "--tilt", "4",
                     "--contact", "mujoco_soft", "--max-steps", "2500", "--out", str(tmp_path)]) in (0, 1)
    text = capsys.readouterr().out
    if outcome == "ok":
        assert "status ok" in text
    else:
        assert "status failed" in text
        assert "contact_force_limit" in text or "joint_limit" in text


# --------------------------------------------------------------------------- refused before running
@pytest.mark.parametrize("video", ["out", "x.txt", "clip.mp4.bak"])
def test_video_without_a_video_extension_is_refused_before_the_episode(tmp_path, capsys, video):
    path = tmp_path / video
    assert cli.main(["episode", "--controller", "hold", "--max-steps", "2", "--video", str(path)]) == 2
    assert capsys.readouterr().err.strip() == (
        f"fbmpc episode: error: --video must be a file ending in .mp4 or .gif (the format is "
        f"chosen by the extension), got {str(path)!r}")
    assert not path.exists()


def test_episode_negative_seed_is_refused_as_in_study(tmp_path, capsys):
    out = tmp_path / "episode"
    assert cli.main(["episode", "--controller", "hold", "--seed", "-1", "--max-steps", "2",
                     "--out", str(out)]) == 2
    assert capsys.readouterr().err.strip() == "fbmpc episode: error: --seed must be an int >= 0, got -1"
    assert not out.exists()


@pytest.mark.parametrize("argv", [
    [*STUDY, "--out", ""],
    ["episode", "--controller", "hold", "--max-steps", "2", "--out", ""],
    ["episode", "--controller", "hold", "--max-steps", "2", "--video", ""],
    ["experiment", "force-tracking", "--quick", "--out", ""],
    ["table", ""],
])
def test_empty_out_is_refused_not_the_current_directory(tmp_path, monkeypatch, capsys, argv):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.endswith(("must name a directory, got ''", "must name a study directory, got ''",
                         "(the format is chosen by the extension), got ''")), err
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("argv", [["experiment", "--list"], ["table", "STUDY"]])
def test_stdout_reader_gone_is_a_quiet_exit(tmp_path, argv):
    """`fbmpc table D | head -1`: the reader closes the pipe; no "Broken pipe" error."""
    _fake_study(tmp_path / "study")
    argv = [str(tmp_path / "study") if a == "STUDY" else a for a in argv]
    env = {k: v for k, v in os.environ.items() if k != "MUJOCO_GL"}
    proc = subprocess.Popen([sys.executable, "-m", "fbmpc_gym.cli", *argv], cwd=tmp_path, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    proc.stdout.close()  # before the first write: every write meets a closed pipe
    stderr = proc.stderr.read().decode()
    assert proc.wait(timeout=300) == 141 and stderr == ""
