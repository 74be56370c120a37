"""The run store of a study directory: run keys, the saved records and their series.

A study directory holds one record per run in ``DIR/runs/<stem>.json`` (metrics, status,
the study's fingerprint) and, for a run that produced series, ``DIR/runs/<stem>.npz``
(:meth:`fbmpc_gym.evaluation.episodes.EpisodeResult.save`). The runner writes them,
``fbmpc table`` and the figures read them back through this module.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import warnings
from pathlib import Path
from typing import Any, Iterable, Iterator, Mapping

from fbmpc_gym.evaluation.episodes import EpisodeResult, json_safe, write_atomic
from fbmpc_gym.robots import REFERENCE_ROBOT

__all__ = [
    "RUNS_DIR",
    "RECORD_KEYS",
    "DEFAULT_ROBOT",
    "record_robot",
    "record_env_id",
    "RunKey",
    "write_json",
    "read_records",
    "load_records",
    "iter_run_results",
]

RUNS_DIR = "runs"
"""Subdirectory of a study directory that holds one ``.json`` (and ``.npz``) per run."""
DEFAULT_ROBOT = REFERENCE_ROBOT
"""The robot of a run record without a ``robot`` entry (saved before robots were a grid
dimension: those studies ran the iiwa)."""


def record_robot(record: Mapping[str, Any]) -> str:
    """The robot of a run record: its ``robot`` entry, :data:`DEFAULT_ROBOT` without one."""
    return str(record.get("robot") or DEFAULT_ROBOT)


def record_env_id(record: Mapping[str, Any]) -> str | None:
    """The Gymnasium id of the env a run record ran on: its ``env_id`` entry, else its
    study's (the fingerprint has held it from the start), None for a record with neither
    (e.g. an ``fbmpc episode`` run saved before the entry existed)."""
    env_id = record.get("env_id") or (record.get("study") or {}).get("env_id")
    return None if env_id is None else str(env_id)


@dataclasses.dataclass(frozen=True)
class RunKey:
    """One run of a study."""

    controller: str
    """Controller name."""
    pid: bool
    """Low-level torque PID on."""
    tilt_deg: float
    """Table tilt, deg."""
    seed: int
    """Seed of ``env.reset``."""
    robot: str = DEFAULT_ROBOT
    """Robot name (a key of :data:`fbmpc_gym.robots.ROBOTS`)."""

    @classmethod
    def from_record(cls, record: Mapping[str, Any]) -> "RunKey":
        """The key of a saved run record (JSON gives the fields as plain numbers); a record
        without ``robot`` ran the iiwa (:data:`DEFAULT_ROBOT`).

        :raises KeyError: if the record lacks one of :data:`RECORD_KEYS` (``robot`` aside).
        """
        return cls(str(record["controller"]), bool(record["pid"]), float(record["tilt_deg"]),
                   int(record["seed"]), record_robot(record))

    @property
    def stem(self) -> str:
        """File name of the run without extension, e.g. ``force_pid-on_tilt+4.0_seed003``
        (the iiwa's, as before robots were a grid dimension) or
        ``panda_force_pid-on_tilt+4.0_seed003``."""
        stem = ""
        for name in ((self.robot,) if self.robot != DEFAULT_ROBOT else ()) + (self.controller,):
            safe = re.sub(r"[^A-Za-z0-9.-]+", "-", name).strip("-")
            if safe != name:
                # names that differ only in their unsafe characters must not share a file
                safe += "-" + hashlib.sha1(name.encode()).hexdigest()[:6]
            stem += safe + "_"
        return f"{stem}pid-{'on' if self.pid else 'off'}_tilt{self.tilt_deg:+.1f}_seed{self.seed:03d}"

    def as_dict(self) -> dict[str, Any]:
        """The key as a JSON-ready dict."""
        return dataclasses.asdict(self)

    def label(self) -> str:
        """Short human label, e.g. ``force pid-on +4° s3`` (``panda force pid-on +4° s3`` on
        another robot than the iiwa)."""
        robot = "" if self.robot == DEFAULT_ROBOT else f"{self.robot} "
        return (f"{robot}{self.controller} pid-{'on' if self.pid else 'off'} "
                f"{self.tilt_deg:+g}° s{self.seed}")

    def record_path(self, out_dir: str | os.PathLike) -> Path:
        """The run's record file in the study directory ``out_dir``."""
        return Path(out_dir) / RUNS_DIR / f"{self.stem}.json"


RECORD_KEYS: tuple[str, ...] = tuple(field.name for field in dataclasses.fields(RunKey))
"""The fields of :class:`RunKey`: the entries of a run record (``robot`` may be missing from
records saved before it existed)."""
_REQUIRED_KEYS = tuple(k for k in RECORD_KEYS if k != "robot")


def write_json(path: str | os.PathLike, data: Any) -> None:
    """Write ``data`` as JSON to ``path`` atomically (a reader never sees half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, json.dumps(json_safe(data), indent=2, ensure_ascii=False).encode("utf-8"))


def read_records(out_dir: str | os.PathLike) -> tuple[list[dict[str, Any]], list[tuple[Path, str]]]:
    """The run records saved in ``out_dir/runs``, and the files that are not run records.

    :return: (records, skipped): ``skipped`` holds (path, reason) for each file that cannot be
        read, is not JSON, lacks a run's keys (controller, pid, tilt_deg, seed), or has one of
        them, or a metric, of the wrong type (a tilt "zero", a metric "abc").
    """
    records: list[dict[str, Any]] = []
    skipped: list[tuple[Path, str]] = []
    for path in sorted((Path(out_dir) / RUNS_DIR).glob("*.json")):
        try:
            record = json.loads(path.read_text())
        except OSError as exc:
            skipped.append((path, f"unreadable ({exc.strerror or exc})"))
            continue
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            skipped.append((path, f"not valid JSON ({exc})"))
            continue
        missing = ([k for k in _REQUIRED_KEYS if k not in record] if isinstance(record, dict)
                   else list(_REQUIRED_KEYS))
        if missing:
            skipped.append((path, f"not a run record (no {', '.join(missing)})"))
            continue
        wrong = _wrong_entry(record)
        if wrong:
            skipped.append((path, f"not a run record ({wrong})"))
            continue
        records.append(record)
    return records, skipped


def _is_number(value: Any) -> bool:
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def _wrong_entry(record: Mapping[str, Any]) -> str | None:
    """What is wrong with the entries of a run record that the tables read, or None: the key's
    types (controller a str, pid a bool, tilt_deg a finite number, seed an int >= 0, robot a
    str) and each metric (a finite number, or null)."""
    checks = (("controller", lambda v: isinstance(v, str) and bool(v), "a name"),
              ("pid", lambda v: isinstance(v, bool), "true or false"),
              ("tilt_deg", _is_number, "a finite number"),
              ("seed", lambda v: isinstance(v, int) and not isinstance(v, bool) and v >= 0,
               "an int >= 0"),
              ("robot", lambda v: v is None or (isinstance(v, str) and bool(v)), "a name"))
    for key, ok, expected in checks:
        if key in record and not ok(record[key]):
            return f"{key} must be {expected}, got {record[key]!r:.40}"
    metrics = record.get("metrics")
    if metrics is None:
        return None
    if not isinstance(metrics, Mapping):
        return f"metrics must be an object or null, got {metrics!r:.40}"
    for name, value in metrics.items():
        if value is not None and not _is_number(value):
            return f"metrics[{name!r}] must be a finite number or null, got {value!r:.40}"
    return None


def load_records(out_dir: str | os.PathLike) -> list[dict[str, Any]]:
    """The run records saved in ``out_dir/runs``; each file that is not one is skipped with a
    ``UserWarning`` naming it (see :func:`read_records`)."""
    records, skipped = read_records(out_dir)
    for path, reason in skipped:
        warnings.warn(f"skipped {path}: {reason}", UserWarning, stacklevel=2)
    return records


def iter_run_results(out_dir: str | os.PathLike, records: Iterable[Mapping[str, Any]]
                     ) -> Iterator[tuple[Mapping[str, Any], EpisodeResult]]:
    """Load the saved series of ``records`` (skipping runs without an npz file); a record's
    ``"stem"`` entry, if any, names its files (a record relabelled for a figure)."""
    for r in records:
        stem = r.get("stem") or RunKey.from_record(r).stem
        path = Path(out_dir) / RUNS_DIR / f"{stem}.json"
        if path.with_suffix(".npz").exists():
            yield r, EpisodeResult.load(path)
