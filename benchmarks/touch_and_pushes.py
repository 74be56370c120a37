"""The touch stage and the disturbance observer's push rejection, measured (docs/tuning.md,
sections "Contact from the measured touch" and "Integral action and pushes").

Every case here is off the published study's grid (tilts ±6, ±4, ±2, 0°, seeds 0-9): tilts
±5 and ±3°, seeds 200 and up. Modes:

``events``
    The landing, per controller and touch source (``--touch touch,schedule``): the true first
    touch, the detected one, the landing overshoot max(λ − λ̄) over the force ramp, the
    lift-offs after the first touch (samples, longest in ms) and the circle-start error
    max |λ − λ̄| over the circle's first second. Episodes of ``--duration`` s (default 4).
``pushes``
    The push grid (:data:`PUSHES`, 12 pushes on ``iiwa_link_7``, above the F/T sensor: three
    directions, 20-40 N, 0.2-0.5 s, tilts ±5 and ±3°, seeds 200-211), per MPC and observer
    variant (``--observer off,on,...``, :data:`OBSERVERS`): E_λ over the push, over the second
    after it, and over both (the push error).
``steady``
    The slow circle's steady state (full 10 s episodes, E_λ and E_P over t >= 3 s) per MPC and
    observer variant, PID on and off (tilts ±5 and ±3°, seeds 220-223).
``signals``
    The touch stage's raw samples (λ̂, or the torque signature before its filters) with the
    ground-truth force, for choosing the thresholds offline (``--out`` gets one .npz per run).

The event metrics are the harness's (:func:`fbmpc_gym.evaluation.metrics.event_metrics`:
landing overshoot, lift-off samples, longest lift-off, circle-start error, E_λ during and after
each push), on the episode's series whatever its length.

Usage (one process; the episodes run one at a time)::

    .venv/bin/python benchmarks/touch_and_pushes.py events --touch touch,schedule --out results/touch_events
    .venv/bin/python benchmarks/touch_and_pushes.py pushes --observer off,on,freeze,fastjump --out results/pushes
    .venv/bin/python benchmarks/touch_and_pushes.py steady --touch touch,schedule --observer on --out results/steady

Each mode appends one JSON line per run to ``OUT/<mode>.jsonl`` (a rerun skips the runs
already there) and prints it. By default the runs use v0 with ``contact_native_impedance=0.5``
(the tip that does not hop), the env the tables of docs/tuning.md sections 13-14 were measured
on before v1 existed; ``--env-id fbmpc_gym/IiwaPolishing-v1 --native-impedance none`` runs
them on v1.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

import fbmpc_gym  # noqa: F401  (registers the env)
from fbmpc_gym.agents.baselines import ImpedanceController
from fbmpc_gym.agents.mpc import ClassicalMPC, ForceFeedbackMPC, TorqueFeedbackMPC
from fbmpc_gym.agents.touch import TouchConfig
from fbmpc_gym.envs.disturbances import Push
from fbmpc_gym.evaluation.episodes import run_episode
from fbmpc_gym.evaluation.metrics import EventWindows, event_metrics

CONTROLLERS = {"classical": ClassicalMPC, "torque": TorqueFeedbackMPC, "force": ForceFeedbackMPC,
               "impedance": ImpedanceController}
MPCS = ("classical", "torque", "force")


class _Prototype:
    """A candidate observer prototyped around the C stage, on the observer without the jump
    detector: the stage still computes the residual r (its observer's gain set to 0, so it
    keeps the d̂ it is given), and :meth:`update` makes d̂ from it after each step, for the
    command sent; the plan state and the prediction use the previous step's d̂, as the
    shipped jump detector's do."""

    def __init__(self, **settings: float) -> None:
        self.settings = settings

    def install(self, agent) -> None:
        stage, observer = agent._presolve, agent.disturbance_observer
        run, residual = stage.run, stage.residual_model
        gain, limit = observer.gain, observer.limit
        memory: dict[str, Any] = {}
        stage.state.observer_gain = 0.0

        def wrapped(t, measured, previous, dt, disturbance, *rest):
            residual.output[:] = np.nan
            status = run(t, measured, previous, dt, disturbance, *rest)
            r = residual.output
            if status == 0 and disturbance is not None and np.all(np.isfinite(r)):
                stage.disturbance[:] = np.clip(
                    self.update(memory, t, r.copy(), disturbance.copy(), gain, limit, dt),
                    -limit, limit)
            return status

        stage.run = wrapped

    def update(self, memory, t, r, d, gain, limit, dt):
        raise NotImplementedError


