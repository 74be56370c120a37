"""Why every controller's contact bounces on the 6 rad/s circle: the compliant tip's native
ball-table contact lifts while it slides, and the ball leaves the table.

Run: ``.venv/bin/python benchmarks/contact_lift.py tip|env|observer|stiffness|experiments [--out DIR]
[--env-id ID]``. ``env`` to ``experiments`` run the env ``--env-id``, by default v0
(``fbmpc_gym/IiwaPolishing-v0``, whose tip they diagnosed: its default native contact and
``contact_native_impedance=0.5``); on v1 a native impedance of None is v1's (0.3).

``tip``
    The compliant tip alone, no arm and no controller: the tool is a 1.3 kg carriage on
    three slide joints, pushed down with a constant 50 N (gravity compensated) and driven
    along +x by a stiff position servo (1e5 N/m) that ramps up to a constant speed; below it
    the env's ball (0.02 kg) on the foam slide joint and the native contact, built by
    :func:`fbmpc_gym.envs.scene.add_compliant_tip` as in the env (K = 1e4 N/m in series, B = 1e2 N·s/m,
    elliptic cone, impratio 10). Per variant (v0's tip, ``native_impedance`` 0.5, μ 0.3 and
    0.1, implicitfast, a 0.25 ms step, impratio 1, pyramidal cone, ``noslip_iterations``
    10; then v1's candidates: the exact foam sizing at native impedance 0.95 ... 0.2): the
    static stiffness, the static native penetration, the penetration while sliding at 0.1
    m/s, the friction at 0.05 m/s and 30 N, the share of a 20 N push step in the force after
    1 and 2 steps, and the normal-force std at speeds 0.3-1.6 m/s (the hop: std > 5 N).
``env``
    The closed loop: each controller on the circle at several speeds, with the default tip
    and with ``contact_native_impedance=0.5`` (6 s episodes, 3 s of circle, seed 0, paper
    preset, PID on): E_λ over t >= 3.5 s, the share of zero-force samples and the peak
    frequency of the normal force.
``observer``
    The stiffness experiment's corner: the force-feedback MPC with model K = 300 or 1e3 N/m
    on the 1e4 N/m plant, its disturbance observer on or off, on the default tip and with
    ``contact_native_impedance=0.5`` (4 s, 1 s of 3 rad/s circle, seed 0, untilted): E_λ and
    the share of zero-force samples over t >= 3 s.
``stiffness``
    Full 10 s episodes of the force-feedback MPC with model K = 100, 300 and 1e3 N/m on the
    1e4 N/m plant with ``contact_native_impedance=0.5`` (seeds 0 and 1 for K = 300): the
    stiffness experiment's failing cells on the tip that does not lift.
``margins``
    v1's candidate tips in the rig: the first speed that hops (0.05 m/s steps from 1.0 m/s)
    and the pushes (50 down to 35 N) that stay on the table at 1.0 m/s.
``candidates``
    v1's candidate tips in closed loop: the force-feedback and the classical MPC at 6 and
    3 rad/s (+4°, seed 0, 6 s episodes as ``env``) on ``fbmpc_gym/IiwaPolishing-v1`` with
    ``contact_native_impedance`` 0.5, 0.4, 0.3 and 0.2.
``experiments``
    ``fast-circle-tilt`` and ``fast-circle-pushes`` in full with
    ``contact_native_impedance=0.5`` (the built-in definitions with that one plant option),
    one worker, into ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from typing import Sequence

import gymnasium as gym
import mujoco
import numpy as np

import fbmpc_gym
from fbmpc_gym.envs.scene import TIP_SLIDE_JOINT, ContactParams, add_compliant_tip, set_foam_stiffness
from fbmpc_gym.evaluation.registry import resolve_controller
from fbmpc_gym.robots.iiwa import TIP_RADIUS_M

PUSH_N = 50.0
CARRIAGE_KG = 1.0
TOOL_KG = 0.28
SERVO_N_PER_M = 1e5
SPEEDS = (0.3, 0.36, 0.42, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.2, 1.4, 1.6)
"""Sliding speeds of the tip rig, m/s (0.42 m/s: the 6 rad/s circle of radius 0.07 m)."""


def tip_rig(params: ContactParams, *, timestep: float = 0.0005, integrator: str = "euler",
            impratio: float = 10.0, cone: str = "elliptic", noslip: int = 0) -> mujoco.MjModel:
    """The compliant tip under a carriage on x, y, z slides (see the module docstring)."""
    spec = mujoco.MjSpec()
    spec.option.timestep = timestep
    spec.option.integrator = {"euler": mujoco.mjtIntegrator.mjINT_EULER,
                              "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST}[integrator]
    spec.option.cone = {"elliptic": mujoco.mjtCone.mjCONE_ELLIPTIC,
                        "pyramidal": mujoco.mjtCone.mjCONE_PYRAMIDAL}[cone]
    spec.option.impratio = impratio
    spec.option.noslip_iterations = noslip
    friction = [params.friction, 0.005, 0.0001]
    spec.worldbody.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=[3.0, 3.0, 0.02], pos=[0, 0, -0.02],
                            friction=friction)
    carriage = spec.worldbody.add_body(name="carriage", pos=[0, 0, 0.13 + TIP_RADIUS_M])
    for axis, name in (([1, 0, 0], "x"), ([0, 1, 0], "y"), ([0, 0, 1], "z")):
        carriage.add_joint(name=name, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=axis,
                           damping=20.0 if name == "z" else 0.0)
    carriage.mass = CARRIAGE_KG + TOOL_KG
    carriage.fullinertia = [0.01, 0.01, 0.01, 0, 0, 0]
    carriage.explicitinertial = True
    add_compliant_tip(carriage, params, np.array([0.0, 0.0, -0.13]))
    servo_damping = 2.0 * np.sqrt(SERVO_N_PER_M * (CARRIAGE_KG + TOOL_KG + params.tip_mass))
    for name in ("x", "y"):
        actuator = spec.add_actuator(name=name, target=name, trntype=mujoco.mjtTrn.mjTRN_JOINT)
        actuator.set_to_position(kp=SERVO_N_PER_M, kv=servo_damping)
    model = spec.compile()
    set_foam_stiffness(model, params)
    return model


def _contact_forces(model: mujoco.MjModel, data: mujoco.MjData, wrench: np.ndarray) -> tuple[float, float]:
    """Normal and tangential contact force of the ball on the table, N (contact frame)."""
    normal = tangential = 0.0
    for c in range(data.ncon):
        mujoco.mj_contactForce(model, data, c, wrench)
        normal += wrench[0]
        tangential += float(np.hypot(wrench[1], wrench[2]))
    return normal, tangential


def slide(model: mujoco.MjModel, speed: float, push: float = PUSH_N) -> dict[str, float]:
    """Slide the rig at ``speed`` (m/s; ramped up over 0.3 s from t = 0.3 s) for 1.8 s under
    ``push`` (N): over the last 0.9 s, the normal force (N), native penetration (mm), foam
    compression (mm) and tangential over normal force."""
    data = mujoco.MjData(model)
    z = model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "z")]
    foam = model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, TIP_SLIDE_JOINT)]
    weight = float(np.sum(model.body_mass)) * 9.81
    n = int(round(1.8 / model.opt.timestep))
    start = int(round(0.9 / model.opt.timestep))
    forces, tangential, depths, foams, wrench = [], [], [], [], np.zeros(6)
    for i in range(n):
        tau = max(0.0, i * model.opt.timestep - 0.3)
        data.ctrl[:] = [speed * (tau**2 / 0.6 if tau < 0.3 else tau - 0.15), 0.0]
        data.qfrc_applied[z] = weight - push
        mujoco.mj_step(model, data)
        if i >= start:
            fn, ft = _contact_forces(model, data, wrench)
            forces.append(fn)
            tangential.append(ft)
            depths.append(max([-data.contact[c].dist for c in range(data.ncon)] or [0.0]))
            foams.append(abs(data.qpos[foam]))  # the rig's slide axis points up: + is compression
    forces = np.array(forces)
    return {"force_std_n": float(np.std(forces)), "zero_force_pct": float(100 * np.mean(forces <= 1e-3)),
            "min_force_n": float(np.min(forces)), "mean_force_n": float(np.mean(forces)),
            "native_penetration_mm": float(1000 * np.mean(depths)),
            "foam_compression_mm": float(1000 * np.mean(foams)),
            "friction": float(np.sum(tangential) / max(np.sum(forces), 1e-12))}


def static_stiffness(model: mujoco.MjModel) -> dict[str, float]:
    """The tip's static stiffness, N/m: the push over the native penetration plus the foam's
    compression at 50 N (``K``), and the slope between 20 and 50 N (``K_slope``)."""
    low, high = slide(model, 0.0, 20.0), slide(model, 0.0, PUSH_N)
    depth = {k: (r["native_penetration_mm"] + r["foam_compression_mm"]) / 1000 for k, r in (("low", low), ("high", high))}
    return {"K": high["mean_force_n"] / depth["high"],
            "K_slope": (high["mean_force_n"] - low["mean_force_n"]) / (depth["high"] - depth["low"])}


def feedthrough(model: mujoco.MjModel, base: float = 30.0, step: float = 20.0) -> dict[str, float]:
    """A ``step`` (N) more push on the carriage after 0.9 s at ``base`` (N): the share of the
    normal force's change after 20 ms (40 steps) that has arrived after 1 and 2 steps, %."""
    data = mujoco.MjData(model)
    z = model.jnt_dofadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, "z")]
    weight = float(np.sum(model.body_mass)) * 9.81
    wrench = np.zeros(6)
    data.ctrl[:] = 0.0
    data.qfrc_applied[z] = weight - base
    for _ in range(int(round(0.9 / model.opt.timestep))):
        mujoco.mj_step(model, data)
    f0 = _contact_forces(model, data, wrench)[0]
    data.qfrc_applied[z] = weight - base - step
    changes = []
    for _ in range(40):
        mujoco.mj_step(model, data)
        changes.append(_contact_forces(model, data, wrench)[0] - f0)
    return {"first_step_pct": 100 * changes[0] / changes[-1], "second_step_pct": 100 * changes[1] / changes[-1],
            "after_20ms_n": changes[-1]}


