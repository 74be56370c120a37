"""RL baselines: wrappers (both env checkers), hyperparameter files, a small SAC run through
``fbmpc train`` saved and loaded back, and ``fbmpc study`` scoring it."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("yaml")

import fbmpc_gym  # noqa: E402, F401
from fbmpc_gym import ENV_ID  # noqa: E402
from fbmpc_gym.agents.baselines import ImpedanceController  # noqa: E402
from fbmpc_gym.agents.touch import TouchConfig  # noqa: E402
from fbmpc_gym.agents.rl import (
    ALGOS,
    ObservationNormalizer,
    SB3Policy,
    SB3PolicyLoader,
    algo_class,
    load_policy,
    pretrained_dir,
    read_run_config,
)  # noqa: E402
from fbmpc_gym.training.trainer import TrainConfig, _model_kwargs, load_hyperparams  # noqa: E402
from fbmpc_gym.agents.wrappers import (  # noqa: E402
    EPISODE_REWARD_KEYS, REWARD_TERMS, RESIDUAL_BASE_GAINS, ActionRepeat, ParametrizedAction,
    WrapperConfig, wrap_env,
)
from fbmpc_gym.cli import main  # noqa: E402


def make(**kwargs):
    return gym.make(ENV_ID, **{"state_variant": "force", **kwargs})


# --------------------------------------------------------------------------- wrappers
@pytest.mark.parametrize(
    "kwargs, match",
    [({"action": "residual"}, "action must be one of"), ({"observation": "image"}, "observation"),
     ({"decimation": 0}, "decimation"), ({"force_scale": -1.0}, "force_scale"),
     ({"torque_scale": 2.0}, "torque_scale"),
     ({"force_feedback_gain": 0.0}, "force_feedback_gain must be a finite number > 0")],
)
def test_wrapper_config_errors_name_the_parameter(kwargs, match):
    with pytest.raises(ValueError, match=match):
        WrapperConfig(**kwargs)


@pytest.mark.parametrize("action", ["impedance_residual", "torque"])
@pytest.mark.parametrize("observation", ["flat", "dict"])
def test_wrapped_env_passes_both_checkers(action, observation):
    from gymnasium.utils.env_checker import check_env as gym_check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    config = WrapperConfig(action=action, observation=observation)
    gym_check_env(wrap_env(make(), config), skip_render_check=True)
    sb3_check_env(wrap_env(make(), config), warn=True)
    env = wrap_env(make(), config)
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (3 if action == "impedance_residual" else 6,), np.float32)


def test_zero_residual_is_the_impedance_baseline():
    raw = make()
    env = ParametrizedAction(raw, WrapperConfig())
    # the base law of the residual: the step reach, the schedule and the gains it was trained on
    baseline = ImpedanceController(raw, gains=RESIDUAL_BASE_GAINS, reach="step",
                                   touch=TouchConfig(source="schedule"))
    obs, _ = env.reset(seed=3, options={"tilt_deg": 2.0})
    for _ in range(5):
        expected, _ = baseline.predict(obs)
        obs, _, _, _, info = env.step(np.zeros(3))
        np.testing.assert_allclose(info["desired_torque"], expected)


def test_force_feedback_residual_feeds_the_measured_force_into_the_normal_force():
    from fbmpc_gym.agents.wrappers import ActionMap  # noqa: PLC0415
    from fbmpc_gym.evaluation.episodes import run_episode  # noqa: PLC0415

    raw = make()
    config = WrapperConfig(action="impedance_force_feedback", force_feedback_gain=0.5)
    assert config.as_dict()["force_feedback_gain"] == 0.5
    assert "force_feedback_gain" not in WrapperConfig().as_dict()  # older runs' identity kept
    feedback, plain = ActionMap(raw, config), ActionMap(raw, WrapperConfig())
    obs, _ = raw.reset(seed=1, options={"tilt_deg": 0.0})
    t = 2.0  # the contact phase: λ̄ = 50 N
    obs = {**obs, "time": np.array([t]), "force": np.array([0.0, 0.0, 42.0])}
    action = np.array([0.2, -0.1, 0.3])
    expected = feedback.impedance.torque(obs["q"], obs["dq"], t, position_offset=(0.002, -0.001, 0.0),
                                         force_offset=10.0 * 0.3 + 0.5 * (50.0 - 42.0))
    np.testing.assert_allclose(feedback.torque(obs, action), expected, rtol=0, atol=1e-12)
    assert not np.allclose(plain.torque(obs, action), expected)
    with pytest.raises(ValueError, match="needs the env's force observation: make the env with "
                                         "state_variant='force'"):
        ActionMap(make(state_variant="classical"), config)

    def zero(action_map):
        class Zero:
            def predict(self, observation, state=None, episode_start=None, deterministic=True):
                single = {k: np.asarray(v).reshape(np.shape(v)[-1:]) for k, v in observation.items()}
                return action_map.torque(single, np.zeros(3)), state
        return Zero()

    # closed loop, 4 s (the metrics over 3-4 s): λ̂ fed back lowers E_λ of the zero residual
    errors = [run_episode(raw, zero(m), seed=300, options={"tilt_deg": 5.0}, max_steps=2000)
              .metrics.force_mae_n for m in (plain, feedback)]
    assert errors[1] < 0.85 * errors[0], errors


def test_reward_weights_reach_the_training_env_only_when_set():
    assert "force_weight" not in TrainConfig().env_kwargs()  # older runs' identity kept
    config = TrainConfig(force_weight=0.1, position_weight=100.0)
    assert config.env_kwargs()["force_weight"] == 0.1 and config.env_kwargs()["position_weight"] == 100.0
    env = gym.make(ENV_ID, **config.env_kwargs())
    assert env.unwrapped.force_weight == 0.1
    with pytest.raises(ValueError, match="force_weight must be a finite number >= 0"):
        TrainConfig(force_weight=-1.0)


def test_action_repeat_sums_rewards_and_terms():
    env = wrap_env(make(), WrapperConfig(decimation=5, observation="dict"))
    ref = make()
    ref_env = ParametrizedAction(ref, WrapperConfig())
    env.reset(seed=1)
    ref_env.reset(seed=1)
    _, reward, _, _, info = env.step(np.zeros(3))
    rewards, terms = [], {k: 0.0 for k in REWARD_TERMS}
    for _ in range(5):
        _, r, _, _, ref_info = ref_env.step(np.zeros(3))
        rewards.append(r)
        for k in REWARD_TERMS:
            terms[k] += ref_info[k]
    assert reward == pytest.approx(sum(rewards))
    for k in REWARD_TERMS:
        assert info[k] == pytest.approx(terms[k])
        assert info[f"episode_{k}"] == pytest.approx(terms[k])
    assert info["time"] == pytest.approx(5 * 0.002)
    assert set(EPISODE_REWARD_KEYS) <= set(info)
    with pytest.raises(ValueError, match="repeat"):
        ActionRepeat(make(), 0)


# --------------------------------------------------------------------------- hyperparameters
@pytest.mark.parametrize("algo", ALGOS)
def test_hyperparameter_files_build_a_model(algo):
    hp = load_hyperparams(algo)
    config = WrapperConfig(**hp["wrapper"])
    env = wrap_env(make(), config)
    model = algo_class(algo)(hp["policy"], env, device="cpu", **_model_kwargs(algo, hp["model"], 3))
    assert model.action_space.shape == (3,)


def test_configuration_errors():
    with pytest.raises(ValueError, match="algo must be one of"):
        TrainConfig(algo="dqn")
    with pytest.raises(ValueError, match=r"^state_variant must be one of \('classical', 'torque', 'force'\), got 'vision'$"):
        TrainConfig(state_variant="vision")
    with pytest.raises(ValueError, match=r"^preset must be one of \('paper', 'reference'\), got 'fancy'$"):
        TrainConfig(preset="fancy")
    with pytest.raises(ValueError, match="n_envs"):
        TrainConfig(n_envs=0)
    with pytest.raises(ValueError, match="algo must be one of"):
        load_hyperparams("a2c")
    from fbmpc_gym.training.callbacks import StudyEvalCallback

    with pytest.raises(ValueError, match=r"^tilts must lie in \[-15, 15\] deg, got 20$"):
        StudyEvalCallback(tilts=(0.0, 20))
    with pytest.raises(ValueError, match=r"^eval_freq must be an int >= 1, got 0$"):
        StudyEvalCallback(eval_freq=0)


@pytest.mark.parametrize("text, message", [
    ("SECTION:\n  model: {learning_rate: [}\n",
     r"^fbmpc train: error: --hyperparams: .*bad\.yaml is not valid yaml at line 2 "),
    ("SECTION:\n  learning_rat: 0.001\n",  # the zoo layout: keyword arguments at the top
     r"^fbmpc train: error: --hyperparams: .*bad\.yaml section .* has unknown keys \['learning_rat'\]"),
    ("SECTION:\n  model: {learning_rat: 0.001}\n  wrapper: {}\n",  # the layout before it
     r"^fbmpc train: error: --hyperparams: .*bad\.yaml: model has the unknown key 'learning_rat' "
     r"\(model\.learning_rat\); allowed: \[.*'learning_rate'"),
    ("SECTION:\n  model: {policy_kwargs: {net_arc: [8]}}\n",
     r"model\.policy_kwargs has the unknown key 'net_arc'"),
    ("SECTION:\n  model: {policy_kwargs: {activation_fn: swish}}\n",
     r"model\.policy_kwargs\.activation_fn must be nn\.<activation> or its lower-case name, .*got 'swish'"),
    ("SECTION:\n  model: {}\n  normalize: {norm_ob: true}\n", r"normalize has the unknown key 'norm_ob'"),
    ("SECTION:\n  wrapper: {decimate: 5}\n", r"wrapper has the unknown key 'decimate'"),
    ("SECTION:\n  model: {seed: 3}\n", r"model has the unknown key 'seed'"),
    ("- a list\n", r"must map env ids to sections, got list"),
])
def test_bad_hyperparams_file_is_one_line_before_anything_is_written(tmp_path, capsys, text, message):
    bad = tmp_path / "bad.yaml"
    bad.write_text(text.replace("SECTION", fbmpc_gym.ENV_ID))
    out = tmp_path / "out"
    assert main(["train", "--algo", "ppo", "--hyperparams", str(bad), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert re.search(message, err) and len(err.splitlines()) == 1, err
    assert not out.exists()


# --------------------------------------------------------------------------- train, load, study
@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sac_run")
    code = main(["train", "--algo", "sac", "--state-variant", "force", "--timesteps", "2000",
                 "--seed", "0", "--n-envs", "1", "--out", str(out), "--eval-freq", "100000",
                 "--eval-tilts", "0", "--eval-max-steps", "1600", "--no-progress"])
    assert code == 0
    return out


def test_small_sac_run_is_saved_with_its_statistics_and_config(sac_run):
    for name in ("model.zip", "vecnormalize.json", "config.yaml", "evaluations.csv", "baseline.json",
                 "learning_curve.png", "monitor_0.monitor.csv"):
        assert (sac_run / name).exists(), name
    assert not list(sac_run.rglob("*.pkl"))  # no pickle of ours, the best/ checkpoint included
    config = read_run_config(sac_run)
    assert config["status"] == "done" and config["trained_timesteps"] == 2000
    assert config["algo"] == "sac" and config["seed"] == 0 and config["wall_time_s"] > 0
    header = (sac_run / "monitor_0.monitor.csv").read_text().splitlines()[1]
    assert all(k in header for k in EPISODE_REWARD_KEYS)
    # SB3's own statistics land in the run directory, not in a /tmp/SB3-* folder
    progress = (sac_run / "progress.csv").read_text().splitlines()
    assert "time/total_timesteps" in progress[0] and len(progress) > 1


def test_loaded_sac_policy_predicts_valid_torques(sac_run):
    env = make()
    policy = load_policy(sac_run / "model.zip", env)
    assert isinstance(policy, SB3Policy)
    assert isinstance(policy.vecnormalize, ObservationNormalizer)
    obs, _ = env.reset(seed=0)
    action, state = policy.predict(obs, episode_start=np.array([True]))
    limits = env.unwrapped.torque_limits
    assert action.shape == (6,) and state is None
    assert np.all(np.isfinite(action)) and np.all(np.abs(action) <= limits + 1e-9)
    batch = {k: np.stack([v, v]) for k, v in obs.items()}
    batched, _ = policy.predict(batch, episode_start=np.array([True, True]))
    assert batched.shape == (2, 6)
    np.testing.assert_allclose(batched[0], action, atol=1e-6)
    # The model is queried once per decimation period, the action held in between.
    calls = []
    original = policy.model.predict
    policy.model.predict = lambda *a, **k: (calls.append(1), original(*a, **k))[1]
    for step in range(25):
        obs, *_ = env.step(policy.predict(obs, episode_start=np.array([step == 0]))[0])
    assert len(calls) == 3
    with pytest.raises(ValueError, match="state_variant"):
        load_policy(sac_run, make(state_variant="classical"))
    with pytest.raises(ValueError, match="algo must match"):
        load_policy(sac_run, env, algo="td3")


def test_study_scores_a_loaded_sb3_policy(sac_run, tmp_path):
    out = tmp_path / "study"
    code = main(["study", "--controllers", f"sac:{sac_run}", "--pid", "on", "--tilts", "0",
                 "--seeds", "1", "--workers", "1", "--max-steps", "1600", "--out", str(out),
                 "--no-progress"])
    assert code == 0
    records = [json.loads(p.read_text()) for p in (out / "runs").glob("*.json")]
    assert len(records) == 1 and records[0]["status"] == "ok", records
    metrics = records[0]["metrics"]
    assert np.isfinite(metrics["position_mae_mm"]) and np.isfinite(metrics["force_mae_n"])
    assert records[0]["model_digest"] == SB3PolicyLoader.from_argument("sac", str(sac_run)).model_digest()


def test_pretrained_agent_ships_and_loads():
    path = pretrained_dir("ppo_force")
    for name in ("model.zip", "vecnormalize.json", "config.yaml", "learning_curve.png"):
        assert (path / name).exists(), name
    assert not list(path.glob("*.pkl"))
    config = read_run_config(path)
    assert config["state_variant"] == "force" and config["wall_time_s"] > 0
    loader = SB3PolicyLoader.from_argument("ppo", "pretrained")
    assert loader.state_variant == "force"
    env = make()
    obs, _ = env.reset(seed=0)
    action, _ = loader(env).predict(obs)
    assert action.shape == (6,) and np.all(np.isfinite(action))
    with pytest.raises(ValueError, match="shipped pretrained agent"):
        pretrained_dir("nope")


@pytest.mark.parametrize("variant", ["classical", "torque", "force"])
def test_a_pretrained_agent_ships_per_state_variant(variant):
    # the plateau agents of the learning-curve grid, on this env; the 60k-step agents of the
    # v0 tables beside them
    path = pretrained_dir(f"ppo_{variant}")
    for name in ("model.zip", "vecnormalize.json", "config.yaml", "evaluations.csv",
                 "learning_curve.png", "README.md", "baseline.json"):
        assert (path / name).is_file(), name
    config = read_run_config(path)
    assert config["state_variant"] == variant and config["env_id"] == ENV_ID
    assert config["trained_timesteps"] >= 200_000 and config["status"] == "done"
    assert "trained to its plateau" in (path / "README.md").read_text()
    old = read_run_config(pretrained_dir(f"v0/ppo_{variant}"))
    assert old["env_id"] == "fbmpc_gym/IiwaPolishing-v0" and old["trained_timesteps"] == 60_000
    loader = SB3PolicyLoader.from_argument("ppo", f"pretrained/ppo_{variant}")
    assert loader.state_variant == variant
    env = make(state_variant=variant)
    obs, _ = env.reset(seed=0)
    action, _ = loader(env).predict(obs)
    assert action.shape == (6,) and np.all(np.isfinite(action))
    with pytest.raises(ValueError, match=f"trained on state_variant={variant!r}"):
        loader(make(state_variant="force" if variant != "force" else "classical"))


def test_train_cli_rejects_bad_arguments(tmp_path, capsys):
    assert main(["train", "--algo", "dqn", "--out", str(tmp_path)]) == 2
    assert "algo must be one of" in capsys.readouterr().err
    assert main(["train", "--action", "joint", "--out", str(tmp_path)]) == 2
    assert "action must be one of" in capsys.readouterr().err


# --------------------------------------------------------------------------- installs and files
def _run_python(code: str, cwd) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True,
                          timeout=600)


def test_train_with_its_progress_bar_needs_no_rich(tmp_path):
    """`make test` installs no rich: the default progress bar must not need it (before: an
    ImportError from SB3's rich bar after the run directory was written)."""
    out = tmp_path / "run"
    code = (
        "import sys; sys.modules['rich'] = None\n"  # `import rich` now raises ImportError
        "from fbmpc_gym.cli import main\n"
        f"sys.exit(main(['train', '--algo', 'sac', '--timesteps', '200', '--out', {str(out)!r}, "
        "'--eval-freq', '100000', '--eval-tilts', '0', '--eval-max-steps', '1600']))\n"
    )
    done = _run_python(code, tmp_path)
    assert done.returncode == 0, done.stderr[-2000:]
    assert "200/200" in done.stderr  # the plain tqdm bar ran to the end
    for name in ("model.zip", "vecnormalize.json", "config.yaml", "learning_curve.png"):
        assert (out / name).is_file(), name
    assert read_run_config(out)["trained_timesteps"] == 200


@pytest.mark.parametrize("module, message", [
    ("stable_baselines3", "training needs stable-baselines3: pip install 'fbmpc-gym[rl]'"),
    ("yaml", "training needs pyyaml: pip install 'fbmpc-gym[rl]'"),
    ("tensorboard", "--tensorboard needs the tensorboard package: pip install tensorboard"),
])
def test_train_without_an_optional_package_stops_before_writing(tmp_path, module, message):
    out = tmp_path / "run"
    code = (
        f"import sys; sys.modules[{module!r}] = None\n"
        "from fbmpc_gym.cli import main\n"
        f"sys.exit(main(['train', '--timesteps', '10', '--tensorboard', '--out', {str(out)!r}]))\n"
    )
    done = _run_python(code, tmp_path)
    assert done.returncode == 1
    assert done.stderr.strip().splitlines() == [f"fbmpc train: error: {message} (torch: see the Makefile "
                                                "for the CPU wheel)" if module != "tensorboard"
                                                else f"fbmpc train: error: {message}"]
    assert not out.exists()


def _vecnormalize(observation: str, steps: int = 30):
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    config = WrapperConfig(observation=observation)
    venv = VecNormalize(DummyVecEnv([lambda: wrap_env(make(), config)]), gamma=0.98)
    venv.seed(0)
    venv.reset()
    rng = np.random.default_rng(0)
    for _ in range(steps):
        venv.step(rng.uniform(-1, 1, (1, 3)))
    venv.training = False
    return venv


@pytest.mark.parametrize("observation", ["flat", "dict"])
def test_statistics_round_trip_exactly_through_plain_json(tmp_path, observation):
    venv = _vecnormalize(observation)
    path = ObservationNormalizer.from_vecnormalize(venv).save(tmp_path / "stats.json")
    assert b"pickle" not in path.read_bytes() and json.loads(path.read_text())["format"]
    loaded = ObservationNormalizer.load(path)
    pairs = ([(loaded.obs_rms, venv.obs_rms)] if observation == "flat"
             else [(loaded.obs_rms[k], venv.obs_rms[k]) for k in venv.obs_rms])
    for ours, theirs in pairs + [(loaded.ret_rms, venv.ret_rms)]:
        assert ours.mean.tobytes() == np.asarray(theirs.mean, dtype=np.float64).tobytes()
        assert ours.var.tobytes() == np.asarray(theirs.var, dtype=np.float64).tobytes()
        assert ours.count == theirs.count
    assert (loaded.gamma, loaded.clip_obs, loaded.epsilon) == (0.98, venv.clip_obs, venv.epsilon)
    obs = venv.get_original_obs()
    rng = np.random.default_rng(1)
    if observation == "flat":
        obs = obs + 100.0 * rng.normal(size=obs.shape)  # far out too: the clip at ±10 matches
        np.testing.assert_array_equal(loaded.normalize_obs(obs), venv.normalize_obs(obs))
    else:
        expected = venv.normalize_obs(obs)
        got = loaded.normalize_obs(obs)
        assert set(got) == set(expected)
        for k in expected:
            np.testing.assert_array_equal(got[k], expected[k])
            assert got[k].dtype == expected[k].dtype


def test_pickled_statistics_are_read_only_behind_allow_pickle(sac_run, tmp_path, capsys, monkeypatch):
    import shutil

    from fbmpc_gym.agents.rl import ALLOW_PICKLE_ENV, LEGACY_STATS_FILE, STATS_FILE

    monkeypatch.delenv(ALLOW_PICKLE_ENV, raising=False)  # and restored after the CLI sets it
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    for name in ("model.zip", "config.yaml"):
        shutil.copy(sac_run / name, legacy / name)
    venv = _vecnormalize("flat", steps=3)
    current = ObservationNormalizer.load(sac_run / STATS_FILE)
    venv.obs_rms.mean, venv.obs_rms.var = current.obs_rms.mean.copy(), current.obs_rms.var.copy()
    venv.save(str(legacy / LEGACY_STATS_FILE))
    with pytest.raises(ValueError, match=r"is a pickle, and unpickling runs code from the file; pass allow_pickle=True"):
        ObservationNormalizer.load(legacy / LEGACY_STATS_FILE)
    env = make()
    with pytest.raises(ValueError, match=r"has only the pickled statistics vecnormalize.pkl .* allow_pickle=True"):
        load_policy(legacy, env)
    policy = load_policy(legacy, env, allow_pickle=True)
    np.testing.assert_array_equal(policy.vecnormalize.obs_rms.mean, current.obs_rms.mean)
    # The CLI refuses before running anything, and --allow-pickle lets the run through.
    out = tmp_path / "study"
    argv = ["study", "--controllers", f"sac:{legacy}", "--pid", "on", "--tilts", "0", "--seeds", "1",
            "--workers", "1", "--max-steps", "20", "--out", str(out), "--no-progress"]
    assert main(argv) == 2
    assert "--allow-pickle" in capsys.readouterr().err and not out.exists()
    assert main(argv + ["--allow-pickle"]) == 0
    record = json.loads(next((out / "runs").glob("*.json")).read_text())
    assert record["status"] == "ok" and record["n_steps"] == 20


@pytest.mark.parametrize("edit, message", [
    (lambda d: d.update(format="other"), "is not a statistics file of format"),
    (lambda d: d.pop("gamma"), "must have exactly the fields"),
    (lambda d: d["obs_rms"].update(var=d["obs_rms"]["var"][:-1]), r"obs_rms: mean has shape \(21,\) but var \(20,\)"),
    (lambda d: d["obs_rms"]["var"].__setitem__(0, -1.0), "obs_rms: var must be >= 0"),
    (lambda d: d.update(clip_obs="10"), "clip_obs must be a number >= 0"),
])
def test_malformed_statistics_name_the_file_and_the_field(tmp_path, edit, message):
    data = json.loads((pretrained_dir("ppo_force") / "vecnormalize.json").read_text())
    edit(data)
    path = tmp_path / "vecnormalize.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ValueError, match=message) as info:
        ObservationNormalizer.load(path)
    assert str(path) in str(info.value)


def test_shipped_statistics_are_the_converted_pickle():
    """Spot values of the v0 agent's original vecnormalize.pkl (converted to JSON: every
    array was bit-identical, and 500 steps of the policy gave identical torques)."""
    stats = ObservationNormalizer.load(pretrained_dir("v0/ppo_force") / "vecnormalize.json")
    assert stats.obs_rms.mean.shape == (21,) and stats.obs_rms.count == 60001.000100000005
    assert stats.ret_rms.mean.item() == -213.7959370357324 and stats.ret_rms.var.item() == 5200.455910206233
    assert (stats.norm_obs, stats.norm_reward, stats.clip_obs, stats.gamma, stats.epsilon) == (
        True, True, 10.0, 0.98, 1e-8)