class _Jumps(_Prototype):
    """The observer with a jump detector: h = LP(r, ``fast_hz``) − LP(r, ``slow_hz``), a
    jump when |h_j| > ``gate`` times joint j's bound on some joint. ``mode="freeze"``: d̂ is
    held for ``hold_s`` after every jump (a push's start and end are jumps); ``mode="fast"``:
    d̂ follows r at ``jump_hz`` instead of the observer's cutoff for ``hold_s`` after every
    jump (it learns a push and unlearns it at its end in a few ms)."""

    def update(self, memory, t, r, d, gain, limit, dt):
        cfg = self.settings
        if "a" not in memory:
            memory["a"], memory["b"] = r.copy(), r.copy()
        a, b = memory["a"], memory["b"]
        a += (1.0 - math.exp(-2.0 * math.pi * cfg["fast_hz"] * dt)) * (r - a)
        b += (1.0 - math.exp(-2.0 * math.pi * cfg["slow_hz"] * dt)) * (r - b)
        jump = np.max(np.abs(a - b) / limit) > cfg["gate"]
        if t >= memory.get("until", -math.inf):
            if jump and memory.get("armed", True) and t >= memory.get("next", -math.inf):
                memory["until"], memory["armed"] = t + cfg["hold_s"], False
                memory["next"] = t + cfg.get("refractory_s", 0.0)
                memory["sum"], memory["count"] = np.zeros_like(r), 0
            elif not jump:
                memory["armed"] = True
        jumping = t < memory.get("until", -math.inf)
        if not jumping:
            return d + gain * (r - d)
        if cfg["mode"] == "freeze":
            return d
        target = r
        if cfg["mode"] == "mean":  # the mean residual since the jump: a step, not a ring
            memory["sum"] += r
            memory["count"] += 1
            target = memory["sum"] / memory["count"]
        return d + (1.0 - math.exp(-2.0 * math.pi * cfg["jump_hz"] * dt)) * (target - d)


OBSERVERS: dict[str, dict[str, Any] | _Prototype] = {
    "off": {"disturbance_cutoff_hz": None},
    "on": {},
    "dob": {"disturbance_jump_gate": None},
    "jump": {"disturbance_jump_gate": 0.13},
    "freeze": _Jumps(mode="freeze", fast_hz=50.0, slow_hz=5.0, gate=0.13, hold_s=0.6),
    "fastjump": _Jumps(mode="fast", fast_hz=50.0, slow_hz=5.0, gate=0.13, hold_s=0.1,
                       jump_hz=15.0),
    "meanjump": _Jumps(mode="mean", fast_hz=50.0, slow_hz=5.0, gate=0.13, hold_s=0.1,
                       jump_hz=15.0),
}
"""Observer variants: EstimatorConfig fields replaced in the controller's default estimator
(``on`` is the default as it ships; ``dob`` the observer without the jump detector, as it
shipped before it; ``jump`` with it), or a prototype around it (``freeze``, ``fastjump``)."""

EVENT_CASES = tuple((tilt, seed, pid) for pid in (True, False)
                    for tilt, seed in ((5.0, 200), (-5.0, 201), (3.0, 202), (-3.0, 203)))
"""(tilt °, seed, PID) of the ``events`` mode."""

STEADY_CASES = tuple((tilt, seed, pid) for pid in (True, False)
                     for tilt, seed in ((5.0, 220), (-5.0, 221), (3.0, 222), (-3.0, 223)))
"""(tilt °, seed, PID) of the ``steady`` mode."""

_DOWN, _LEAN, _LIFT = (0.0, 0.0, -1.0), (0.0, math.sqrt(0.5), -math.sqrt(0.5)), (
    math.sqrt(0.5), 0.0, math.sqrt(0.5))
PUSH_BODY = "iiwa_link_7"
PUSH_START = 4.5
PUSHES: tuple[tuple[str, tuple[float, float, float], float, float, float, int], ...] = (
    # (direction name, unit direction, N, s, tilt °, seed); start PUSH_START, PID on
    ("down", _DOWN, 20.0, 0.2, 5.0, 200),
    ("down", _DOWN, 30.0, 0.3, -3.0, 201),
    ("down", _DOWN, 40.0, 0.5, -5.0, 202),
    ("down", _DOWN, 40.0, 0.2, 3.0, 203),
    ("lean", _LEAN, 20.0, 0.5, -5.0, 204),
    ("lean", _LEAN, 30.0, 0.2, 3.0, 205),
    ("lean", _LEAN, 40.0, 0.3, 5.0, 206),
    ("lean", _LEAN, 30.0, 0.5, -3.0, 207),
    ("lift", _LIFT, 20.0, 0.3, 3.0, 208),
    ("lift", _LIFT, 30.0, 0.5, 5.0, 209),
    ("lift", _LIFT, 40.0, 0.2, -3.0, 210),
    ("lift", _LIFT, 20.0, 0.2, -5.0, 211),
)
"""The push grid: 12 pushes on the arm above the F/T sensor."""