TIP_VARIANTS = {
    "v0 (default)": ({}, {}),
    "native_impedance=0.5": ({"native_impedance": 0.5}, {}),
    "friction=0.3": ({"friction": 0.3}, {}),
    "friction=0.1": ({"friction": 0.1}, {}),
    "implicitfast": ({}, {"integrator": "implicitfast"}),
    "timestep=0.25ms": ({}, {"timestep": 0.00025}),
    "impratio=1": ({}, {"impratio": 1.0}),
    "pyramidal": ({}, {"cone": "pyramidal"}),
    "noslip_iterations=10": ({}, {"noslip": 10}),
    # v1's candidates: the stiffness formula corrected, then the native impedance d
    **{f"exact, native_impedance={d}": ({"exact_native_stiffness": True, "native_impedance": d}, {})
       for d in (0.95, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2)},
}


def run_tip(variants: Sequence[str] | None = None) -> list[dict]:
    """The rig's rows: per variant the static stiffness, the native penetration at rest and
    its lift at 0.1 m/s, the sliding friction at 0.05 m/s and 30 N, the feedthrough of a push
    step, the normal-force std at each of :data:`SPEEDS` and the first speed that hops."""
    rows = []
    for label in variants or TIP_VARIANTS:
        contact, option = TIP_VARIANTS[label]
        params = ContactParams(**contact)
        model = tip_rig(params, **option)
        rest, slow = slide(model, 0.0), slide(model, 0.1)
        runs = {v: slide(model, v) for v in SPEEDS}
        stds = {v: round(r["force_std_n"], 2) for v, r in runs.items()}
        hop = next((v for v, s in stds.items() if s > 5.0), None)
        lost = next((v for v, r in runs.items() if r["zero_force_pct"] > 0.0), None)
        timeconst, _ = params.native_solref()
        stiffness = static_stiffness(model)
        rows.append({"variant": label, "K_n_per_m": round(stiffness["K"]),
                     "K_slope_n_per_m": round(stiffness["K_slope"]),
                     "rest_mm": round(rest["native_penetration_mm"], 3),
                     "lift_at_0.1_mm": round(rest["native_penetration_mm"] - slow["native_penetration_mm"], 3),
                     "2_timeconst_mu_v_mm": round(2000 * timeconst * params.friction * 0.1, 3),
                     "friction": round(slide(model, 0.05, 30.0)["friction"], 3),
                     **{k: round(v, 2) for k, v in feedthrough(model).items()},
                     "first_hop_m_per_s": hop, "first_zero_force_m_per_s": lost,
                     "min_force_n": {v: round(r["min_force_n"], 1) for v, r in runs.items()},
                     "force_std_n": stds})
        print(json.dumps(rows[-1]), flush=True)
    return rows


