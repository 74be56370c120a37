"""RL baselines: wrappers (both env checkers), hyperparameter files, a small SAC run through
``fbmpc train`` saved and loaded back, and ``fbmpc study`` scoring it (issue 5 §2-§4)."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

pytest.importorskip("stable_baselines3")
pytest.importorskip("yaml")

import fbmpc_gym  # noqa: E402, F401
from fbmpc_gym.agents.baselines import ImpedanceController  # noqa: E402
from fbmpc_gym.agents.rl import (  # noqa: E402
    ALGOS, SB3Policy, SB3PolicyLoader, TrainConfig, _algo_class, _model_kwargs, load_hyperparams,
    load_policy, pretrained_dir, read_run_config,
)
from fbmpc_gym.agents.wrappers import (  # noqa: E402
    EPISODE_REWARD_KEYS, REWARD_TERMS, ActionRepeat, ParametrizedAction, WrapperConfig, wrap_env,
)
from fbmpc_gym.cli import main  # noqa: E402

ENV_ID = "fbmpc_gym/IiwaPolishing-v0"


def make(**kwargs):
    return gym.make(ENV_ID, **{"state_variant": "force", **kwargs})


# --------------------------------------------------------------------------- wrappers
@pytest.mark.parametrize(
    "kwargs, match",
    [({"action": "residual"}, "action must be one of"), ({"observation": "image"}, "observation"),
     ({"decimation": 0}, "decimation"), ({"force_scale": -1.0}, "force_scale"),
     ({"torque_scale": 2.0}, "torque_scale")],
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
    baseline = ImpedanceController(raw)
    obs, _ = env.reset(seed=3, options={"tilt_deg": 2.0})
    for _ in range(5):
        expected, _ = baseline.predict(obs)
        obs, _, _, _, info = env.step(np.zeros(3))
        np.testing.assert_allclose(info["desired_torque"], expected)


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
    model = _algo_class(algo)(hp["policy"], env, device="cpu", **_model_kwargs(algo, hp["model"], 3))
    assert model.action_space.shape == (3,)


def test_configuration_errors():
    with pytest.raises(ValueError, match="algo must be one of"):
        TrainConfig(algo="dqn")
    with pytest.raises(ValueError, match="state_variant"):
        TrainConfig(state_variant="vision")
    with pytest.raises(ValueError, match="n_envs"):
        TrainConfig(n_envs=0)
    with pytest.raises(ValueError, match="algo must be one of"):
        load_hyperparams("a2c")


# --------------------------------------------------------------------------- train, load, study
@pytest.fixture(scope="module")
def sac_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("sac_run")
    code = main(["train", "--algo", "sac", "--state-variant", "force", "--timesteps", "2000",
                 "--seed", "0", "--n-envs", "1", "--out", str(out), "--eval-freq", "100000",
                 "--eval-tilts", "0", "--no-progress"])
    assert code == 0
    return out


def test_small_sac_run_is_saved_with_its_statistics_and_config(sac_run):
    for name in ("model.zip", "vecnormalize.pkl", "config.yaml", "evaluations.csv", "baseline.json",
                 "learning_curve.png", "monitor_0.monitor.csv"):
        assert (sac_run / name).exists(), name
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
    assert policy.vecnormalize is not None and policy.vecnormalize.training is False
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


def test_pretrained_agent_ships_and_loads():
    path = pretrained_dir("ppo_force")
    for name in ("model.zip", "vecnormalize.pkl", "config.yaml", "learning_curve.png"):
        assert (path / name).exists(), name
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


def test_train_cli_rejects_bad_arguments(tmp_path, capsys):
    assert main(["train", "--algo", "dqn", "--out", str(tmp_path)]) == 2
    assert "algo must be one of" in capsys.readouterr().err
    assert main(["train", "--action", "joint", "--out", str(tmp_path)]) == 2
    assert "action must be one of" in capsys.readouterr().err