LIFTOFF_N = 1e-3
"""Out of contact at or below this force, N (the paper's t_break threshold)."""


def _events(time_s: np.ndarray, force: np.ndarray, reference: np.ndarray, task,
            pushes: tuple[Push, ...] = ()) -> dict[str, Any]:
    """The harness's event metrics of one episode's series (landing overshoot, lift-offs,
    circle start, per push E_λ during and after it), the first touch, and per push the push
    error: E_λ over the push and the second after it."""
    out = event_metrics(time_s, force, reference, EventWindows.of(task, pushes), LIFTOFF_N)
    touching = force > LIFTOFF_N
    out["first_touch_s"] = float(time_s[int(np.argmax(touching))]) if touching.any() else None
    during, after = out.pop("push_force_mae_n"), out.pop("after_push_force_mae_n")
    e = np.abs(force - reference)
    for k, push in enumerate(pushes):
        end = push.start + push.duration
        both = (time_s >= push.start - 1e-9) & (time_s < end + 1.0 - 1e-9)
        out[f"push{k}_during_n"], out[f"push{k}_after_n"] = during[k], after[k]
        out[f"push{k}_error_n"] = float(np.mean(e[both])) if both.any() else None
    return out


ENV_ID = "fbmpc_gym/IiwaPolishing-v0"
NATIVE_IMPEDANCE = 0.5
"""The env of the measurements in docs/tuning.md sections 13-14: v0 with the tip that does not
hop (``--env-id fbmpc_gym/IiwaPolishing-v1 --native-impedance none`` runs them on v1)."""


def push_case(k: int) -> tuple[Push, float, int]:
    """Push ``k`` of :data:`PUSHES` as (the push, tilt °, seed)."""
    _, direction, magnitude, duration, tilt, seed = PUSHES[k]
    return Push(PUSH_BODY, PUSH_START, duration, tuple(magnitude * np.array(direction))), tilt, seed


def push_error(name: str, k: int, observer: str | None = None, **env_kwargs) -> dict[str, Any]:
    """The run of controller ``name`` on push ``k`` (PID on, contact from the touch), its
    row (``push0_error_n``: E_λ over the push and the second after it, N)."""
    push, tilt, seed = push_case(k)
    args = argparse.Namespace(env_id=env_kwargs.pop("env_id", ENV_ID), mode="pushes",
                              native_impedance=env_kwargs.pop("native_impedance", NATIVE_IMPEDANCE))
    return _run(args, name, tilt, seed, True, "touch", observer, (push,),
                PUSH_START + push.duration + 1.0 + 0.01)


def _make(args, name: str, pid: bool, touch: str, observer: str | None,
          pushes: tuple[Push, ...] = ()):
    cls = CONTROLLERS[name]
    variant = "classical" if name == "impedance" else cls.formulation
    kwargs: dict[str, Any] = dict(state_variant=variant, torque_pid=pid, disturbances=pushes)
    if args.native_impedance is not None:
        kwargs["contact_native_impedance"] = args.native_impedance
    env = gym.make(args.env_id, **kwargs)
    touch_config = TouchConfig(source=touch)
    if args.mode == "signals":  # never detects: the signal through the whole guarded approach
        touch_config = TouchConfig(force_threshold_n=1e6, signature_threshold_n=1e6)
    if name == "impedance":
        return env, cls(env, touch=touch_config)
    estimator = cls.default_estimator
    variant = OBSERVERS.get(observer) if observer is not None else None
    if isinstance(variant, dict):
        estimator = dataclasses.replace(estimator, **variant)
    if isinstance(variant, _Prototype):
        estimator = dataclasses.replace(estimator, disturbance_jump_gate=None)
    agent = cls(env, touch=touch_config, estimator=estimator)
    if isinstance(variant, _Prototype):
        variant.install(agent)
    return env, agent


