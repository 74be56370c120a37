"""Learned baselines at inference: a trained stable-baselines3 SAC, TD3 or PPO model loaded
back as a policy with the agents' ``predict`` API. Training lives in
:mod:`fbmpc_gym.training`.

Files of a run directory (written by :func:`fbmpc_gym.training.train`):

=====================  ==========================================================================
``model.zip``          the SB3 model at the end of training
``vecnormalize.json``  its VecNormalize statistics (observation and return mean/variance), plain
                       JSON written and read by :class:`ObservationNormalizer` (no pickle)
``config.yaml``        training configuration, hyperparameters, budget, seed, wall time, versions
=====================  ==========================================================================

Loading (:func:`load_policy`, ``fbmpc study --controllers sac:DIR``): :class:`SB3Policy`
reads the three files, rebuilds the same action map, decimation and observation transform
from ``config.yaml``, and maps the *raw* env's Dict observation to the raw desired torque
(N·m), so it is scored by the study harness like any other agent.

Trust: SB3's ``model.zip`` stores the objects it cannot write as JSON (spaces, schedules,
the policy class, buffers) as cloudpickle, and SB3 unpickles them on load, which runs code
from the file. :func:`load_policy` unpickles nothing by default: it passes SB3 a replacement
for every pickled entry (``custom_objects``): the policy class and its keyword arguments from
``config.yaml``, the spaces of the env wrapped as in training (checked against the shapes SB3
writes beside them), neutral values for the training state. A ``model.zip`` with a pickled
entry it does not know is refused (:func:`check_model_zip`). The weights are read by
``torch.load(weights_only=True)``. Our statistics file is plain JSON; run directories written
before it have a pickled ``vecnormalize.pkl``. ``allow_pickle=True`` (``fbmpc study
--allow-pickle``, or ``FBMPC_ALLOW_PICKLE=1``) loads both as SB3 does: for files you trust.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from importlib import resources
from pathlib import Path
from typing import Any, Literal, Mapping

import gymnasium as gym
import numpy as np

from fbmpc_gym.agents.policy import BatchedPolicy
from fbmpc_gym.agents.wrappers import ActionMap, WrapperConfig

__all__ = [
    "ALGOS",
    "ALLOW_PICKLE_ENV",
    "ACTIVATIONS",
    "CONFIG_FILE",
    "LEGACY_STATS_FILE",
    "MODEL_FILE",
    "STATS_FILE",
    "MissingExtraError",
    "ObservationNormalizer",
    "RunningStats",
    "SB3Policy",
    "SB3PolicyLoader",
    "activation_class",
    "algo_class",
    "check_model_zip",
    "load_policy",
    "model_data",
    "pickled_entries",
    "pretrained_dir",
    "read_run_config",
]

Algo = Literal["sac", "td3", "ppo"]
ALGOS: tuple[str, ...] = ("sac", "td3", "ppo")
"""The SB3 algorithms a run directory may hold."""
MODEL_FILE = "model.zip"
"""Name of the SB3 model file in a run directory."""
STATS_FILE = "vecnormalize.json"
"""Name of the VecNormalize statistics file (plain JSON), next to the model."""
LEGACY_STATS_FILE = "vecnormalize.pkl"
"""The pickled statistics of run directories written before :data:`STATS_FILE`; read only
with ``allow_pickle=True``."""
ALLOW_PICKLE_ENV = "FBMPC_ALLOW_PICKLE"
"""Environment variable: ``1`` lets ``"sac:PATH"``-style controllers read a
:data:`LEGACY_STATS_FILE` (what ``fbmpc study --allow-pickle`` sets)."""
CONFIG_FILE = "config.yaml"
"""Name of the training-configuration file, next to the model."""


class MissingExtraError(ImportError):
    """An optional dependency is not installed; the message names the package and the
    ``pip install`` that brings it."""


def _yaml() -> Any:
    try:
        import yaml  # noqa: PLC0415
    except ImportError as exc:  # pragma: no cover - depends on the install
        raise MissingExtraError("training needs pyyaml: pip install 'fbmpc-gym[rl]'") from exc
    return yaml


# --------------------------------------------------------------------------- statistics
_STATS_FORMAT = "fbmpc-vecnormalize-1"


@dataclasses.dataclass(frozen=True)
class RunningStats:
    """Running mean and variance of a stream (SB3's ``RunningMeanStd``), in the stream's unit
    (variance in its square)."""

    mean: np.ndarray
    """Mean, float64, the stream's shape."""
    var: np.ndarray
    """Variance, float64, same shape, >= 0."""
    count: float
    """Number of samples seen (SB3 starts it at 1e-4)."""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready: the arrays as (nested) lists of floats."""
        return {"mean": self.mean.tolist(), "var": self.var.tolist(), "count": float(self.count)}

    @classmethod
    def from_dict(cls, data: Any, where: str) -> "RunningStats":
        """Read :meth:`as_dict`'s output.

        :raises ValueError: naming ``where`` if a field is missing or not finite, the shapes
            differ or a variance is negative.
        """
        if not isinstance(data, Mapping) or set(data) != {"mean", "var", "count"}:
            raise ValueError(f"{where} must be an object with mean, var and count, got {data!r:.80}")
        try:
            mean = np.array(data["mean"], dtype=np.float64)
            var = np.array(data["var"], dtype=np.float64)
            count = float(data["count"])
        except (TypeError, ValueError):
            raise ValueError(f"{where}: mean, var and count must be numbers") from None
        if mean.shape != var.shape:
            raise ValueError(f"{where}: mean has shape {mean.shape} but var {var.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(var)) and math.isfinite(count)):
            raise ValueError(f"{where}: mean, var and count must be finite")
        if np.any(var < 0) or count <= 0:
            raise ValueError(f"{where}: var must be >= 0 and count > 0")
        return cls(mean, var, count)

    @classmethod
    def of(cls, rms: Any) -> "RunningStats":
        """A copy of an SB3 ``RunningMeanStd``."""
        return cls(np.array(rms.mean, dtype=np.float64), np.array(rms.var, dtype=np.float64), float(rms.count))


@dataclasses.dataclass(frozen=True)
class ObservationNormalizer:
    """The statistics of a ``VecNormalize`` and its observation transform, without SB3 or
    pickle: saved as plain JSON (:meth:`save`, :meth:`load`).

    :meth:`normalize_obs` is ``VecNormalize.normalize_obs`` (``training=False``): per
    normalized entry ``clip((obs − mean) / sqrt(var + epsilon), −clip_obs, clip_obs)`` as
    float32.
    """

    obs_rms: RunningStats | dict[str, RunningStats] | None
    """Observation statistics: one for a flat observation, one per key of a Dict one, None
    when ``norm_obs`` is off."""
    ret_rms: RunningStats
    """Statistics of the discounted return (reward normalization, training only)."""
    norm_obs: bool = True
    """Whether observations are normalized."""
    norm_reward: bool = True
    """Whether rewards were normalized in training."""
    clip_obs: float = 10.0
    """Bound of the normalized observation, in standard deviations."""
    clip_reward: float = 10.0
    """Bound of the normalized reward."""
    gamma: float = 0.99
    """Discount of the return statistics."""
    epsilon: float = 1e-8
    """Added to the variance before the square root."""
    norm_obs_keys: tuple[str, ...] | None = None
    """Keys of a Dict observation that are normalized (None for a flat observation)."""

    @classmethod
    def from_vecnormalize(cls, venv: Any) -> "ObservationNormalizer":
        """A copy of the statistics of an SB3 ``VecNormalize``."""
        rms = getattr(venv, "obs_rms", None) if venv.norm_obs else None
        if isinstance(rms, dict):
            obs_rms: Any = {k: RunningStats.of(v) for k, v in rms.items()}
        else:
            obs_rms = None if rms is None else RunningStats.of(rms)
        keys = getattr(venv, "norm_obs_keys", None)
        return cls(
            obs_rms, RunningStats.of(venv.ret_rms), bool(venv.norm_obs), bool(venv.norm_reward),
            float(venv.clip_obs), float(venv.clip_reward), float(venv.gamma), float(venv.epsilon),
            tuple(keys) if isinstance(rms, dict) and keys is not None else None,
        )

    def normalize_obs(self, obs: np.ndarray | Mapping[str, np.ndarray]) -> Any:
        """The normalized observation (a copy; a Dict keeps its unnormalized keys)."""
        if not self.norm_obs or self.obs_rms is None:
            return obs

        def one(x: Any, s: RunningStats) -> np.ndarray:
            z = (np.asarray(x) - s.mean) / np.sqrt(s.var + self.epsilon)
            return np.clip(z, -self.clip_obs, self.clip_obs).astype(np.float32)

        if isinstance(self.obs_rms, dict):
            if not isinstance(obs, Mapping):
                raise ValueError("obs must be a dict of arrays for statistics of a Dict observation")
            out = {k: np.array(v, copy=True) for k, v in obs.items()}
            for key in self.norm_obs_keys or tuple(self.obs_rms):
                out[key] = one(obs[key], self.obs_rms[key])
            return out
        return one(obs, self.obs_rms)

    def as_dict(self) -> dict[str, Any]:
        """The JSON document :meth:`save` writes."""
        obs: Any = None
        if isinstance(self.obs_rms, dict):
            obs = {"by_key": {k: v.as_dict() for k, v in self.obs_rms.items()}}
        elif self.obs_rms is not None:
            obs = self.obs_rms.as_dict()
        return {
            "format": _STATS_FORMAT, "norm_obs": self.norm_obs, "norm_reward": self.norm_reward,
            "clip_obs": self.clip_obs, "clip_reward": self.clip_reward, "gamma": self.gamma,
            "epsilon": self.epsilon,
            "norm_obs_keys": None if self.norm_obs_keys is None else list(self.norm_obs_keys),
            "obs_rms": obs, "ret_rms": self.ret_rms.as_dict(),
        }

    def save(self, path: str | os.PathLike) -> Path:
        """Write the statistics as JSON (atomically; floats round-trip exactly)."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text(json.dumps(self.as_dict(), indent=1, allow_nan=False))
        os.replace(tmp, path)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike, *, allow_pickle: bool = False) -> "ObservationNormalizer":
        """Read statistics written by :meth:`save`, or, with ``allow_pickle``, a pickled SB3
        ``VecNormalize`` (``*.pkl``; unpickling runs code from the file: trusted files only).

        :raises ValueError: for a malformed file (naming the file and the field), or a
            ``.pkl`` without ``allow_pickle``.
        """
        path = Path(path)
        if path.suffix == ".pkl":
            if not allow_pickle:
                raise ValueError(
                    f"path: {path} is a pickle, and unpickling runs code from the file; pass "
                    f"allow_pickle=True (fbmpc --allow-pickle, or {ALLOW_PICKLE_ENV}=1) only for a "
                    "file you trust"
                )
            import pickle  # noqa: PLC0415 - only behind allow_pickle

            with open(path, "rb") as handle:
                return cls.from_vecnormalize(pickle.load(handle))  # noqa: S301
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"path: {path} is not valid JSON ({exc})") from None
        if not isinstance(data, dict) or data.get("format") != _STATS_FORMAT:
            raise ValueError(f"path: {path} is not a statistics file of format {_STATS_FORMAT!r}")
        fields = {"format", "norm_obs", "norm_reward", "clip_obs", "clip_reward", "gamma", "epsilon",
                  "norm_obs_keys", "obs_rms", "ret_rms"}
        if set(data) != fields:
            raise ValueError(f"path: {path} must have exactly the fields {sorted(fields)}, got {sorted(data)}")
        for name in ("norm_obs", "norm_reward"):
            if not isinstance(data[name], bool):
                raise ValueError(f"path: {path}: {name} must be true or false, got {data[name]!r}")
        for name in ("clip_obs", "clip_reward", "gamma", "epsilon"):
            value = data[name]
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise ValueError(f"path: {path}: {name} must be a number >= 0, got {value!r}")
        raw = data["obs_rms"]
        obs: Any = None
        if isinstance(raw, dict) and "by_key" in raw:
            obs = {str(k): RunningStats.from_dict(v, f"{path}: obs_rms[{k!r}]") for k, v in raw["by_key"].items()}
        elif raw is not None:
            obs = RunningStats.from_dict(raw, f"{path}: obs_rms")
        keys = data["norm_obs_keys"]
        if keys is not None and (not isinstance(obs, dict) or not set(keys) <= set(obs)):
            raise ValueError(f"path: {path}: norm_obs_keys {keys!r} must be keys of obs_rms")
        return cls(
            obs, RunningStats.from_dict(data["ret_rms"], f"{path}: ret_rms"), data["norm_obs"],
            data["norm_reward"], float(data["clip_obs"]), float(data["clip_reward"]),
            float(data["gamma"]), float(data["epsilon"]), None if keys is None else tuple(keys),
        )


