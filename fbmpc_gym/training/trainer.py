"""Training stable-baselines3 SAC, TD3 or PPO on the polishing env (:func:`train`, or
``fbmpc train``)::

    config = TrainConfig(algo="sac", state_variant="force", timesteps=60_000, seed=0,
                         out_dir="runs/sac")
    result = train(config)

builds ``n_envs`` copies of ``gym.make(fbmpc_gym.ENV_ID, state_variant=...,
torque_pid=..., preset=...)`` wrapped by :func:`fbmpc_gym.agents.wrappers.wrap_env` and
``Monitor(info_keywords=EPISODE_REWARD_KEYS)`` (the reward terms of every episode in
``monitor.csv``), in a ``DummyVecEnv`` (``n_envs == 1``) or a ``LocalFirstVecEnv`` (env 0
in this process, the others in subprocesses), under ``VecNormalize``. The reward is the env's
documented tracking reward, summed over the held steps. Hyperparameters come from one yaml per
algorithm (``fbmpc_gym/training/hyperparams/<algo>.yaml``, a section per env id). Periodic
evaluation with the study metrics is passed in as an SB3 callback
(:mod:`fbmpc_gym.training.callbacks`).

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
import shutil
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
    ACTIVATIONS,
    _yaml,
    activation_class,
    algo_class,
)
from fbmpc_gym.agents.wrappers import (
    EPISODE_REWARD_KEYS,
    WrapperConfig,
    wrap_env,
)
from fbmpc_gym.envs import PRESETS, STATE_VARIANTS
from fbmpc_gym.envs.polishing_env import CONTROL_DT
from fbmpc_gym.validation import check_choice, check_real

__all__ = [
    "METRIC_FORCE_WEIGHT",
    "TrainConfig",
    "TrainResult",
    "check_hyperparameter_path",
    "check_training_requirements",
    "load_hyperparams",
    "build_model",
    "make_training_env",
    "make_vec_env",
    "resolve_settings",
    "run_state",
    "RUN_IDENTITY",
    "ZOO_WRAPPER",
    "train",
]

_LEGACY_KEYS = {"n_timesteps", "policy", "normalize", "wrapper", "model", "search_space"}
"""The keys of a section in the layout before the rl-baselines3-zoo one (``wrapper`` and
``model`` sections; ``search_space`` inside the section). Still read, for old files."""
METRIC_FORCE_WEIGHT = 0.1
"""``force_weight`` (1/N) at which 1 N of force error costs as much as 1 mm of position
error under the env's default ``position_weight`` (100 /m): the weighting of the study's
E_λ [N] + E_P [mm]."""
ZOO_WRAPPER = "fbmpc_gym.agents.wrappers.rl_wrappers"
"""The ``env_wrapper`` entry of a zoo-layout section: :func:`~fbmpc_gym.agents.wrappers.
rl_wrappers`, its keyword arguments the :class:`WrapperConfig` fields."""
_ZOO_KEYS = {"n_timesteps", "policy", "normalize", "env_wrapper", "n_envs", "noise_type", "noise_std"}
"""Keys of a zoo section that are not keyword arguments of the SB3 algorithm."""
_ZOO_UNSUPPORTED = {"frame_stack", "callback", "vec_env_wrapper", "monitor_kwargs", "env_kwargs"}
_NOT_MODEL_KWARGS = {"self", "policy", "env", "tensorboard_log", "verbose", "seed", "device",
                     "_init_setup_model"}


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


def _python_literal(text: str, where: str) -> Any:
    """The value of the zoo's Python-expression strings (``"dict(net_arch=[64, 64],
    activation_fn=nn.Tanh)"``) without ``eval``: literals, lists, tuples, dicts, ``dict(k=v)``
    and ``nn.<activation>`` (returned as the string ``"nn.<activation>"``).

    :raises ValueError: naming ``where`` for anything else.
    """
    import ast  # noqa: PLC0415

    def value(node: ast.AST) -> Any:
        if isinstance(node, ast.Constant):
            return node.value
        if isinstance(node, ast.UnaryOp) and isinstance(node.op, ast.USub):
            return -value(node.operand)
        if isinstance(node, (ast.List, ast.Tuple)):
            items = [value(e) for e in node.elts]
            return items if isinstance(node, ast.List) else tuple(items)
        if isinstance(node, ast.Dict):
            return {value(k): value(v) for k, v in zip(node.keys, node.values)}
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "dict"
                and not node.args and all(k.arg is not None for k in node.keywords)):
            return {k.arg: value(k.value) for k in node.keywords}
        if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                and node.value.id in ("nn", "th.nn", "torch.nn") and node.attr in ACTIVATIONS):
            return f"nn.{node.attr}"
        raise ValueError(f"{where}: {text!r} must be literals, dict(...) and nn.<activation> "
                         f"(one of {', '.join(ACTIVATIONS)}); {ast.unparse(node)!r} is none of them")

    try:
        tree = ast.parse(text, mode="eval")
    except SyntaxError as exc:
        raise ValueError(f"{where}: {text!r} is not a Python expression ({exc.msg})") from None
    return value(tree.body)


def _wrapper_entry(raw: Any, where: str) -> dict[str, Any]:
    """The :class:`WrapperConfig` fields of a zoo ``env_wrapper`` value."""
    entries = raw if isinstance(raw, list) else [raw]
    if len(entries) != 1:
        raise ValueError(f"{where}: env_wrapper must name one wrapper, {ZOO_WRAPPER}, got {raw!r}")
    entry = entries[0]
    name, kwargs = (next(iter(entry.items())) if isinstance(entry, Mapping) and len(entry) == 1
                    else (entry, {}))
    if name != ZOO_WRAPPER:
        raise ValueError(f"{where}: env_wrapper must be {ZOO_WRAPPER} (with the WrapperConfig "
                         f"fields as its arguments), got {raw!r}")
    if kwargs is None:
        kwargs = {}
    if not isinstance(kwargs, Mapping):
        raise ValueError(f"{where}: the arguments of {ZOO_WRAPPER} must be a mapping, got {kwargs!r}")
    fields = {f.name for f in dataclasses.fields(WrapperConfig)}
    unknown = set(kwargs) - fields
    if unknown:
        raise ValueError(f"{where}: {ZOO_WRAPPER} has unknown arguments {sorted(unknown)}; "
                         f"allowed: {sorted(fields)}")
    return dict(kwargs)


def _from_zoo(section: Mapping[str, Any], algo: str, where: str) -> dict[str, Any]:
    """A zoo-layout section as the sections :func:`load_hyperparams` returns."""
    import inspect  # noqa: PLC0415

    section = dict(section)
    unsupported = set(section) & _ZOO_UNSUPPORTED
    if unsupported:
        raise ValueError(f"{where}: {sorted(unsupported)} of the zoo layout are not supported by "
                         "fbmpc train")
    if "search_space" in section:
        raise ValueError(f"{where}: search_space goes in the file's top-level search_space "
                         "section, by env id, not in the env's section (rl_zoo3 would pass it "
                         "to the algorithm)")
    accepted = set(inspect.signature(algo_class(algo).__init__).parameters) - _NOT_MODEL_KWARGS
    unknown = set(section) - _ZOO_KEYS - accepted
    if unknown:
        raise ValueError(f"{where} has unknown keys {sorted(unknown)}: neither keyword arguments "
                         f"of {algo.upper()} nor zoo keys {sorted(_ZOO_KEYS)}")
    if "env_wrapper" not in section:
        raise ValueError(f"{where}: env_wrapper ({ZOO_WRAPPER} and its WrapperConfig fields) is "
                         "required: without it rl_zoo3 would train on the raw torque action")
    out: dict[str, Any] = {"wrapper": _wrapper_entry(section.pop("env_wrapper"), where)}
    for key in ("n_timesteps", "policy", "n_envs"):
        if key in section:
            out[key] = section.pop(key)
    normalize = section.pop("normalize", False)
    if isinstance(normalize, str):
        normalize = _python_literal(normalize, f"{where}: normalize")
    if normalize is True:
        normalize = {}
    if normalize is False or normalize is None:
        out["normalize"] = None
    elif isinstance(normalize, Mapping):
        out["normalize"] = dict(normalize)
        if "gamma" in section:  # the zoo gives VecNormalize the algorithm's discount
            out["normalize"]["gamma"] = section["gamma"]
    else:
        raise ValueError(f"{where}: normalize must be true, false, a mapping of VecNormalize "
                         f"arguments or a dict(...) string, got {normalize!r}")
    noise_type, noise_std = section.pop("noise_type", None), section.pop("noise_std", None)
    if noise_type is not None:
        if str(noise_type).strip() != "normal" or noise_std is None:
            raise ValueError(f"{where}: noise_type must be normal, with noise_std, got "
                             f"{noise_type!r} and {noise_std!r}")
        section["action_noise"] = {"type": "normal", "sigma": noise_std}
    if isinstance(section.get("policy_kwargs"), str):
        section["policy_kwargs"] = _python_literal(section["policy_kwargs"], f"{where}: policy_kwargs")
    out["model"] = section
    return out


def load_hyperparams(algo: str, path: str | os.PathLike | None = None,
                     env_id: str = ENV_ID, *, option: str = "hyperparams") -> dict[str, Any]:
    """The hyperparameters of ``algo`` for ``env_id`` from a yaml file in the
    rl-baselines3-zoo layout, which ``python -m rl_zoo3.train -conf FILE`` reads as it is.

    The file has one section per env id. A section holds ``n_timesteps`` (default budget),
    ``policy`` ("MlpPolicy" / "MultiInputPolicy"), ``normalize`` (true, or a mapping of
    ``VecNormalize`` arguments; its ``gamma`` is the algorithm's, as in the zoo),
    ``env_wrapper`` (one entry, :data:`ZOO_WRAPPER`, whose arguments are the
    :class:`WrapperConfig` fields), ``noise_type: normal`` and ``noise_std`` (TD3's action
    noise), optionally ``n_envs``, and the keyword arguments of the SB3 algorithm at the top
    level (``policy_kwargs`` a mapping or the zoo's ``"dict(...)"`` string;
    ``activation_fn`` ``nn.Tanh`` or ``tanh``; ``learning_rate`` a number or ``lin_<v>``).
    The file's top-level ``search_space`` section holds, per env id, what ``fbmpc sweep``
    varies (rl_zoo3 reads only the env's section).

    A section in the layout before the zoo one (``wrapper`` and ``model`` sections, the
    ``search_space`` inside) is still read.

    :param algo: "sac", "td3" or "ppo".
    :param path: a yaml file; default the package's ``training/hyperparams/<algo>.yaml``.
    :param env_id: the section to read.
    :param option: the name of ``path`` in the messages (``--hyperparams`` for the CLI).
    :return: the section as ``n_timesteps``, ``policy``, ``normalize`` (VecNormalize arguments,
        or None for no normalization), ``wrapper`` (WrapperConfig fields), ``model`` (the
        algorithm's keyword arguments as written), and ``search_space`` and ``n_envs`` when
        given.
    :raises ValueError: for an unknown algo, an unreadable file, a file that is not yaml, a
        missing section, or a key that training does not know (in the section, in ``model``
        (the SB3 algorithm's arguments), ``model.policy_kwargs`` (its policy's), ``normalize``
        or ``wrapper``), naming ``option``, the file and the key: checked before anything is
        written.
    """
    if algo not in ALGOS:
        raise ValueError(f"algo must be one of {ALGOS}, got {algo!r}")
    if path is None:
        text = resources.files("fbmpc_gym.training").joinpath("hyperparams", f"{algo}.yaml").read_text()
        source = f"fbmpc_gym/training/hyperparams/{algo}.yaml"
    else:
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise ValueError(f"{option}: cannot read {str(path)!r}: {exc.strerror or exc}") from None
        source = str(path)
    yaml = _yaml()
    try:
        data = yaml.safe_load(text) or {}
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" at line {mark.line + 1}" if mark is not None else ""
        raise ValueError(f"{option}: {source} is not valid yaml{line} ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, Mapping):
        raise ValueError(f"{option}: {source} must map env ids to sections, got {type(data).__name__}")
    if env_id not in data or not isinstance(data[env_id], Mapping):
        sections = sorted(k for k in data if k != "search_space")
        raise ValueError(f"{option}: {source} has no section {env_id!r} (sections: {sections})")
    section = dict(data[env_id])
    where = f"{option}: {source} section {env_id!r}"
    if {"model", "wrapper"} & set(section):
        unknown = set(section) - _LEGACY_KEYS
        if unknown:
            raise ValueError(f"{where} has unknown keys {sorted(unknown)}; allowed: {sorted(_LEGACY_KEYS)}")
        # before the zoo layout, training always normalized
        section["normalize"] = {"norm_obs": True, "norm_reward": True, **dict(section.get("normalize") or {})}
        out = section
    else:
        out = _from_zoo(section, algo, where)
        spaces = data.get("search_space")
        if isinstance(spaces, Mapping) and env_id in spaces:
            out["search_space"] = spaces[env_id]
    _check_known_keys(algo, out, f"{option}: {source}")
    return out


def _check_known_keys(algo: str, section: Mapping[str, Any], where: str) -> None:
    """Every key of ``model`` (and its ``policy_kwargs``), ``normalize`` and ``wrapper`` of a
    section of :func:`load_hyperparams` is one training reads (:func:`check_hyperparameter_path`),
    and the activation is one it knows.

    :raises ValueError: naming ``where``, the key and the allowed keys.
    """
    for name in ("normalize", "wrapper", "model"):
        value = section.get(name)
        if value is not None and not isinstance(value, Mapping):
            raise ValueError(f"{where}: {name} must be a mapping, got {value!r:.60}")
        for key in value or {}:
            check_hyperparameter_path(algo, f"{name}.{key}", f"{where}: {name}")
    policy_kwargs = (section.get("model") or {}).get("policy_kwargs")
    if policy_kwargs is None:
        return
    if not isinstance(policy_kwargs, Mapping):
        raise ValueError(f"{where}: model.policy_kwargs must be a mapping, got {policy_kwargs!r:.60}")
    for key in policy_kwargs:
        check_hyperparameter_path(algo, f"model.policy_kwargs.{key}", f"{where}: model.policy_kwargs",
                                  policy=section.get("policy"))
    if "activation_fn" in policy_kwargs:
        activation_class(policy_kwargs["activation_fn"], f"{where}: model.policy_kwargs.activation_fn")


def _parameters(callable_: Any, *skip: str) -> list[str]:
    import inspect  # noqa: PLC0415

    return [n for n in inspect.signature(callable_).parameters if n not in ("self", *skip)]


def check_hyperparameter_path(algo: str, path: str, where: str, policy: str | None = None) -> None:
    """Check that the dotted ``path`` of a yaml section names a hyperparameter training uses:
    ``model.KEY`` an argument of the SB3 algorithm (``model.policy_kwargs.KEY`` one of its
    policy), ``normalize.KEY`` one of ``VecNormalize``, ``wrapper.KEY`` a
    :class:`WrapperConfig` field.

    :param where: the prefix of the message (the option and the file).
    :param policy: the yaml's ``policy`` (for ``policy_kwargs``; default ``MlpPolicy``).
    :raises ValueError: naming ``where``, the key and the allowed keys.
    """
    head, _, rest = path.partition(".")
    key, _, deeper = rest.partition(".")
    if head == "wrapper":
        allowed = [f.name for f in dataclasses.fields(WrapperConfig)]
    elif head == "normalize":
        from stable_baselines3.common.vec_env import VecNormalize  # noqa: PLC0415

        allowed = _parameters(VecNormalize.__init__, "venv", "training")
    elif head == "model" and key == "policy_kwargs" and deeper:
        aliases = algo_class(algo).policy_aliases
        policy_class = aliases.get(policy or "MlpPolicy", aliases["MlpPolicy"])
        allowed = _parameters(policy_class.__init__, "observation_space", "action_space", "lr_schedule")
        key = deeper.partition(".")[0]
    elif head == "model":
        allowed = _parameters(algo_class(algo).__init__, *_NOT_MODEL_KWARGS)
    else:
        return  # the section names are checked by the callers
    if key not in allowed:
        raise ValueError(f"{where} has the unknown key {key!r} ({path}); allowed: {sorted(allowed)}")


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
    """Parallel envs; > 1 uses a ``LocalFirstVecEnv`` (a subprocess for each env but the first)."""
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
    checkpoint_freq: int | None = None
    """Policy steps between checkpoints (:mod:`fbmpc_gym.training.checkpoints`; one more at
    the end); None = none, and a run with a checkpoint in ``out_dir`` is not resumed."""
    env_id: str = ENV_ID
    """Gymnasium id of the training env (and of the yaml section read); default the latest
    version's."""
    position_weight: float | None = None
    """The training env's ``position_weight`` (1/m: ``reward_position = −w · ‖e_t‖``); None =
    the env's default (100 /m, 1 mm costs 0.1)."""
    force_weight: float | None = None
    """The training env's ``force_weight`` (1/N: ``reward_force = −w · |λn − λ̄|``); None = the
    env's default (0.02 /N, so 1 mm costs as much as 5 N). :data:`METRIC_FORCE_WEIGHT` makes
    1 N cost as much as 1 mm, the weighting of E_λ + E_P. The study metrics do not depend on
    the weights."""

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
        if self.checkpoint_freq is not None and (
            isinstance(self.checkpoint_freq, bool) or not isinstance(self.checkpoint_freq, int)
            or self.checkpoint_freq < 1
        ):
            raise ValueError(f"checkpoint_freq must be an int >= 1 or None, got {self.checkpoint_freq!r}")
        if self.wrapper is not None and not isinstance(self.wrapper, WrapperConfig):
            raise TypeError(f"wrapper must be a WrapperConfig or None, got {type(self.wrapper).__name__}")
        if not isinstance(self.torque_pid, bool):
            raise TypeError(f"torque_pid must be a bool, got {self.torque_pid!r}")
        for name in ("position_weight", "force_weight"):
            if getattr(self, name) is not None:
                check_real(name, getattr(self, name), 0.0)

    def env_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of ``gym.make`` for the training env (the reward weights only
        when set, so that the runs written before they existed keep their identity)."""
        kwargs: dict[str, Any] = {
            "state_variant": self.state_variant, "torque_pid": self.torque_pid, "preset": self.preset,
        }
        if self.tilt_deg is not None:
            kwargs["tilt_deg"] = self.tilt_deg
        for name in ("position_weight", "force_weight"):
            if getattr(self, name) is not None:
                kwargs[name] = float(getattr(self, name))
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
    """Training wall time, s (model construction to the end of ``learn``; over every resumed
    part with checkpoints)."""
    resumed_from: int | None = None
    """Policy steps of the checkpoint this call resumed from (the budget if the run was
    already trained to the end), None for a run trained from the start."""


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
                      monitor_file: str | None = None, append: bool = False,
                      env_id: str = ENV_ID) -> gym.Env:
    """One training env: ``gym.make(env_id)`` → :func:`wrap_env` → ``Monitor`` logging the
    reward terms → :class:`~fbmpc_gym.training.checkpoints.EpisodeLog` (what a resume
    replays). Module-level so that the subprocesses can unpickle it (via functools.partial).

    :param append: append to the monitor file (a resumed run) instead of starting it anew.
    """
    from stable_baselines3.common.monitor import Monitor  # noqa: PLC0415

    from fbmpc_gym.training.checkpoints import EpisodeLog  # noqa: PLC0415

    env = wrap_env(gym.make(env_id, **dict(env_kwargs)), wrapper)
    return EpisodeLog(Monitor(env, filename=monitor_file, info_keywords=EPISODE_REWARD_KEYS,
                              override_existing=not append))


def make_vec_env(config: TrainConfig, wrapper: WrapperConfig, normalize: Mapping[str, Any] | None,
                 monitor_dir: str | None = None, append: bool = False) -> Any:
    """``n_envs`` training envs in a ``DummyVecEnv`` or a ``LocalFirstVecEnv`` under
    ``VecNormalize(**normalize)`` (none if ``normalize`` is None), seeded ``config.seed + k``."""
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize  # noqa: PLC0415

    from fbmpc_gym.training.vec_env import LocalFirstVecEnv  # noqa: PLC0415

    fns = [
        functools.partial(
            make_training_env, config.env_kwargs(), wrapper,
            None if monitor_dir is None else os.path.join(monitor_dir, f"monitor_{k}"), append,
            config.env_id,
        )
        for k in range(config.n_envs)
    ]
    venv = LocalFirstVecEnv(fns) if config.n_envs > 1 else DummyVecEnv(fns)
    venv.seed(config.seed)
    return venv if normalize is None else VecNormalize(venv, **dict(normalize))


def _linear_schedule(initial: float) -> Any:
    """The zoo's ``lin_<v>``: ``v`` times the remaining progress (1 at the start, 0 at the end)."""
    def schedule(progress_remaining: float) -> float:
        return progress_remaining * initial

    return schedule


def _model_kwargs(algo: str, model: Mapping[str, Any], n_actions: int) -> dict[str, Any]:
    """Keyword arguments of the SB3 algorithm from the ``model`` of :func:`load_hyperparams`
    (the activation by name, ``lin_<v>`` schedules, the action noise)."""
    kwargs = {k: v for k, v in dict(model).items()}
    for key in ("learning_rate", "clip_range", "clip_range_vf"):
        value = kwargs.get(key)
        if isinstance(value, str):
            kind, _, number = value.partition("_")
            try:
                initial = float(number)
            except ValueError:
                initial = None
            if kind != "lin" or initial is None:
                raise ValueError(f"{key} must be a number or lin_<initial value>, got {value!r}")
            kwargs[key] = _linear_schedule(initial)
    if isinstance(kwargs.get("train_freq"), list):
        kwargs["train_freq"] = tuple(kwargs["train_freq"])
    policy_kwargs = dict(kwargs.pop("policy_kwargs", None) or {})
    if "activation_fn" in policy_kwargs:
        policy_kwargs["activation_fn"] = activation_class(policy_kwargs["activation_fn"])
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
    hp = load_hyperparams(config.algo, config.hyperparams_file, env_id=config.env_id)
    wrapper = config.wrapper
    if wrapper is None:
        wrapper = WrapperConfig(**dict(hp.get("wrapper") or {}))
    timesteps = config.timesteps if config.timesteps is not None else int(hp.get("n_timesteps", 10_000))
    return hp, wrapper, timesteps


RUN_IDENTITY: tuple[str, ...] = (
    "algo", "env_id", "env_kwargs", "seed", "n_envs", "timesteps", "wrapper", "policy",
    "normalize", "model", "n_threads", "evaluation",
)
"""The keys of ``config.yaml`` that make a run: a run directory whose ``config.yaml`` has
other values holds another run, which :func:`train` refuses to resume or overwrite."""


def _record(config: TrainConfig, hp: Mapping[str, Any], wrapper: WrapperConfig, timesteps: int,
            callbacks: Sequence[Any]) -> dict[str, Any]:
    """The run's ``config.yaml`` (without the versions and the status)."""
    policy = hp.get("policy", "MlpPolicy" if wrapper.observation == "flat" else "MultiInputPolicy")
    return {
        "algo": config.algo,
        "env_id": config.env_id,
        "env_kwargs": {k: list(v) if isinstance(v, tuple) else v for k, v in config.env_kwargs().items()},
        "state_variant": config.state_variant,
        "seed": config.seed,
        "n_envs": config.n_envs,
        "timesteps": timesteps,
        "env_steps": timesteps * wrapper.decimation,
        "policy_rate_hz": 1.0 / (CONTROL_DT * wrapper.decimation),
        "wrapper": wrapper.as_dict(),
        "policy": policy,
        "normalize": None if hp.get("normalize") is None else dict(hp["normalize"]),
        "model": dict(hp.get("model") or {}),
        "hyperparams_file": config.hyperparams_file or f"fbmpc_gym/training/hyperparams/{config.algo}.yaml",
        "n_threads": config.n_threads,
        "evaluation": [cb.run_identity() for cb in callbacks if hasattr(cb, "run_identity")] or None,
        "checkpoint_freq": config.checkpoint_freq,
    }


def run_state(config: TrainConfig, callbacks: Sequence[Any] = ()) -> str:
    """What :func:`train` will do in ``config.out_dir``, decided before anything is written:
    "done" (this run, trained to the end: left as it is), "resume" (this run, stopped after a
    checkpoint, and ``config.checkpoint_freq`` set) or "fresh" (train from the start: no run
    there, or one stopped before its first checkpoint, which holds nothing to resume).

    :raises ValueError: if ``out_dir`` holds another run that finished or has a checkpoint
        (a :data:`RUN_IDENTITY` key of its ``config.yaml`` differs), naming the keys and
        both values.
    """
    from fbmpc_gym.training.checkpoints import latest_checkpoint  # noqa: PLC0415

    out = Path(config.out_dir)
    path = out / CONFIG_FILE
    if not path.is_file():
        return "fresh"
    yaml = _yaml()
    try:
        theirs = yaml.safe_load(path.read_text())
    except yaml.YAMLError:
        theirs = None
    if not isinstance(theirs, Mapping):
        raise ValueError(f"--out: {out} has a {CONFIG_FILE} that is not a run's configuration; "
                         "give another directory")
    done = theirs.get("status") == "done" and (out / MODEL_FILE).is_file()
    checkpoint = latest_checkpoint(out) is not None
    if not (done or checkpoint):
        return "fresh"
    hp, wrapper, timesteps = resolve_settings(config)
    mine = yaml.safe_load(yaml.safe_dump(_record(config, hp, wrapper, timesteps, callbacks)))
    differ = [k for k in RUN_IDENTITY if mine.get(k) != theirs.get(k)]
    if differ:
        shown = "; ".join(f"{k}: {theirs.get(k)!r} there, {mine.get(k)!r} here" for k in differ[:3])
        raise ValueError(
            f"--out: {out} holds another training run ({shown}{'; ...' if len(differ) > 3 else ''}); "
            "the same command resumes it, give another directory for this one")
    if done:
        return "done"
    return "resume" if config.checkpoint_freq is not None else "fresh"


def _new_model(config: TrainConfig, record: Mapping[str, Any], venv: Any, tb_dir: str | None) -> Any:
    n_actions = int(np.prod(venv.action_space.shape))
    return algo_class(config.algo)(
        record["policy"], venv, seed=config.seed, verbose=config.verbose, tensorboard_log=tb_dir,
        device="cpu", **_model_kwargs(config.algo, record["model"], n_actions),
    )


def build_model(config: TrainConfig) -> Any:
    """The model :func:`train` would train, on its envs (no files written, nothing trained):
    to inspect its hyperparameters, policy and wrappers. Close ``model.get_env()`` after.
    """
    check_training_requirements()
    hp, wrapper, timesteps = resolve_settings(config)
    record = _record(config, hp, wrapper, timesteps, ())
    venv = make_vec_env(config, wrapper, record["normalize"])
    try:
        return _new_model(config, record, venv, None)
    except BaseException:
        venv.close()
        raise


def train(config: TrainConfig, callbacks: Sequence[Any] = ()) -> TrainResult:
    """Train one model and save it with its statistics and configuration (module docstring).

    With ``config.checkpoint_freq``, checkpoints are written while training
    (:mod:`fbmpc_gym.training.checkpoints`) and a run directory holding the same run
    (:func:`run_state`) is resumed from its last checkpoint, or left as it is if it was
    trained to the end.

    :param config: the run.
    :param callbacks: extra SB3 callbacks (e.g. the study-metrics evaluation of
        :mod:`fbmpc_gym.training.callbacks`); each may read ``train_info`` (a dict with
        ``out_dir``, ``wrapper``, ``config``) set on it before training. Those with
        ``run_identity()`` are part of the run's identity; those with ``checkpoint_state()``
        and ``restore_checkpoint(state)`` are saved in checkpoints and restored on resume.
    :return: paths, budget and wall time (over all the resumed parts).
    :raises ValueError: for bad hyperparameters, or an ``out_dir`` holding another run
        (before anything is written).
    :raises MissingExtraError: before anything is written, if a package training needs (or
        tensorboard, for ``tensorboard=True``) is missing.
    """
    check_training_requirements(tensorboard=config.tensorboard)
    import torch  # noqa: PLC0415
    from stable_baselines3.common.callbacks import CallbackList  # noqa: PLC0415

    import stable_baselines3  # noqa: PLC0415

    from fbmpc_gym.training.checkpoints import (  # noqa: PLC0415
        CHECKPOINTS_DIR,
        CheckpointCallback,
        latest_checkpoint,
    )

    torch.set_num_threads(config.n_threads)
    hp, wrapper, timesteps = resolve_settings(config)
    out = Path(config.out_dir)
    state = run_state(config, callbacks)
    record: dict[str, Any] = {
        **_record(config, hp, wrapper, timesteps, callbacks),
        "versions": {
            "python": platform.python_version(),
            "stable_baselines3": str(stable_baselines3.__version__),
            "torch": str(torch.__version__),
            "gymnasium": str(gym.__version__),
        },
        "status": "training",
    }
    if state == "done":
        done = _yaml().safe_load((out / CONFIG_FILE).read_text())
        steps = int(done["trained_timesteps"])
        return TrainResult(str(out), str(out / MODEL_FILE), str(out / STATS_FILE), steps,
                           steps * wrapper.decimation, float(done["wall_time_s"]), resumed_from=steps)
    checkpoint = latest_checkpoint(out) if state == "resume" else None
    out.mkdir(parents=True, exist_ok=True)
    if checkpoint is not None:
        checkpoint.prepare_files(out)
    elif (out / CHECKPOINTS_DIR).is_dir():  # of the same run, not resumed: trained anew
        shutil.rmtree(out / CHECKPOINTS_DIR)
    tb_dir = str(out / "tensorboard") if config.tensorboard else None
    normalize = record["normalize"]
    venv = make_vec_env(config, wrapper, normalize, monitor_dir=str(out), append=checkpoint is not None)
    stateful = [cb for cb in callbacks if hasattr(cb, "checkpoint_state")]
    _write_yaml(out / CONFIG_FILE, record)
    for cb in callbacks:
        cb.train_info = {"out_dir": str(out), "wrapper": wrapper, "config": config}
    start = time.perf_counter()
    wall_before = 0.0 if checkpoint is None else float(checkpoint.state["wall_time_s"])
    try:
        if checkpoint is None:
            model = _new_model(config, record, venv, tb_dir)
        else:
            checkpoint.restore_envs(venv)
            model = algo_class(config.algo).load(
                checkpoint.model_path, env=venv, device="cpu", force_reset=False,
                tensorboard_log=tb_dir, verbose=config.verbose)
            checkpoint.restore_model(model)
            for cb, cb_state in zip(stateful, checkpoint.state["callbacks"]):
                cb.restore_checkpoint(cb_state)
        if tb_dir is None:
            # SB3's default logger makes a /tmp/SB3-<date> folder per run; log into out_dir
            from stable_baselines3.common.logger import configure  # noqa: PLC0415

            model.set_logger(configure(str(out), ["csv"] + (["stdout"] if config.verbose else [])))
            if checkpoint is not None:
                checkpoint.restore_progress(model, out)
        saver = CheckpointCallback(out, config.checkpoint_freq, venv, stateful, resumed=checkpoint,
                                   wall_before=wall_before - (time.perf_counter() - start))
        everything = list(callbacks) + ([_progress_callback()] if config.progress_bar else [])
        if config.checkpoint_freq is not None:
            everything.append(saver)  # last: it sees the others' states after their hooks
        model.learn(
            total_timesteps=timesteps - int(model.num_timesteps),
            callback=CallbackList(everything) if everything else None,
            tb_log_name=config.algo, reset_num_timesteps=checkpoint is None,
        )
        wall = wall_before + time.perf_counter() - start
        model.save(out / MODEL_FILE)
        if normalize is not None:
            ObservationNormalizer.from_vecnormalize(venv).save(out / STATS_FILE)
        elif (out / STATS_FILE).exists():
            (out / STATS_FILE).unlink()
    finally:
        venv.close()
    record.update({
        "status": "done",
        "wall_time_s": round(wall, 1),
        "trained_timesteps": int(model.num_timesteps),
        "trained_env_steps": int(model.num_timesteps) * wrapper.decimation,
    })
    if checkpoint is not None:
        record["resumed_from"] = checkpoint.step
    _write_yaml(out / CONFIG_FILE, record)
    return TrainResult(str(out), str(out / MODEL_FILE), str(out / STATS_FILE),
                       int(model.num_timesteps), int(model.num_timesteps) * wrapper.decimation, wall,
                       resumed_from=None if checkpoint is None else checkpoint.step)