def run_env(controller: str, speed: float, native_impedance: float | None, tilt: float = 0.0,
            seed: int = 0, env_id: str = fbmpc_gym.ENV_ID_V0) -> dict:
    """One 6 s episode of ``controller`` on the circle at ``speed`` rad/s (see the docstring)."""
    spec = resolve_controller(controller)
    env = gym.make(env_id, state_variant=spec.state_variant, torque_pid=True,
                   task={"circle_angular_speed": speed, "duration": 6.0}, max_episode_steps=3000,
                   contact_native_impedance=native_impedance)
    policy = spec.build(env)
    obs, _ = env.reset(seed=seed, options={"tilt_deg": tilt})
    times, forces, errors, state, step, reason = [], [], [], None, 0, None
    while True:
        action, state = policy.predict(obs, state=state, episode_start=np.array([step == 0]),
                                       deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        times.append(info["time"])
        forces.append(info["contact_force_normal"])
        errors.append(info["force_error"])
        step += 1
        if terminated or truncated:
            reason = info["termination_reason"]
            break
    env.close()
    t, f, e = np.array(times), np.array(forces), np.array(errors)
    window = t >= 3.5
    ripple = f[window] - f[window].mean()
    spectrum = np.abs(np.fft.rfft(ripple * np.hanning(ripple.size)))
    peak = np.fft.rfftfreq(ripple.size, env.unwrapped.dt)[1 + int(np.argmax(spectrum[1:]))]
    return {"controller": controller, "rad_per_s": speed, "native_impedance": native_impedance,
            "tilt_deg": tilt, "termination": reason, "force_mae_n": round(float(np.mean(np.abs(e[window]))), 2),
            "zero_force_pct": round(float(100 * np.mean(f[window] <= 1e-3)), 2),
            "peak_hz": round(float(peak), 1)}


CANDIDATES = (0.5, 0.4, 0.3, 0.2)
"""The native impedances of v1's tip that the rig keeps on the table at 1.0 m/s."""

def run_margins() -> list[dict]:
    """v1's candidates in the rig: the first speed that hops at 50 N (in steps of 0.05 m/s
    from 1.0) and the push forces that stay on the table at 1.0 m/s."""
    rows = []
    for d in CANDIDATES:
        model = tip_rig(ContactParams(native_impedance=d, exact_native_stiffness=True))
        speeds = np.round(np.arange(1.0, 1.5001, 0.05), 2)
        hop = next((float(v) for v in speeds if slide(model, float(v))["force_std_n"] > 5.0), None)
        pushes = {push: slide(model, 1.0, push)["zero_force_pct"] == 0.0 for push in (50.0, 45.0, 40.0, 35.0)}
        rows.append({"native_impedance": d, "first_hop_m_per_s": hop,
                     "stays_on_at_1_m_per_s_with_push_n": [p for p, on in pushes.items() if on]})
    return rows


ENV_GRID = (
    *((c, w, None) for c in ("force", "impedance") for w in (3.0, 3.5, 3.75, 4.0, 4.5, 5.0, 6.0)),
    *((c, w, 0.5) for c in ("force", "impedance") for w in (3.0, 6.0, 8.0, 10.0, 12.0)),
)


def run_observer(stiffness: float, observer: bool, native_impedance: float | None,
                 env_id: str = fbmpc_gym.ENV_ID_V0) -> dict:
    """One 4 s episode of the force-feedback MPC with model K ``stiffness`` (N/m), see the
    module docstring."""
    from fbmpc_gym.agents.mpc import ForceFeedbackMPC  # noqa: PLC0415

    env = gym.make(env_id, state_variant="force", torque_pid=True,
                   contact_native_impedance=native_impedance)
    estimator = ForceFeedbackMPC.default_estimator
    if not observer:
        estimator = dataclasses.replace(estimator, disturbance_cutoff_hz=None)
    agent = ForceFeedbackMPC(env, contact_stiffness=stiffness, estimator=estimator)
    obs, _ = env.reset(seed=0, options={"tilt_deg": 0.0})
    state, forces, errors = None, [], []
    for step in range(2000):
        action, state = agent.predict(obs, state=state, episode_start=np.array([step == 0]),
                                      deterministic=True)
        obs, _, terminated, _, info = env.step(action)
        if info["time"] >= 3.0:
            forces.append(info["contact_force_normal"])
            errors.append(info["force_error"])
        if terminated:
            break
    env.close()
    return {"model_stiffness": stiffness, "observer": observer, "native_impedance": native_impedance,
            "force_mae_n": round(float(np.mean(np.abs(errors))), 2),
            "zero_force_pct": round(float(100 * np.mean(np.array(forces) <= 1e-3)), 2)}


def run_stiffness(stiffness: float, seed: int, env_id: str = fbmpc_gym.ENV_ID_V0) -> dict:
    """One full episode of the force-feedback MPC with model K ``stiffness`` (N/m) on the
    low-lift tip (see the module docstring)."""
    from fbmpc_gym.agents.mpc import ForceFeedbackMPC  # noqa: PLC0415
    from fbmpc_gym.evaluation import run_episode  # noqa: PLC0415

    env = gym.make(env_id, state_variant="force", torque_pid=True, contact_native_impedance=0.5)
    result = run_episode(env, ForceFeedbackMPC(env, contact_stiffness=stiffness), seed=seed,
                         options={"tilt_deg": 0.0})
    env.close()
    metrics = result.metrics
    return {"model_stiffness": stiffness, "seed": seed, "status": result.status, "reason": result.reason,
            "force_mae_n": None if metrics is None else round(metrics.force_mae_n, 2),
            "position_mae_mm": None if metrics is None else round(metrics.position_mae_mm, 2)}


def run_experiments(out: str, env_id: str = fbmpc_gym.ENV_ID_V0) -> None:
    from fbmpc_gym.evaluation.experiments import EXPERIMENTS, run_experiment  # noqa: PLC0415

    for name in ("fast-circle-tilt", "fast-circle-pushes"):
        base = EXPERIMENTS[name]
        experiment = dataclasses.replace(
            base, name=f"{name}-low-lift", plant={**base.plant, "contact_native_impedance": 0.5},
            description=base.description + " The tip's native contact at native_impedance 0.5.")
        outcome = run_experiment(experiment, f"{out}/{experiment.name}", workers=1, env_id=env_id)
        print(f"{experiment.name}: {outcome.wall_time_s:.0f} s, {outcome.out_dir}/experiment.md", flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("what", choices=("tip", "env", "observer", "stiffness", "experiments",
                                         "margins", "candidates"))
    parser.add_argument("--out", default="results/contact_lift", help="experiments: output directory")
    parser.add_argument("--env-id", default=fbmpc_gym.ENV_ID_V0, choices=fbmpc_gym.ENV_IDS,
                        help="env, observer, stiffness, experiments: the env (default %(default)s, "
                             "whose tip docs/contact.md's v0 sections diagnose)")
    parser.add_argument("--variants", default=None,
                        help="tip: semicolon-separated labels of TIP_VARIANTS (default all)")
    args = parser.parse_args()
    start = time.perf_counter()
    if args.what == "tip":
        run_tip(None if args.variants is None else [v.strip() for v in args.variants.split(";")])
    elif args.what == "env":
        for controller, speed, impedance in ENV_GRID:
            print(json.dumps(run_env(controller, speed, impedance, env_id=args.env_id)), flush=True)
        for controller in ("classical", "torque", "force", "impedance"):
            for impedance in (None, 0.5):
                print(json.dumps(run_env(controller, 6.0, impedance, tilt=4.0, env_id=args.env_id)),
                      flush=True)
    elif args.what == "observer":
        for impedance in (None, 0.5):
            for stiffness in (300.0, 1000.0):
                for observer in (True, False):
                    print(json.dumps(run_observer(stiffness, observer, impedance, args.env_id)),
                          flush=True)
    elif args.what == "stiffness":
        for stiffness, seed in ((100.0, 0), (300.0, 0), (300.0, 1), (1000.0, 0)):
            print(json.dumps(run_stiffness(stiffness, seed, args.env_id)), flush=True)
    elif args.what == "margins":
        for row in run_margins():
            print(json.dumps(row), flush=True)
    elif args.what == "candidates":
        for controller in ("force", "classical"):
            for speed in (6.0, 3.0):
                for impedance in CANDIDATES:
                    print(json.dumps(run_env(controller, speed, impedance, tilt=4.0,
                                             env_id=fbmpc_gym.ENV_ID)), flush=True)
    else:
        run_experiments(args.out, args.env_id)
    print(f"wall time {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