def algo_class(algo: str) -> Any:
    """The SB3 class of ``algo`` (one of :data:`ALGOS`)."""
    import stable_baselines3 as sb3  # noqa: PLC0415

    return {"sac": sb3.SAC, "td3": sb3.TD3, "ppo": sb3.PPO}[algo]


# --------------------------------------------------------------------------- loading
def pretrained_dir(name: str = "ppo_force") -> Path:
    """Directory of a pretrained agent shipped with the package (``fbmpc_gym/pretrained``):
    ``ppo_force``, or an agent of an earlier env version, ``v0/ppo_force``.

    :raises ValueError: naming the shipped agents if ``name`` is not one.
    """
    root = Path(str(resources.files("fbmpc_gym").joinpath("pretrained")))
    path = root / name
    if not (path / MODEL_FILE).exists():
        shipped = sorted(str(p.parent.relative_to(root)) for p in root.rglob(MODEL_FILE)) if root.exists() else []
        raise ValueError(f"name must be a shipped pretrained agent {shipped}, got {name!r}")
    return path


def _run_dir(path: str | os.PathLike) -> Path:
    p = Path(path)
    if p.suffix == ".zip":
        p = p.parent
    if not (p / MODEL_FILE).exists():
        raise ValueError(
            f"path must be a training run directory (with {MODEL_FILE}, {STATS_FILE} and "
            f"{CONFIG_FILE}) or its {MODEL_FILE}, got {str(path)!r}"
        )
    return p


