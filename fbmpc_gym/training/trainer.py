"""Training stable-baselines3 SAC, TD3 or PPO on the polishing env (:func:`train`, or
``fbmpc train``)::

    config = TrainConfig(algo="sac", state_variant="force", timesteps=60_000, seed=0,
                         out_dir="runs/sac")
    result = train(config)

builds ``n_envs`` copies of ``gym.make(fbmpc_gym.ENV_ID, state_variant=...,
torque_pid=..., preset=...)`` wrapped by :func:`fbmpc_gym.agents.wrappers.wrap_env` and
``Monitor(info_keywords=EPISODE_REWARD_KEYS)`` (the reward terms of every episode in
``monitor.csv``), in a ``DummyVecEnv`` (``n_envs == 1``) or a ``SubprocVecEnv``, under
``VecNormalize``. The reward is the env's documented tracking reward, summed over the held
steps. Hyperparameters come from one yaml per algorithm (``fbmpc_gym/training/hyperparams/
<algo>.yaml``, a section per env id). Periodic evaluation with the study metrics is passed in
as an SB3 callback (:mod:`fbmpc_gym.training.callbacks`).

Files written in ``out_dir``: those :mod:`fbmpc_gym.agents.rl` loads (``model.zip``,
``vecnormalize.json``, ``config.yaml``), and ``monitor*.csv`` (one row per training episode:
return, length, reward terms), ``progress.csv`` (SB3's statistics per log interval) and
``tensorboard/`` (if ``TrainConfig.tensorboard``).
"""

from __future__ import annotations

import dataclasses
import functools
import os
import platform
import time
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np

from fbmpc_gym import ENV_ID
from fbmpc_gym.agents.rl import (
    ALGOS,
    CONFIG_FILE,
    MODEL_FILE,
    STATS_FILE,
    Algo,
    MissingExtraError,
    ObservationNormalizer,
    _yaml,
    algo_class,
)
from fbmpc_gym.agents.wrappers import (
    EPISODE_REWARD_KEYS,
    WrapperConfig,
    wrap_env,
)
from fbmpc_gym.envs import PRESETS, STATE_VARIANTS
from fbmpc_gym.envs.polishing_env import CONTROL_DT
from fbmpc_gym.validation import check_choice

__all__ = [
    "TrainConfig",
    "TrainResult",
    "check_training_requirements",
    "load_hyperparams",
    "make_training_env",
    "make_vec_env",
    "resolve_settings",
    "train",
]

_HYPERPARAM_KEYS = {"n_timesteps", "policy", "normalize", "wrapper", "model", "search_space"}
# search_space: read by `fbmpc sweep` (fbmpc_gym.training.sweeps), not by training


_RL_REQUIREMENTS: tuple[tuple[str, str], ...] = (
    ("stable_baselines3", "stable-baselines3"), ("torch", "torch"), ("yaml", "pyyaml"),
)


def check_training_requirements(tensorboard: bool = False) -> None:
    """Check, before anything is written, that training can run to the end.

    :param tensorboard: also require the ``tensorboard`` package.
    :raises MissingExtraError: naming every missing package and the extra that installs it.
    """
    import importlib.util  # noqa: PLC0415

    missing = [package for module, package in _RL_REQUIREMENTS if importlib.util.find_spec(module) is None]
    if missing:
        raise MissingExtraError(
            f"training needs {', '.join(missing)}: pip install 'fbmpc-gym[rl]' (torch: see the "
            "Makefile for the CPU wheel)"
        )
    if tensorboard and importlib.util.find_spec("tensorboard") is None:
        raise MissingExtraError("--tensorboard needs the tensorboard package: pip install tensorboard")


