"""Checkpoints of a training run, and resuming from them with the same curve.

A checkpoint is a directory ``OUT/checkpoints/step_<T>/`` (``T`` = policy steps trained),
written as ``step_<T>.tmp`` and renamed when complete; ``OUT/checkpoints/latest.json`` (written
to a temporary file, then renamed) names the last complete one, and the older ones are removed
after it moved. Its files:

==================== =======================================================================
``model.zip``        SB3's ``save``: the parameters, the optimizer states, the counters
                     (``num_timesteps``, ``_n_updates``, the episode-info buffer) and the
                     last observation the policy saw
``state.json``       the RNG states (torch's as bytes in ``arrays.npz``; numpy's global
                     MT19937, Python's ``random``, the action space's generator), the
                     ``VecNormalize`` statistics, each env's current episode (reset seed or
                     generator state, options), the callbacks' states (the evaluation log),
                     the sizes of ``monitor_<k>.monitor.csv`` and ``progress.csv``, the
                     training wall time so far
``progress.csv``     a copy of SB3's log at the checkpoint
``arrays.npz``       the arrays of those (no pickle): torch's RNG state, numpy's key, the
                     ``VecNormalize`` running returns, each env's actions since its reset and
                     last observation, and for SAC/TD3 the replay buffer
==================== =======================================================================

It is taken at the start of a rollout (after the update that ended the previous one), when
``num_timesteps`` has reached the next multiple of ``checkpoint_freq`` policy steps, and at the
end of training: for PPO the first rollout boundary at or after each multiple.

Resume: the model is loaded with the envs of the run directory (``force_reset=False``), each
env *replays* its current episode (the recorded reset, then the recorded actions: the
simulation is deterministic, so it ends in the state it had, which is checked against the
recorded observation bit for bit), the ``VecNormalize`` statistics, the replay buffer and the
callbacks' states are put back, the monitor and progress files are cut to their length at the
checkpoint and appended to, and the RNG states are restored at the first rollout start, where
they were taken. The continued run then draws, steps and updates exactly as the uninterrupted
one.
"""

from __future__ import annotations

import json
import os
import random
import shutil
import time
from pathlib import Path
from typing import Any, Mapping, Sequence

import gymnasium as gym
import numpy as np

__all__ = [
    "CHECKPOINTS_DIR",
    "LATEST_FILE",
    "Checkpoint",
    "CheckpointCallback",
    "EpisodeLog",
    "latest_checkpoint",
]

CHECKPOINTS_DIR = "checkpoints"
"""Directory of the checkpoints in a run directory."""
LATEST_FILE = "latest.json"
"""In :data:`CHECKPOINTS_DIR`: ``{"step": T, "dir": "step_<T>"}`` of the last complete one."""
_FORMAT = "fbmpc-checkpoint-1"


# --------------------------------------------------------------------------- generators
def generator_state(generator: np.random.Generator) -> dict[str, Any]:
    """A numpy ``Generator`` as JSON: its bit generator's state and its seed sequence (whose
    spawn counter ``Generator.spawn`` advances, and which the bit generator's state omits)."""
    bits = generator.bit_generator
    seq = bits.seed_seq
    return {
        "bit_generator": type(bits).__name__, "state": bits.state,
        "seed_seq": {"entropy": seq.entropy, "spawn_key": list(seq.spawn_key),
                     "pool_size": seq.pool_size, "n_children_spawned": seq.n_children_spawned},
    }


def generator_from_state(state: Mapping[str, Any]) -> np.random.Generator:
    """The generator :func:`generator_state` described."""
    seq = state["seed_seq"]
    sequence = np.random.SeedSequence(seq["entropy"], spawn_key=tuple(seq["spawn_key"]),
                                      pool_size=seq["pool_size"],
                                      n_children_spawned=seq["n_children_spawned"])
    bits = getattr(np.random, state["bit_generator"])(sequence)
    bits.state = state["state"]
    return np.random.Generator(bits)


def _global_rng_state() -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    import torch  # noqa: PLC0415

    name, key, pos, has_gauss, cached = np.random.get_state()
    version, internal, gauss_next = random.getstate()
    return ({"numpy": {"name": name, "pos": int(pos), "has_gauss": int(has_gauss),
                       "cached_gaussian": float(cached)},
             "python": {"version": version, "state": list(internal), "gauss_next": gauss_next}},
            {"rng/torch": torch.get_rng_state().numpy(), "rng/numpy_key": np.asarray(key)})