def _allow_pickle_from_env() -> bool:
    return os.environ.get(ALLOW_PICKLE_ENV, "") == "1"


def _stats_path(run: Path, allow_pickle: bool) -> Path | None:
    """The statistics file of a run directory, None if it has none.

    :raises ValueError: if it has only the pickled legacy file and ``allow_pickle`` is False.
    """
    if (run / STATS_FILE).exists():
        return run / STATS_FILE
    if not (run / LEGACY_STATS_FILE).exists():
        return None
    if not allow_pickle:
        raise ValueError(
            f"path: {str(run)!r} has only the pickled statistics {LEGACY_STATS_FILE} (written "
            f"before {STATS_FILE}), and unpickling runs code from the file. If you trust it, "
            f"pass allow_pickle=True (fbmpc study/episode --allow-pickle, or {ALLOW_PICKLE_ENV}=1), "
            f"or convert it once: ObservationNormalizer.load(PATH/{LEGACY_STATS_FILE!r}, "
            f"allow_pickle=True).save(PATH/{STATS_FILE!r})"
        )
    return run / LEGACY_STATS_FILE


# --------------------------------------------------------------------------- model.zip
_MODEL_MEMBERS = ("data", "policy.pth")
"""The members of an SB3 ``model.zip`` that loading needs."""
_REBUILT_ENTRIES = ("policy_class", "policy_kwargs", "observation_space", "action_space")
"""Pickled ``data`` entries that inference needs, rebuilt from ``config.yaml`` and the env."""
_TRAINING_ENTRIES = ("lr_schedule", "learning_rate", "clip_range", "clip_range_vf", "_last_obs",
                     "_last_episode_starts", "_last_original_obs", "ep_info_buffer",
                     "ep_success_buffer", "rollout_buffer_class", "replay_buffer_class",
                     "action_noise", "train_freq")