def load_hyperparams(algo: str, path: str | os.PathLike | None = None,
                     env_id: str = ENV_ID) -> dict[str, Any]:
    """The hyperparameters of ``algo`` for ``env_id`` from a yaml file.

    The file has one section per env id (rl-baselines3-zoo style) with the keys
    ``n_timesteps`` (default budget), ``policy`` ("MlpPolicy" / "MultiInputPolicy"),
    ``normalize`` (VecNormalize arguments), ``wrapper`` (:class:`WrapperConfig` fields) and
    ``model`` (keyword arguments of the SB3 algorithm; ``policy_kwargs.activation_fn`` is a
    name: "relu" or "tanh"; TD3's ``action_noise`` is ``{type: normal, sigma: s}``), and
    optionally ``search_space`` (what ``fbmpc sweep`` varies; training ignores it).

    :param algo: "sac", "td3" or "ppo".
    :param path: a yaml file; default the package's ``training/hyperparams/<algo>.yaml``.
    :param env_id: the section to read.
    :return: the section as a dict.
    :raises ValueError: for an unknown algo, a missing section or unknown keys.
    """
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS}, got {algo!r}")
    if path is None:
        text = resources.files("fbmpc_gym.training").joinpath("hyperparams", f"{algo}.yaml").read_text()
        source = f"fbmpc_gym/training/hyperparams/{algo}.yaml"
    else:
        text = Path(path).read_text()
        source = str(path)
    data = _yaml().safe_load(text) or {}
    if env_id not in data:
        raise ValueError(f"hyperparams: {source} has no section {env_id!r} (sections: {sorted(data)})")
    section = dict(data[env_id])
    unknown = set(section) - _HYPERPARAM_KEYS
    if unknown:
        raise ValueError(
            f"hyperparams: {source} section {env_id!r} has unknown keys {sorted(unknown)}; "
            f"allowed: {sorted(_HYPERPARAM_KEYS)}"
        )
    return section


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """One training run (what ``fbmpc train`` builds from its arguments)."""

    algo: Algo = "sac"
    """SB3 algorithm: "sac", "td3" or "ppo"."""
    state_variant: str = "force"
    """The env's observation variant, one of the env's ``STATE_VARIANTS``."""
    timesteps: int | None = None
    """Policy steps to train for (each = ``decimation`` env steps); None = the yaml's
    ``n_timesteps``."""
    seed: int = 0
    """Seed of the model and of the envs (env k gets seed + k)."""
    n_envs: int = 1
    """Parallel envs; > 1 uses a ``SubprocVecEnv`` (one process each)."""
    out_dir: str = "runs/rl"
    """Directory of the model, statistics, config and logs (created)."""
    torque_pid: bool = True
    """The env's low-level torque PID."""
    preset: str = "paper"
    """The env's perturbation preset, a key of ``fbmpc_gym.envs.PRESETS``."""
    tilt_deg: float | tuple[float, float] | None = None
    """The env's training tilt: fixed, a (low, high) range, or None for (−6, 6) deg."""
    hyperparams_file: str | None = None
    """A yaml of hyperparameters; None = the package's ``<algo>.yaml``."""
    wrapper: WrapperConfig | None = None
    """Wrapper settings; None = the yaml's ``wrapper`` section over :class:`WrapperConfig`."""
    tensorboard: bool = False
    """Write TensorBoard logs to ``out_dir/tensorboard`` (needs the tensorboard package)."""
    progress_bar: bool = True
    """Show a tqdm progress bar of the policy steps on stderr."""
    n_threads: int = 1
    """torch threads (``torch.set_num_threads``); 1 suits a shared machine."""
    verbose: int = 0
    """SB3 verbosity (0, 1 or 2)."""

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")
        check_choice("state_variant", self.state_variant, STATE_VARIANTS)
        check_choice("preset", self.preset, PRESETS)
        for name, low in (("seed", 0), ("n_envs", 1), ("n_threads", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"{name} must be an int >= {low}, got {value!r}")
        if self.timesteps is not None and (
            isinstance(self.timesteps, bool) or not isinstance(self.timesteps, int) or self.timesteps < 1
        ):
            raise ValueError(f"timesteps must be an int >= 1 or None, got {self.timesteps!r}")
        if self.wrapper is not None and not isinstance(self.wrapper, WrapperConfig):
            raise TypeError(f"wrapper must be a WrapperConfig or None, got {type(self.wrapper).__name__}")
        if not isinstance(self.torque_pid, bool):
            raise TypeError(f"torque_pid must be a bool, got {self.torque_pid!r}")

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``gym.make`` for the training env."""
        kwargs: dict[str, Any] = {
            "state_variant": self.state_variant, "torque_pid": self.torque_pid, "preset": self.preset,
        }
        if self.tilt_deg is not None:
            kwargs["tilt_deg"] = self.tilt_deg
        return kwargs


@dataclasses.dataclass(frozen=True)
class TrainResult:
    """What :func:`train` produced."""

    out_dir: str
    """The run directory."""
    model_path: str
    """The saved model (``model.zip``)."""
    stats_path: str
    """The saved VecNormalize statistics (:data:`STATS_FILE`)."""
    timesteps: int
    """Policy steps trained (SB3's ``num_timesteps``)."""
    env_steps: int
    """Env steps simulated (timesteps × decimation), 2 ms each."""
    wall_time_s: float
    """Training wall time, s (model construction to the end of ``learn``)."""


def _progress_callback() -> Any:
    """A plain-tqdm progress bar of the policy steps (SB3's own needs ``rich``)."""
    from stable_baselines3.common.callbacks import BaseCallback  # noqa: PLC0415
    from tqdm import tqdm  # noqa: PLC0415

    class TqdmProgress(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=self.locals["total_timesteps"] - self.model.num_timesteps,
                            unit="step", desc="train", dynamic_ncols=True)

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return TqdmProgress()


def make_training_env(env_kwargs: Mapping[str, Any], wrapper: WrapperConfig,
                      monitor_file: str | None = None) -> gym.Env:
    """One training env: ``gym.make`` → :func:`wrap_env` → ``Monitor`` logging the reward
    terms. Module-level so that ``SubprocVecEnv`` can pickle it (via functools.partial)."""
    from stable_baselines3.common.monitor import Monitor  # noqa: PLC0415

    env = wrap_env(gym.make(ENV_ID, **dict(env_kwargs)), wrapper)
    return Monitor(env, filename=monitor_file, info_keywords=EPISODE_REWARD_KEYS)


def make_vec_env(config: TrainConfig, wrapper: WrapperConfig, normalize: Mapping[str, Any],
                 monitor_dir: str | None = None) -> Any:
    """``n_envs`` training envs in a Dummy/SubprocVecEnv under ``VecNormalize(**normalize)``,
    seeded ``config.seed + k``."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv, VecNormalize  # noqa: PLC0415

    fns = [
        functools.partial(
            make_training_env, config.env_kwargs(), wrapper,
            None if monitor_dir is None else os.path.join(monitor_dir, f"monitor_{k}"),
        )
        for k in range(config.n_envs)
    ]
    venv = SubprocVecEnv(fns, start_method="spawn") if config.n_envs > 1 else DummyVecEnv(fns)
    venv.seed(config.seed)
    return VecNormalize(venv, **dict(normalize))


def _model_kwargs(algo: str, model: Mapping[str, Any], n_actions: int) -> dict[str, Any]:
    kwargs = {k: v for k, v in dict(model).items()}
    policy_kwargs = dict(kwargs.pop("policy_kwargs", None) or {})
    if "activation_fn" in policy_kwargs:
        import torch  # noqa: PLC0415

        names = {"relu": torch.nn.ReLU, "tanh": torch.nn.Tanh, "elu": torch.nn.ELU}
        name = policy_kwargs["activation_fn"]
        if name not in names:
            raise ValueError(f"policy_kwargs.activation_fn must be one of {sorted(names)}, got {name!r}")
        policy_kwargs["activation_fn"] = names[name]
    if policy_kwargs:
        kwargs["policy_kwargs"] = policy_kwargs
    noise = kwargs.pop("action_noise", None)
    if noise is not None:
        from stable_baselines3.common.noise import NormalActionNoise  # noqa: PLC0415

        if algo == "ppo" or not isinstance(noise, Mapping) or noise.get("type") != "normal":
            raise ValueError(
                f"action_noise must be {{type: normal, sigma: s}} for sac/td3, got {noise!r} for {algo}"
            )
        kwargs["action_noise"] = NormalActionNoise(np.zeros(n_actions), float(noise["sigma"]) * np.ones(n_actions))
    return kwargs


def _write_yaml(path: Path, data: Mapping[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(_yaml().safe_dump(dict(data), sort_keys=False))
    os.replace(tmp, path)


def resolve_settings(config: TrainConfig) -> tuple[dict[str, Any], WrapperConfig, int]:
    """The yaml section, the effective :class:`WrapperConfig` and the budget of ``config``."""
    hp = load_hyperparams(config.algo, config.hyperparams_file)
    wrapper = config.wrapper
    if wrapper is None:
        wrapper = WrapperConfig(**dict(hp.get("wrapper") or {}))
    timesteps = config.timesteps if config.timesteps is not None else int(hp.get("n_timesteps", 10_000))
    return hp, wrapper, timesteps


def train(config: TrainConfig, callbacks: Sequence[Any] = ()) -> TrainResult:
    """Train one model and save it with its statistics and configuration (module docstring).

    :param config: the run.
    :param callbacks: extra SB3 callbacks (e.g. the study-metrics evaluation of
        :mod:`fbmpc_gym.training.callbacks`); each may read ``train_info`` (a dict with
        ``out_dir``, ``wrapper``, ``config``) set on it before training.
    :return: paths, budget and wall time.
    :raises ValueError: for bad hyperparameters.
    :raises MissingExtraError: before anything is written, if a package training needs (or
        tensorboard, for ``tensorboard=True``) is missing.
    """
    check_training_requirements(tensorboard=config.tensorboard)
    import torch  # noqa: PLC0415
    from stable_baselines3.common.callbacks import CallbackList  # noqa: PLC0415

    import stable_baselines3  # noqa: PLC0415

    torch.set_num_threads(config.n_threads)
    hp, wrapper, timesteps = resolve_settings(config)
    out = Path(config.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tb_dir = str(out / "tensorboard") if config.tensorboard else None
    normalize = {"norm_obs": True, "norm_reward": True, **dict(hp.get("normalize") or {})}
    venv = make_vec_env(config, wrapper, normalize, monitor_dir=str(out))
    n_actions = int(np.prod(venv.action_space.shape))
    policy = hp.get("policy", "MlpPolicy" if wrapper.observation == "flat" else "MultiInputPolicy")
    model_kwargs = _model_kwargs(config.algo, hp.get("model") or {}, n_actions)
    record: dict[str, Any] = {
        "algo": config.algo,
        "env_id": ENV_ID,
        "env_kwargs": {k: list(v) if isinstance(v, tuple) else v for k, v in config.env_kwargs().items()},
        "state_variant": config.state_variant,
        "seed": config.seed,
        "n_envs": config.n_envs,
        "timesteps": timesteps,
        "env_steps": timesteps * wrapper.decimation,
        "policy_rate_hz": 1.0 / (CONTROL_DT * wrapper.decimation),
        "wrapper": wrapper.as_dict(),
        "policy": policy,
        "normalize": normalize,
        "model": dict(hp.get("model") or {}),
        "hyperparams_file": config.hyperparams_file or f"fbmpc_gym/training/hyperparams/{config.algo}.yaml",
        "n_threads": config.n_threads,
        "versions": {
            "python": platform.python_version(),
            "stable_baselines3": str(stable_baselines3.__version__),
            "torch": str(torch.__version__),
            "gymnasium": str(gym.__version__),
        },
        "status": "training",
    }
    _write_yaml(out / CONFIG_FILE, record)
    for cb in callbacks:
        cb.train_info = {"out_dir": str(out), "wrapper": wrapper, "config": config}
    start = time.perf_counter()
    try:
        model = algo_class(config.algo)(
            policy, venv, seed=config.seed, verbose=config.verbose, tensorboard_log=tb_dir,
            device="cpu", **model_kwargs,
        )
        if tb_dir is None:
            # SB3's default logger makes a /tmp/SB3-<date> folder per run; log into out_dir
            from stable_baselines3.common.logger import configure  # noqa: PLC0415

            model.set_logger(configure(str(out), ["csv"] + (["stdout"] if config.verbose else [])))
        everything = list(callbacks) + ([_progress_callback()] if config.progress_bar else [])
        model.learn(
            total_timesteps=timesteps, callback=CallbackList(everything) if everything else None,
            tb_log_name=config.algo,
        )
        wall = time.perf_counter() - start
        model.save(out / MODEL_FILE)
        ObservationNormalizer.from_vecnormalize(venv).save(out / STATS_FILE)
    finally:
        venv.close()
    record.update({
        "status": "done",
        "wall_time_s": round(wall, 1),
        "trained_timesteps": int(model.num_timesteps),
        "trained_env_steps": int(model.num_timesteps) * wrapper.decimation,
    })
    _write_yaml(out / CONFIG_FILE, record)
    return TrainResult(str(out), str(out / MODEL_FILE), str(out / STATS_FILE),
                       int(model.num_timesteps), int(model.num_timesteps) * wrapper.decimation, wall)