def _set_global_rng_state(state: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
    import torch  # noqa: PLC0415

    n = state["numpy"]
    np.random.set_state((n["name"], arrays["rng/numpy_key"], n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    p = state["python"]
    random.setstate((p["version"], tuple(p["state"]), p["gauss_next"]))
    torch.set_rng_state(torch.from_numpy(np.array(arrays["rng/torch"], dtype=np.uint8)))


# --------------------------------------------------------------------------- episodes
def _obs_arrays(prefix: str, obs: Any) -> dict[str, np.ndarray]:
    if isinstance(obs, Mapping):
        return {f"{prefix}/{k}": np.asarray(v) for k, v in obs.items()}
    return {prefix: np.asarray(obs)}


def _obs_equal(a: Any, b: Any) -> bool:
    if isinstance(a, Mapping) or isinstance(b, Mapping):
        return (isinstance(a, Mapping) and isinstance(b, Mapping) and set(a) == set(b)
                and all(np.array_equal(a[k], b[k]) for k in a))
    return bool(np.array_equal(a, b))


class EpisodeLog(gym.Wrapper):
    """Records what replays the current episode: the reset (its seed, or the env's generator
    state before it, and its options) and the actions since. The outermost wrapper of a
    training env, so that a replay also passes through ``Monitor`` and the RL wrappers.
    Called through ``VecEnv.env_method`` (the envs may live in subprocesses)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self._start: dict[str, Any] | None = None
        self._actions: list[np.ndarray] = []
        self._obs: Any = None

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        rng = None if seed is not None else generator_state(self.unwrapped.np_random)
        self._start = {"seed": seed, "options": None if options is None else dict(options), "rng": rng}
        self._actions = []
        obs, info = self.env.reset(seed=seed, options=options)
        self._obs = obs
        return obs, info

    def step(self, action: Any):
        self._actions.append(np.array(action, copy=True))
        result = self.env.step(action)
        self._obs = result[0]
        return result

    def episode_state(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """The current episode: (JSON part, arrays ``actions`` and ``obs``)."""
        if self._start is None:
            raise RuntimeError("EpisodeLog: no episode started (reset first)")
        shape = self.action_space.shape or ()
        actions = (np.stack(self._actions) if self._actions
                   else np.zeros((0, *shape), dtype=self.action_space.dtype))
        return dict(self._start), {"actions": actions, **_obs_arrays("obs", self._obs)}

    def replay_episode(self, start: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> int:
        """Replay an episode :meth:`episode_state` recorded, and check that it ends in the
        recorded observation.

        :return: the actions replayed.
        :raises RuntimeError: if the replayed observation differs from the recorded one.
        """
        if start["seed"] is None:
            self.unwrapped.np_random = generator_from_state(start["rng"])
        obs, _ = self.reset(seed=start["seed"], options=start["options"])
        for action in arrays["actions"]:
            obs, *_ = self.step(action)
        recorded: Any = arrays.get("obs")
        if recorded is None:
            recorded = {k[4:]: v for k, v in arrays.items() if k.startswith("obs/")}
        if not _obs_equal(obs, recorded):
            raise RuntimeError(
                f"the replayed episode ({len(arrays['actions'])} actions) did not end in the "
                "recorded observation: the env is not deterministic here, so the run cannot "
                "resume with the same curve")
        return len(arrays["actions"])


def _episode_arrays(venv: Any) -> tuple[list[dict[str, Any]], dict[str, np.ndarray]]:
    starts, arrays = [], {}
    for k, (start, arr) in enumerate(venv.env_method("episode_state")):
        starts.append(start)
        arrays.update({f"env{k}/{name}": value for name, value in arr.items()})
    return starts, arrays


def _replay(venv: Any, starts: Sequence[Mapping[str, Any]], arrays: Mapping[str, np.ndarray]) -> int:
    replayed = 0
    for k, start in enumerate(starts):
        prefix = f"env{k}/"
        mine = {name[len(prefix):]: value for name, value in arrays.items() if name.startswith(prefix)}
        replayed += venv.env_method("replay_episode", start, mine, indices=[k])[0]
    return replayed


# --------------------------------------------------------------------------- VecNormalize
def _vecnormalize_state(venv: Any) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    from fbmpc_gym.agents.rl import ObservationNormalizer  # noqa: PLC0415

    return (ObservationNormalizer.from_vecnormalize(venv).as_dict(),
            {"vecnormalize/returns": np.asarray(venv.returns)})


def _restore_vecnormalize(venv: Any, state: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
    from fbmpc_gym.agents.rl import RunningStats  # noqa: PLC0415

    def put(rms: Any, data: Mapping[str, Any], where: str) -> None:
        stats = RunningStats.from_dict(data, where)
        rms.mean, rms.var, rms.count = stats.mean, stats.var, stats.count

    raw = state["obs_rms"]
    if isinstance(raw, Mapping) and "by_key" in raw:
        for key, data in raw["by_key"].items():
            put(venv.obs_rms[key], data, f"checkpoint obs_rms[{key!r}]")
    elif raw is not None:
        put(venv.obs_rms, raw, "checkpoint obs_rms")
    put(venv.ret_rms, state["ret_rms"], "checkpoint ret_rms")
    venv.returns = np.array(arrays["vecnormalize/returns"])


# --------------------------------------------------------------------------- replay buffer
_BUFFER_FIELDS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def _buffer_arrays(buffer: Any) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    arrays: dict[str, np.ndarray] = {}
    for name in _BUFFER_FIELDS:
        value = getattr(buffer, name, None)
        if isinstance(value, Mapping):
            arrays.update({f"buffer/{name}/{k}": v for k, v in value.items()})
        elif isinstance(value, np.ndarray):
            arrays[f"buffer/{name}"] = value
    return {"pos": int(buffer.pos), "full": bool(buffer.full)}, arrays


def _restore_buffer(buffer: Any, state: Mapping[str, Any], arrays: Mapping[str, np.ndarray]) -> None:
    for name in _BUFFER_FIELDS:
        value = getattr(buffer, name, None)
        if isinstance(value, Mapping):
            for k in value:
                value[k][...] = arrays[f"buffer/{name}/{k}"]
        elif isinstance(value, np.ndarray):
            value[...] = arrays[f"buffer/{name}"]
    buffer.pos, buffer.full = int(state["pos"]), bool(state["full"])


# --------------------------------------------------------------------------- files
def _write_json(path: Path, data: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


class Checkpoint:
    """A complete checkpoint directory, read (:func:`latest_checkpoint`)."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.state: dict[str, Any] = json.loads((directory / "state.json").read_text())
        if self.state.get("format") != _FORMAT:
            raise ValueError(f"checkpoint: {directory} is not of format {_FORMAT!r}")
        with np.load(directory / "arrays.npz", allow_pickle=False) as data:
            self.arrays: dict[str, np.ndarray] = {k: data[k] for k in data.files}

    @property
    def step(self) -> int:
        """Policy steps trained at the checkpoint."""
        return int(self.state["num_timesteps"])

    @property
    def model_path(self) -> Path:
        return self.directory / "model.zip"

    def prepare_files(self, out: Path) -> None:
        """Cut the monitor and progress files to their length at the checkpoint (what was
        written after it is written again by the resumed run)."""
        for name, size in self.state["files"].items():
            path = out / name
            if path.exists() and path.stat().st_size > size:
                with open(path, "r+b") as handle:
                    handle.truncate(size)

    def restore_envs(self, venv: Any) -> int:
        """Replay each env's episode and put the ``VecNormalize`` statistics back.

        :return: the actions replayed over all envs.
        """
        replayed = _replay(venv, self.state["episodes"], self.arrays)
        if self.state.get("vecnormalize") is not None:
            _restore_vecnormalize(venv, self.state["vecnormalize"], self.arrays)
        return replayed

    def restore_model(self, model: Any) -> None:
        """The replay buffer (SAC, TD3)."""
        if self.state.get("buffer") is not None:
            _restore_buffer(model.replay_buffer, self.state["buffer"], self.arrays)

    def restore_progress(self, model: Any, out: Path) -> None:
        """Put the progress rows written before the checkpoint back in front of SB3's CSV log
        (SB3 opens it anew, empty), with their header."""
        from stable_baselines3.common.logger import CSVOutputFormat  # noqa: PLC0415

        copy = self.directory / "progress.csv"
        text = copy.read_text() if copy.exists() else ""
        for fmt in model.logger.output_formats:
            if isinstance(fmt, CSVOutputFormat) and text:
                fmt.file.write(text)
                fmt.file.flush()
                fmt.keys = text.splitlines()[0].split(",")

    def restore_rng(self) -> None:
        """The global RNG states (at the first rollout start of the resumed run)."""
        _set_global_rng_state(self.state["rng"], self.arrays)


def latest_checkpoint(out: str | os.PathLike) -> Checkpoint | None:
    """The last complete checkpoint of a run directory, None if it has none."""
    root = Path(out) / CHECKPOINTS_DIR
    try:
        latest = json.loads((root / LATEST_FILE).read_text())
    except (OSError, ValueError):
        return None
    directory = root / str(latest.get("dir", ""))
    if not (directory / "state.json").is_file():
        return None
    return Checkpoint(directory)


def _base_callback() -> type:
    from stable_baselines3.common.callbacks import BaseCallback  # noqa: PLC0415

    return BaseCallback


class CheckpointCallback(_base_callback()):  # type: ignore[misc]
    """Write a checkpoint (module docstring) at the first rollout start at or after every
    ``freq`` policy steps, and at the end of training; after a resume, restore the RNG
    states at the first rollout start.

    :param out: the run directory.
    :param freq: policy steps between checkpoints (counted over all envs); None = only at the end.
    :param venv: the training ``VecNormalize`` (or VecEnv) whose envs are wrapped by
        :class:`EpisodeLog`.
    :param stateful: callbacks with ``checkpoint_state()`` whose states are saved.
    :param resumed: the checkpoint this run resumed from, or None.
    :param wall_before: training wall time before this run, s.
    """

    def __init__(self, out: Path, freq: int | None, venv: Any, stateful: Sequence[Any] = (),
                 resumed: Checkpoint | None = None, wall_before: float = 0.0) -> None:
        super().__init__(0)
        self.out = Path(out)
        self.freq = freq
        self.venv = venv
        self.stateful = list(stateful)
        self.resumed = resumed
        self.wall_before = wall_before
        self._start = time.perf_counter()
        self._next = ((resumed.step if resumed is not None else 0) // freq + 1) * freq if freq else 0
        self._last_saved = resumed.step if resumed is not None else -1
        self.saved: list[int] = []

    def wall_time(self) -> float:
        """Training wall time so far, s (before the resume included)."""
        return self.wall_before + time.perf_counter() - self._start

    def _on_rollout_start(self) -> None:
        if self.resumed is not None:
            if self.num_timesteps != self.resumed.step:
                raise RuntimeError(f"resumed at {self.num_timesteps} policy steps, the checkpoint "
                                   f"was taken at {self.resumed.step}")
            self.resumed.restore_rng()
            self.model.action_space._np_random = generator_from_state(
                self.resumed.state["action_space_rng"])
            self.resumed = None
            return
        if self.freq is not None and self.num_timesteps >= self._next and self.num_timesteps > 0:
            self.save()
            while self._next <= self.num_timesteps:
                self._next += self.freq

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        if self.num_timesteps != self._last_saved:
            self.save()

    def save(self) -> Path:
        """Write a checkpoint of the current state (module docstring) and point
        :data:`LATEST_FILE` at it."""
        model = self.model
        step = int(self.num_timesteps)
        root = self.out / CHECKPOINTS_DIR
        root.mkdir(parents=True, exist_ok=True)
        final = root / f"step_{step}"
        tmp = root / f"step_{step}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        model.save(tmp / "model.zip")
        rng, arrays = _global_rng_state()
        starts, episode_arrays = _episode_arrays(self.venv)
        arrays.update(episode_arrays)
        vecnormalize = None
        from stable_baselines3.common.vec_env import VecNormalize  # noqa: PLC0415

        if isinstance(self.venv, VecNormalize):
            vecnormalize, more = _vecnormalize_state(self.venv)
            arrays.update(more)
        buffer = None
        if getattr(model, "replay_buffer", None) is not None:
            buffer, more = _buffer_arrays(model.replay_buffer)
            arrays.update(more)
        files = {p.name: p.stat().st_size for p in sorted(self.out.glob("monitor_*.monitor.csv"))}
        for fmt in model.logger.output_formats:
            if hasattr(fmt, "file"):
                fmt.file.flush()
        progress = self.out / "progress.csv"
        if progress.exists():  # SB3 rewrites it whole when a column is added: a copy
            shutil.copyfile(progress, tmp / "progress.csv")
        state = {
            "format": _FORMAT, "num_timesteps": step, "wall_time_s": self.wall_time(),
            "rng": rng, "action_space_rng": generator_state(model.action_space.np_random),
            "episodes": starts, "vecnormalize": vecnormalize, "buffer": buffer,
            "files": files,
            "callbacks": [cb.checkpoint_state() for cb in self.stateful],
        }
        np.savez(tmp / "arrays.npz", **arrays)
        _write_json(tmp / "state.json", state)
        for path in tmp.iterdir():
            with open(path, "rb") as handle:
                os.fsync(handle.fileno())
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        _write_json(root / LATEST_FILE, {"step": step, "dir": final.name})
        for old in root.glob("step_*"):
            if old.name != final.name:
                shutil.rmtree(old, ignore_errors=True)
        self._last_saved = step
        self.saved.append(step)
        return final