"""Pickled ``data`` entries of training state, replaced by neutral values at inference."""
ACTIVATIONS: tuple[str, ...] = ("ReLU", "Tanh", "ELU", "LeakyReLU", "SiLU", "GELU", "Sigmoid", "Softplus")
"""``torch.nn`` activations that ``policy_kwargs.activation_fn`` of a hyperparameter yaml (and
so of a run's ``config.yaml``) may name: ``nn.Tanh`` (the zoo's spelling) or ``tanh``."""


def activation_class(name: Any, where: str = "policy_kwargs.activation_fn") -> Any:
    """The ``torch.nn`` class that ``name`` (``nn.Tanh`` or ``tanh``) names.

    :raises ValueError: naming ``where`` and the activations for another value.
    """
    import torch  # noqa: PLC0415

    by_name = {a.lower(): a for a in ACTIVATIONS}
    text = str(name)
    key = text[3:] if text.startswith("nn.") else by_name.get(text, "")
    if key not in ACTIVATIONS:
        raise ValueError(f"{where} must be nn.<activation> or its lower-case name, one of "
                         f"{', '.join(ACTIVATIONS)}, got {name!r}")
    return getattr(torch.nn, key)


def model_data(path: str | os.PathLike) -> dict[str, Any]:
    """The ``data`` entries of an SB3 ``model.zip`` (JSON; pickled entries stay base64 text),
    after checking that the archive is whole.

    :raises ValueError: naming the file if it is not a zip archive, is truncated or corrupt,
        or lacks the members SB3 loads.
    """
    import zipfile  # noqa: PLC0415

    path = Path(path)
    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            missing = [m for m in _MODEL_MEMBERS if m not in names]
            bad = None if missing else archive.testzip()  # each member's CRC
            data = None if missing or bad else json.loads(archive.read("data"))
    except (zipfile.BadZipFile, EOFError, OSError, UnicodeDecodeError, ValueError) as exc:
        why = str(exc)
    else:
        why = (f"no {' and no '.join(missing)} in it" if missing
               else f"member {bad!r} fails its CRC check" if bad else "")
    if why:
        raise ValueError(f"path: {path} is not a readable SB3 model.zip (truncated or corrupt: "
                         f"{why})")
    if not isinstance(data, dict):
        raise ValueError(f"path: {path} is not a readable SB3 model.zip (its data is not a JSON "
                         "object)")
    return data