def _run(args, name, tilt, seed, pid, touch, observer, pushes=(), duration=None, signals=None):
    env, agent = _make(args, name, pid, touch, observer, pushes)
    base = env.unwrapped
    steps = None if duration is None else int(round(duration / base.dt))
    samples: list[tuple[float, float]] = []
    if signals is not None:
        update = agent.touch.update

        def recording(state, t, value):
            samples.append((t, math.nan if value is None else value))
            return update(state, t, value)

        agent.touch.update = recording
    start = time.perf_counter()
    result = run_episode(env, agent, seed=seed, options={"tilt_deg": tilt}, max_steps=steps)
    wall = time.perf_counter() - start
    env.close()
    s = result.series
    row: dict[str, Any] = dict(controller=name, tilt=tilt, seed=seed, pid=pid, touch=touch,
                               observer=observer, ok=bool(result.ok), reason=result.reason,
                               wall_s=round(wall, 1), detected_touch_s=agent.touch_time(0))
    if len(s.time):
        row.update(_events(s.time, s.force_normal, s.force_reference, base.task, tuple(pushes)))
    if result.metrics is not None:
        row.update(force_mae_n=result.metrics.force_mae_n,
                   position_mae_mm=result.metrics.position_mae_mm)
    if signals is not None:
        t_sig, v_sig = np.array(samples).T if samples else (np.zeros(0), np.zeros(0))
        np.savez(signals, time=s.time, force=s.force_normal, signal_time=t_sig, signal=v_sig)
    return row


def _cases(args):
    controllers = args.controllers.split(",")
    if args.mode in ("events", "signals"):
        for name in controllers:
            for touch in args.touch.split(","):
                for tilt, seed, pid in EVENT_CASES:
                    yield dict(name=name, tilt=tilt, seed=seed, pid=pid, touch=touch,
                               observer=None, duration=args.duration)
    elif args.mode == "pushes":
        for k in range(len(PUSHES)):
            if args.cases and k not in args.cases:
                continue
            push, tilt, seed = push_case(k)
            duration = push.duration
            for name in controllers:
                for observer in args.observer.split(","):
                    yield dict(name=name, tilt=tilt, seed=seed, pid=True, touch=args.touch,
                               observer=observer, pushes=(push,), case=k,
                               duration=PUSH_START + duration + 1.0 + 0.01)
    else:
        for name in controllers:
            for touch in args.touch.split(","):
                for observer in args.observer.split(","):
                    for c, (tilt, seed, pid) in enumerate(STEADY_CASES):
                        if args.cases and c not in args.cases:
                            continue
                        yield dict(name=name, tilt=tilt, seed=seed, pid=pid, touch=touch,
                                   observer=observer, duration=None)


def _key(case) -> str:
    return json.dumps({k: case[k] for k in ("name", "tilt", "seed", "pid", "touch", "observer")}
                      | {"case": case.get("case")}, sort_keys=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("mode", choices=("events", "pushes", "steady", "signals"))
    parser.add_argument("--controllers", default=None)
    parser.add_argument("--touch", default="touch", help="touch sources, comma separated")
    parser.add_argument("--observer", default="off,on", help=f"of {sorted(OBSERVERS)}")
    parser.add_argument("--cases", default=None, help="push cases to run, e.g. 0,3,7")
    parser.add_argument("--duration", type=float, default=4.0)
    parser.add_argument("--env-id", default=ENV_ID)
    parser.add_argument("--native-impedance", type=lambda v: None if v == "none" else float(v),
                        default=NATIVE_IMPEDANCE, help="the env's contact_native_impedance, or none")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    if args.controllers is None:
        args.controllers = ",".join(CONTROLLERS if args.mode in ("events", "signals") else MPCS)
    args.cases = None if args.cases is None else {int(k) for k in args.cases.split(",")}
    for observer in args.observer.split(","):
        if observer not in OBSERVERS:
            parser.error(f"--observer: unknown variant {observer!r}, known: {sorted(OBSERVERS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    log = args.out / f"{args.mode}.jsonl"
    done = set()
    if log.exists():
        done = {json.loads(line)["key"] for line in log.read_text().splitlines() if line}
    with log.open("a") as out:
        for case in _cases(args):
            key = _key(case)
            if key in done:
                continue
            signals = None
            if args.mode == "signals":
                signals = args.out / (f"{case['name']}_{case['touch']}_{case['tilt']:+.0f}_"
                                      f"{case['seed']}_{'pid' if case['pid'] else 'nopid'}.npz")
            row = _run(args, case["name"], case["tilt"], case["seed"], case["pid"], case["touch"],
                       case["observer"], case.get("pushes", ()), case["duration"], signals)
            row["key"], row["case"] = key, case.get("case")
            out.write(json.dumps(row) + "\n")
            out.flush()
            print(json.dumps({k: (round(v, 3) if isinstance(v, float) else v)
                              for k, v in row.items() if k != "key"}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