def pickled_entries(data: Mapping[str, Any]) -> list[str]:
    """The ``data`` entries of a ``model.zip`` that SB3 would unpickle (cloudpickle)."""
    return [k for k, v in data.items() if isinstance(v, Mapping) and ":serialized:" in v]


def check_model_zip(path: str | os.PathLike, allow_pickle: bool) -> dict[str, Any]:
    """:func:`model_data`, and without ``allow_pickle`` a refusal of pickled entries that are
    neither rebuilt nor training state (:func:`load_policy` loads the rest without pickle).

    :raises ValueError: naming the file and the entries.
    """
    data = model_data(path)
    unknown = [k for k in pickled_entries(data) if k not in (*_REBUILT_ENTRIES, *_TRAINING_ENTRIES)]
    if unknown and not allow_pickle:
        raise ValueError(
            f"path: {path} stores the entries {unknown} as pickles, which SB3 would unpickle, "
            f"running code from the file; pass allow_pickle=True (fbmpc --allow-pickle, or "
            f"{ALLOW_PICKLE_ENV}=1) only for a model you trust")
    return data


def _shape_and_dtype(entry: Any) -> tuple[tuple[int, ...], str] | None:
    """The ``_shape`` and ``dtype`` SB3 writes beside a pickled Box space, if any."""
    if isinstance(entry, Mapping) and isinstance(entry.get("_shape"), list) and "dtype" in entry:
        return tuple(entry["_shape"]), str(entry["dtype"])
    return None


def _inference_objects(data: Mapping[str, Any], path: Path, algo: str, config: Mapping[str, Any],
                       wrapper: WrapperConfig, env: Any) -> dict[str, Any]:
    """SB3 ``custom_objects`` that replace every pickled entry of ``data``: the spaces of the
    env wrapped as in training, the policy class and keyword arguments of ``config.yaml``, and
    neutral values for the training state (schedules, buffers, last observations)."""
    raw = env.unwrapped.observation_space
    # the training wrappers (wrap_env) keep the observation space, then flatten it or not
    observation_space = gym.spaces.flatten_space(raw) if wrapper.observation == "flat" else raw
    cls = algo_class(algo)
    policy = config.get("policy") or ("MlpPolicy" if wrapper.observation == "flat" else "MultiInputPolicy")
    if policy not in cls.policy_aliases:
        raise ValueError(f"path: {path.parent / CONFIG_FILE} names the policy {policy!r}; "
                         f"{algo} has {sorted(cls.policy_aliases)}")
    policy_kwargs = dict((config.get("model") or {}).get("policy_kwargs") or {})
    if "activation_fn" in policy_kwargs:
        policy_kwargs["activation_fn"] = activation_class(
            policy_kwargs["activation_fn"], f"{path.parent / CONFIG_FILE}: policy_kwargs.activation_fn")
    objects: dict[str, Any] = {
        "policy_class": cls.policy_aliases[policy], "policy_kwargs": policy_kwargs,
        "observation_space": observation_space,
        "action_space": ActionMap(env, wrapper).action_space,
    }
    for name in ("observation_space", "action_space"):
        saved = _shape_and_dtype(data.get(name))
        space = objects[name]
        ours = (tuple(space.shape), str(space.dtype)) if isinstance(space, gym.spaces.Box) else None
        if saved is not None and ours is not None and saved != ours:
            raise ValueError(f"path: {path} was trained with the {name} of shape {saved[0]} and "
                             f"dtype {saved[1]}; this env wrapped as in {CONFIG_FILE} gives {ours}")
    neutral = {"clip_range": float((config.get("model") or {}).get("clip_range", 0.2)),
               "lr_schedule": 0.0, "learning_rate": 0.0, "train_freq": 1}
    for name in pickled_entries(data):
        if name not in objects:
            objects[name] = neutral.get(name)
    return {k: v for k, v in objects.items() if k in data}


def read_run_config(path: str | os.PathLike) -> dict[str, Any]:
    """The ``config.yaml`` of a run directory (or of the directory of a ``model.zip``)."""
    return dict(_yaml().safe_load((_run_dir(path) / CONFIG_FILE).read_text()))


class SB3Policy(BatchedPolicy):
    """A trained SB3 model as a policy of the *raw* polishing env, with the agents' API.

    ``predict(obs, state, episode_start, deterministic)`` takes the raw env's Dict
    observation (one or a batch) and returns desired joint torques, N·m, shape (nq,) or
    (n_envs, nq). Every ``decimation`` env steps (counted from ``episode_start``) it
    transforms the observation as in training (flatten, VecNormalize statistics with
    ``training=False``), queries the model, and holds that normalized action; at every env
    step the :class:`~fbmpc_gym.agents.wrappers.ActionMap` turns the held action into τd
    from the current observation.

    :param model: the SB3 model (``SAC``, ``TD3`` or ``PPO``).
    :param vecnormalize: what normalizes observations (``normalize_obs(obs)``): an
        :class:`ObservationNormalizer`, a live ``VecNormalize``, or None for none.
    :param wrapper: the wrapper configuration used in training.
    :param env: the raw polishing env it will run on (robot, task, spaces).
    :param algo: name for humans ("sac", "td3", "ppo").
    """

    def __init__(self, model: Any, vecnormalize: Any, wrapper: WrapperConfig, env: Any,
                 algo: str = "") -> None:
        self.model = model
        self.vecnormalize = vecnormalize
        self.wrapper = wrapper
        self.algo = algo
        self.action_map = ActionMap(env, wrapper)
        self.nq = self.action_map.nq
        self.observation_space = env.unwrapped.observation_space
        self._held: dict[int, tuple[int, np.ndarray]] = {}
        self._deterministic = True

    def _forget(self, i: int | None) -> None:
        if i is None:
            self._held.clear()
        else:
            self._held.pop(i, None)

    def _model_input(self, obs_i: Mapping[str, np.ndarray]) -> Any:
        if self.wrapper.observation == "flat":
            x: Any = gym.spaces.flatten(self.observation_space, obs_i)[None, :]
        else:
            x = {k: np.asarray(v, dtype=float)[None, :] for k, v in obs_i.items()}
        if self.vecnormalize is not None:
            x = self.vecnormalize.normalize_obs(x)
        return x

    def _act(self, obs: Mapping[str, np.ndarray], i: int) -> np.ndarray:
        obs_i = {k: v[i] for k, v in obs.items()}
        count, action = self._held.get(i, (0, None))
        if action is None or count % self.wrapper.decimation == 0:
            out, _ = self.model.predict(self._model_input(obs_i), deterministic=self._deterministic)
            action = np.asarray(out, dtype=float).reshape(-1)
        self._held[i] = (count + 1, action)
        return self.action_map.torque(obs_i, action)

    def predict(self, observation: Mapping[str, np.ndarray], state: Any = None,
                episode_start: np.ndarray | None = None, deterministic: bool = True
                ) -> tuple[np.ndarray, Any]:
        """See :meth:`BatchedPolicy.predict`; ``deterministic`` selects the model's mean action."""
        self._deterministic = bool(deterministic)
        return super().predict(observation, state, episode_start, deterministic)


def load_policy(path: str | os.PathLike, env: Any, algo: str | None = None, *,
                allow_pickle: bool = False) -> SB3Policy:
    """Load a training run (``model.zip`` + ``vecnormalize.json`` + ``config.yaml``) as an
    :class:`SB3Policy` for the raw ``env``.

    Nothing is unpickled without ``allow_pickle`` (module docstring, Trust).

    :param path: the run directory or its ``model.zip``.
    :param env: the raw polishing env (its ``state_variant`` must match the training one).
    :param algo: "sac", "td3" or "ppo"; None = the one in ``config.yaml``.
    :param allow_pickle: let SB3 unpickle the pickled entries of ``model.zip``, and read a
        run's legacy pickled ``vecnormalize.pkl`` when it has no ``vecnormalize.json``
        (unpickling runs code from the file).
    :raises ValueError: if the files are missing, ``model.zip`` is truncated or corrupt,
        ``algo`` disagrees with the run, the env's state variant or spaces differ from the
        training ones, or, without ``allow_pickle``, the run has only pickled statistics or
        ``model.zip`` pickled entries that are not rebuilt.
    """
    import torch  # noqa: PLC0415

    torch.set_num_threads(1)
    run = _run_dir(path)
    config = read_run_config(run)
    trained = config.get("algo")
    if algo is not None and algo != trained:
        raise ValueError(f"algo must match the run's algorithm {trained!r}, got {algo!r} for {str(run)!r}")
    variant = getattr(env.unwrapped, "state_variant", None)
    if variant != config["state_variant"]:
        raise ValueError(
            f"env: the model was trained on state_variant={config['state_variant']!r}, the env has "
            f"{variant!r}; make the env with state_variant={config['state_variant']!r}"
        )
    stats = _stats_path(run, allow_pickle)
    normalizer = None if stats is None else ObservationNormalizer.load(stats, allow_pickle=allow_pickle)
    wrapper = WrapperConfig(**config["wrapper"])
    if wrapper.observation == "flat" and normalizer is not None and isinstance(normalizer.obs_rms, RunningStats):
        size = gym.spaces.flatdim(env.unwrapped.observation_space)
        if normalizer.obs_rms.mean.shape != (size,):
            raise ValueError(
                f"path: the statistics in {stats} are for observations of shape "
                f"{normalizer.obs_rms.mean.shape}, the env's flattened observation has ({size},)"
            )
    data = check_model_zip(run / MODEL_FILE, allow_pickle)
    # Without allow_pickle every pickled entry is replaced (custom_objects are not unpickled).
    custom = None if allow_pickle else _inference_objects(data, run / MODEL_FILE, trained, config,
                                                          wrapper, env)
    model = algo_class(trained).load(str(run / MODEL_FILE), device="cpu", custom_objects=custom)
    return SB3Policy(model, normalizer, wrapper, env, algo=trained)


@dataclasses.dataclass(frozen=True)
class SB3PolicyLoader:
    """A picklable ``factory(env) -> SB3Policy`` for the study harness (controller names
    ``"sac:PATH"``; ``PATH`` = a run directory, its ``model.zip``, or ``pretrained`` /
    ``pretrained/NAME`` for an agent shipped with the package)."""

    algo: str
    """"sac", "td3" or "ppo"."""
    path: str
    """The run directory."""
    allow_pickle: bool = False
    """Read a legacy pickled ``vecnormalize.pkl`` (see :func:`load_policy`)."""

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise ValueError(f"algo must be one of {ALGOS}, got {self.algo!r}")

    @classmethod
    def from_argument(cls, algo: str, argument: str, allow_pickle: bool | None = None) -> "SB3PolicyLoader":
        """Resolve ``argument`` (a path, ``pretrained`` or ``pretrained/NAME``).

        :param allow_pickle: None = whether :data:`ALLOW_PICKLE_ENV` is ``1``.
        :raises ValueError: if the run has only pickled statistics, or its ``model.zip``
            pickled entries it cannot load without pickle, and pickle is not allowed, or the
            ``model.zip`` is truncated or corrupt (here, before a study starts, rather than in
            every run).
        """
        if allow_pickle is None:
            allow_pickle = _allow_pickle_from_env()
        if argument == "pretrained" or argument.startswith("pretrained/"):
            run = pretrained_dir(argument.partition("/")[2] or f"{algo}_force")
        else:
            run = _run_dir(argument)
        _stats_path(run, allow_pickle)
        check_model_zip(run / MODEL_FILE, allow_pickle)
        return cls(algo, str(run), allow_pickle)

    @property
    def state_variant(self) -> str:
        """The state variant the model was trained on."""
        return str(read_run_config(self.path)["state_variant"])

    def model_digest(self) -> str:
        """The SHA-256 of the run's ``model.zip`` (hex): which model a saved run used."""
        digest = hashlib.sha256()
        with open(Path(self.path) / MODEL_FILE, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
        return digest.hexdigest()

    def __call__(self, env: Any) -> SB3Policy:
        return load_policy(self.path, env, algo=self.algo, allow_pickle=self.allow_pickle)

