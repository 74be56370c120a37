"""Reference timing of the classical OCP with Crocoddyl's native models and mim_solvers' SQP.

This script is the benchmark oracle of ``benchmarks/mpc_solve.py`` (issue 3 §7). It runs in its
own virtual environment, ``.venv-bench`` (``make bench`` creates it): crocoddyl 3.2.1 and
mim-solvers 0.3.0 are built against pin 4.0.0 and return garbage or crash with the pin 4.1 of
the main environment (DESIGN §1c). It therefore imports nothing from ``fbmpc_gym``; it only
reads the package's robot file ``fbmpc_gym/assets/iiwa14.xml`` by path.

The OCP (paper Section III, DESIGN §2 and §4), rebuilt from Crocoddyl's own models:

* robot: ``pin.buildModelFromMJCF(iiwa14.xml)``, joint A7 locked at 0 by
  ``pin.buildReducedModel`` (6 joints), operational frame ``contact`` (ball-tip centre);
* dynamics: ``DifferentialActionModelContactFwdDynamics`` with one ``ContactModel1D`` along
  world z (``LOCAL_WORLD_ALIGNED``, Baumgarte gains [0, 10]: p̈z + 10·ṗz = 0) on the nodes whose
  contact flag is set, ``DifferentialActionModelFreeFwdDynamics`` on the others;
  ``IntegratedActionModelEuler`` (semi-implicit: v⁺ = v + Δt·a, q⁺ = q + Δt·v⁺), Δt = 3 ms,
  N = 5 running nodes plus a terminal node;
* costs (Crocoddyl's convention: a term costs c·½Σ(wᵢrᵢ)², i.e. activation weights c·wᵢ²;
  running terms are multiplied by Δt by the integrator, terminal terms are not):

  ============  =======================================  ==============================
  name          residual                                 nodes
  ============  =======================================  ==============================
  posture       ``ResidualModelState`` x − (q_ref, 0)    all; weights c·(Q_q², Q_dq²)
  torque        τ − τg: ``ResidualModelContactControl    running (``ControlGrav`` on
                Grav`` (τg = g(q) − Jᵀλ)                 free nodes)
  translation   ``ResidualModelFrameTranslation`` p − p̄   all; per node and axis
  velocity      ``ResidualModelFrameVelocity`` (linear   all; terminal weight apart
                part only, LOCAL_WORLD_ALIGNED)
  rotation      ``ResidualModelFrameRotation`` to        all
                rpy (π, 0, π)
  force         ``ResidualModelContactForce`` λ − λ̄       running contact nodes
  ============  =======================================  ==============================

* solver: ``mim_solvers.SolverSQP`` (filter line search), at most 8 iterations, termination
  tolerance 1e-4 on mim_solvers' KKT residual, warm-started from its own previous solution
  shifted by one node with node 0 set to the measured x0, as fbmpc_gym's solver does (the
  first solve starts from x0 repeated and gravity compensation g(q0)).

Known differences with ``fbmpc_gym``'s classical OCP (documented in the benchmark report):

* joint damping (0.5 N·m·s/rad in the MJCF) is ignored by Crocoddyl's free and contact forward
  dynamics, and no native actuation model can add −D·dq. The timed run uses the native models
  without damping. ``--damping-check`` re-solves the whole sequence with a Python actuation
  model τ = u − D·dq (untimed for the ratio: Python callbacks) and reports how much the first
  control changes;
* the orientation residual is Crocoddyl's log3(R̄ᵀR); ours is vee(R̄ᵀR − RᵀR̄)/2 = sin θ·axis
  (equal to first order);
* with damping in the model, our torque residual is still u − τg; Crocoddyl's
  ``ContactControlGrav`` uses the actuation's τ, which is u − D·dq in the damping check;
* the KKT residuals of the two solvers are defined alike (max-norm of stationarity and gaps)
  but not identically; mim_solvers' line search is a filter, ours an l1-merit Armijo search.

Measured equivalence (first solve of a recorded closed-loop sequence, our 8-iteration
trajectory evaluated here with the damped actuation): the dynamics gaps equal ours to 1e-15,
and the cost equals ours to 1e-7 (relative) once log3 is replaced by sin θ; with log3 it is
1 % higher (a 0.2 rad orientation error). The reference runs single-threaded, as ours does
(``problem.nthreads = 1``, see below).

Input files
-----------
``--npz FILE`` (written by ``benchmarks/mpc_solve.py``; ``--synthetic`` makes one), with T solves
and N + 1 = 6 nodes:

================  ===========  ======  ===================================================
array             shape        unit    meaning
================  ===========  ======  ===================================================
times             (T,)         s       time of each solve
x0                (T, 12)      rad,    initial state (q, dq) of each solve
                               rad/s
p_ref             (T, N+1, 3)  m       contact-frame position reference per node
force_ref         (T, N+1)     N       normal force reference per node
contact_active    (T, N+1)     0/1     contact model (and force cost) on at that node
translation       (T, N+1, 3)  -       optional: c of the translation term per node and axis
                                       (needed when the weights say ``"translation": "npz"``)
u0                (T, 6)       N·m     optional: fbmpc_gym's first control, for comparison
================  ===========  ======  ===================================================

``--weights FILE`` (default: the npz path with ``.json`` instead of ``.npz``), a JSON object:

=====================  =================================================================
key                    meaning
=====================  =================================================================
dt, horizon            node duration Δt (s) and number of running nodes N
q_ref                  (6,) posture reference, rad
posture                c of the state regularisation
posture_q, posture_dq  (6,) per-joint weights Q on q − q_ref and on dq
torque                 c of τ − τg (running nodes)
translation            c of the position term: a number (all nodes, all axes), or the
                       string ``"npz"`` (the npz array ``translation`` gives c per node and
                       axis, 0 for an untracked axis)
velocity               c of the frame linear velocity on running nodes
velocity_terminal      c of the frame linear velocity on the terminal node
rotation               c of the orientation term, reference ``rotation_rpy``
rotation_rpy           (3,) reference roll, pitch, yaw, rad (default [π, 0, π])
force                  c of λ − λ̄ (running contact nodes)
baumgarte_gains        optional, default [0, 10]
damping                optional (6,) joint damping for ``--damping-check``, N·m·s/rad
                       (default: the model's, read from the MJCF)
max_iterations         optional, default 8
tolerance              optional, default 1e-4
=====================  =================================================================

Output: ``--out FILE`` (JSON) with the median, p95, max and mean solve time (s), mean
iterations (counted as linearisations, like ``fbmpc_gym``'s ``SolverStats.iterations``: mim_solvers'
``iter`` + 1 for a converged solve), the number of solves that did not converge, the per-solve times and iterations, and, when the npz has ``u0``, the max and
median |u0_ours − u0_crocoddyl| (N·m).

Usage::

    .venv-bench/bin/python benchmarks/crocoddyl_reference.py --self-check
    .venv-bench/bin/python benchmarks/crocoddyl_reference.py --synthetic /tmp/syn.npz
    .venv-bench/bin/python benchmarks/crocoddyl_reference.py --npz /tmp/syn.npz --out r.json
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import json
import math
import os
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
MJCF = REPO / "fbmpc_gym" / "assets" / "iiwa14.xml"
REQUIRED_PIN = "4.0.0"
FRAME = "contact"
LOCKED_JOINT = "A7"
Q0 = np.array([0.0, math.pi / 3, 0.0, -1.13446, 0.2, math.pi / 4])


# mim_solvers 0.3.0 is built with OpenMP and runs its per-node loops on
# ``problem.nthreads`` threads (default 2 here). With N = 5 a second thread only adds
# synchronisation, and on this shared 2-core machine the main thread spin-waits for a
# descheduled worker: measured runs of solves at 50-230 ms (CPU-bound) instead of 0.3 ms.
# Our solver is single-threaded, and so is the reference: ``problem.nthreads = 1``.
os.environ.setdefault("OMP_NUM_THREADS", "1")


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C-level stdout and stderr: Crocoddyl notes that its own build has no
    multithreading when ``nthreads`` is set (true for crocoddyl, whereas mim_solvers does read
    ``nthreads``)."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 1)
            os.dup2(devnull.fileno(), 2)
            yield
            ctypes.CDLL(None).fflush(None)  # the note may sit in the C stdio buffer
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        os.close(saved[0])
        os.close(saved[1])


def _import_oracle():
    """Import pinocchio, crocoddyl and mim_solvers, refusing a pin the oracle is not built for."""
    import pinocchio as pin

    if pin.__version__ != REQUIRED_PIN:
        sys.exit(
            f"crocoddyl_reference.py needs pin=={REQUIRED_PIN} (crocoddyl 3.2.1 is built against "
            f"it), this interpreter has pin {pin.__version__}: run it with .venv-bench/bin/python "
            "(make bench creates that environment)"
        )
    import crocoddyl
    import mim_solvers

    return pin, crocoddyl, mim_solvers


pin, crocoddyl, mim_solvers = _import_oracle()


def load_model() -> "pin.Model":
    """The 6-joint Pinocchio model: the package's MJCF with A7 locked at 0."""
    full = pin.buildModelFromMJCF(str(MJCF))
    return pin.buildReducedModel(full, [full.getJointId(LOCKED_JOINT)], pin.neutral(full))


class DampedActuation(crocoddyl.ActuationModelAbstract):
    """Full actuation with viscous joint damping, τ = u − D·dq (Python: for checks only)."""

    def __init__(self, state, damping: np.ndarray) -> None:
        crocoddyl.ActuationModelAbstract.__init__(self, state, state.nv)
        self.damping = np.asarray(damping, dtype=float)
        self._nv = state.nv

    def calc(self, data, x, u=None):
        if u is None:
            data.tau[:] = -self.damping * x[self._nv:]
        else:
            data.tau[:] = u - self.damping * x[self._nv:]

    def calcDiff(self, data, x, u=None):
        nv = self._nv
        dtau_dx = np.zeros((nv, 2 * nv))
        dtau_dx[:, nv:] = -np.diag(self.damping)
        data.dtau_dx[:, :] = dtau_dx
        if u is not None:
            data.dtau_du[:, :] = np.eye(nv)

    def commands(self, data, x, tau):
        data.u[:] = tau + self.damping * x[self._nv:]

    def torqueTransform(self, data, x, u):
        data.Mtau[:, :] = np.eye(self._nv)


class Node:
    """One node of the OCP: its integrated action model and handles on the costs it changes."""

    def __init__(self, iam, costs, dt):
        self.iam = iam
        self.costs = costs
        self.dt = dt

    def cost(self, name):
        return self.costs.costs[name].cost


class ClassicalOCP:
    """The classical OCP with Crocoddyl's native models; references updated per solve."""

    def __init__(self, weights: dict, damping: np.ndarray | None = None) -> None:
        self.model = load_model()
        self.state = crocoddyl.StateMultibody(self.model)
        self.nv = self.model.nv
        self.nu = self.model.nv
        self.frame_id = self.model.getFrameId(FRAME)
        self.weights = weights
        self.dt = float(weights["dt"])
        self.horizon = int(weights["horizon"])
        self.gains = np.array(weights.get("baumgarte_gains", [0.0, 10.0]), dtype=float)
        rpy = weights.get("rotation_rpy", [math.pi, 0.0, math.pi])
        self.rotation_ref = pin.rpy.rpyToMatrix(*rpy)
        self.q_ref = np.asarray(weights["q_ref"], dtype=float)
        self.damping = damping
        if damping is None:
            self.actuation = crocoddyl.ActuationModelFull(self.state)
        else:
            self.actuation = DampedActuation(self.state, damping)
        # Per running node, a free and a contact model; the terminal node is free.
        self.free_nodes = [self._node(contact=False, terminal=False) for _ in range(self.horizon)]
        self.contact_nodes = [self._node(contact=True, terminal=False) for _ in range(self.horizon)]
        self.terminal = self._node(contact=False, terminal=True)
        self.pattern = [False] * self.horizon
        with _quiet_stdout():
            self.problem = crocoddyl.ShootingProblem(
                np.concatenate([self.q_ref, np.zeros(self.nv)]),
                [n.iam for n in self.free_nodes],
                self.terminal.iam,
            )
            self.problem.nthreads = 1
            self.solver = mim_solvers.SolverSQP(self.problem)
        self.solver.termination_tolerance = float(weights.get("tolerance", 1e-4))
        self.solver.use_filter_line_search = True
        self.solver.with_callbacks = False
        self.max_iterations = int(weights.get("max_iterations", 8))
        self.pin_data = self.model.createData()

    # ------------------------------------------------------------------ construction
    def _node(self, contact: bool, terminal: bool) -> Node:
        w = self.weights
        state, nu, fid = self.state, self.nu, self.frame_id
        costs = crocoddyl.CostModelSum(state, nu)
        posture_w = w["posture"] * np.concatenate(
            [np.square(w["posture_q"]), np.square(w["posture_dq"])]
        )
        x_ref = np.concatenate([self.q_ref, np.zeros(self.nv)])
        costs.addCost(
            "posture",
            crocoddyl.CostModelResidual(
                state,
                crocoddyl.ActivationModelWeightedQuad(posture_w),
                crocoddyl.ResidualModelState(state, x_ref, nu),
            ),
            1.0,
        )
        costs.addCost(
            "translation",
            crocoddyl.CostModelResidual(
                state,
                crocoddyl.ActivationModelWeightedQuad(np.ones(3)),
                crocoddyl.ResidualModelFrameTranslation(state, fid, np.zeros(3), nu),
            ),
            1.0,
        )
        c_velocity = w["velocity_terminal"] if terminal else w["velocity"]
        costs.addCost(
            "velocity",
            crocoddyl.CostModelResidual(
                state,
                crocoddyl.ActivationModelWeightedQuad(
                    np.array([c_velocity] * 3 + [0.0] * 3)
                ),
                crocoddyl.ResidualModelFrameVelocity(
                    state, fid, pin.Motion.Zero(), pin.LOCAL_WORLD_ALIGNED, nu
                ),
            ),
            1.0,
        )
        costs.addCost(
            "rotation",
            crocoddyl.CostModelResidual(
                state,
                crocoddyl.ActivationModelQuad(3),
                crocoddyl.ResidualModelFrameRotation(state, fid, self.rotation_ref, nu),
            ),
            float(w["rotation"]),
        )
        if contact:
            contacts = crocoddyl.ContactModelMultiple(state, nu)
            contacts.addContact(
                "contact_z",
                crocoddyl.ContactModel1D(
                    state, fid, 0.0, pin.LOCAL_WORLD_ALIGNED, np.eye(3), nu, self.gains
                ),
            )
            if not terminal:
                costs.addCost(
                    "torque",
                    crocoddyl.CostModelResidual(
                        state,
                        crocoddyl.ActivationModelQuad(nu),
                        crocoddyl.ResidualModelContactControlGrav(state, nu),
                    ),
                    float(w["torque"]),
                )
                costs.addCost(
                    "force",
                    crocoddyl.CostModelResidual(
                        state,
                        crocoddyl.ActivationModelQuad(1),
                        crocoddyl.ResidualModelContactForce(
                            state, fid, pin.Force.Zero(), 1, nu, True
                        ),
                    ),
                    float(w["force"]),
                )
            dam = crocoddyl.DifferentialActionModelContactFwdDynamics(
                state, self.actuation, contacts, costs, 0.0, True
            )
        else:
            if not terminal:
                costs.addCost(
                    "torque",
                    crocoddyl.CostModelResidual(
                        state,
                        crocoddyl.ActivationModelQuad(nu),
                        crocoddyl.ResidualModelControlGrav(state, nu),
                    ),
                    float(w["torque"]),
                )
            dam = crocoddyl.DifferentialActionModelFreeFwdDynamics(state, self.actuation, costs)
        dt = 0.0 if terminal else self.dt
        return Node(crocoddyl.IntegratedActionModelEuler(dam, dt), costs, dt)

    # ------------------------------------------------------------------ per solve
    def set_references(self, x0, p_ref, force_ref, contact_active, translation) -> None:
        """Point the problem at one solve's x0 and node references (untimed)."""
        for k in range(self.horizon):
            active = bool(contact_active[k] > 0.5)
            if active != self.pattern[k]:
                chosen = self.contact_nodes[k] if active else self.free_nodes[k]
                self.problem.updateModel(k, chosen.iam)
                self.pattern[k] = active
            node = self.contact_nodes[k] if active else self.free_nodes[k]
            node.cost("translation").residual.reference = p_ref[k]
            node.cost("translation").activation.weights = translation[k]
            if active:
                force = pin.Force(np.array([0.0, 0.0, force_ref[k], 0.0, 0.0, 0.0]))
                node.cost("force").residual.reference = force
        self.terminal.cost("translation").residual.reference = p_ref[self.horizon]
        self.terminal.cost("translation").activation.weights = translation[self.horizon]
        self.problem.x0 = x0

    def gravity(self, q):
        return pin.computeGeneralizedGravity(self.model, self.pin_data, q).copy()

    def solve(self, xs_init, us_init) -> tuple[float, int]:
        """One timed SQP solve; returns (wall time s, linearisations).

        mim_solvers' ``iter`` counts accepted-or-tried steps: a solve that converges at the
        KKT check of linearisation k + 1 reports k. We count linearisations, as
        ``fbmpc_gym``'s ``SolverStats.iterations`` does: iter + 1 if converged, else iter.
        """
        start = time.perf_counter()
        converged = self.solver.solve(xs_init, us_init, self.max_iterations, False)
        elapsed = time.perf_counter() - start
        steps = int(self.solver.iter)
        return elapsed, steps + 1 if converged else steps


# ---------------------------------------------------------------------- sequences
def translation_weights(weights: dict, data, T: int, n_nodes: int) -> np.ndarray:
    spec = weights["translation"]
    if isinstance(spec, str):
        if spec != "npz" or "translation" not in data:
            raise SystemExit('weights["translation"] is "npz" but the npz has no translation array')
        return np.asarray(data["translation"], dtype=float)
    return np.full((T, n_nodes, 3), float(spec))


def run_sequence(ocp: ClassicalOCP, data, weights: dict, warmup: int) -> dict:
    times = np.asarray(data["times"], float)
    x0s = np.asarray(data["x0"], float)
    p_ref = np.asarray(data["p_ref"], float)
    force_ref = np.asarray(data["force_ref"], float)
    contact = np.asarray(data["contact_active"], float)
    T = len(times)
    n_nodes = ocp.horizon + 1
    if x0s.shape != (T, 2 * ocp.nv) or p_ref.shape != (T, n_nodes, 3):
        raise SystemExit(
            f"npz shapes do not fit N={ocp.horizon}, nv={ocp.nv}: x0 {x0s.shape}, p_ref {p_ref.shape}"
        )
    translation = translation_weights(weights, data, T, n_nodes)
    solve_times = np.empty(T)
    iterations = np.empty(T, dtype=int)
    u0 = np.empty((T, ocp.nu))
    costs = np.empty(T)
    kkt = np.empty(T)

    def cold_start(x0):
        xs = [x0.copy() for _ in range(n_nodes)]
        us = [ocp.gravity(x0[: ocp.nv]) for _ in range(ocp.horizon)]
        return xs, us

    # Warm-up: exercise every model once (first calls allocate), then start the sequence cold.
    for i in range(min(warmup, T)):
        ocp.set_references(x0s[i], p_ref[i], force_ref[i], contact[i], translation[i])
        ocp.solve(*cold_start(x0s[i]))
    xs, us = None, None
    for i in range(T):
        ocp.set_references(x0s[i], p_ref[i], force_ref[i], contact[i], translation[i])
        if xs is None:
            xs_init, us_init = cold_start(x0s[i])
        else:
            # Shifted by one node, row 0 replaced by the measured x0 (as fbmpc_gym's solver).
            xs_init = [x0s[i].copy()] + list(xs[2:]) + [xs[-1]]
            us_init = list(us[1:]) + [us[-1]]
        solve_times[i], iterations[i] = ocp.solve(xs_init, us_init)
        xs = [np.array(x) for x in ocp.solver.xs]
        us = [np.array(u) for u in ocp.solver.us]
        u0[i] = us[0]
        costs[i] = ocp.solver.cost
        kkt[i] = ocp.solver.KKT
    return {
        "solve_times": solve_times,
        "iterations": iterations,
        "u0": u0,
        "cost": costs,
        "kkt": kkt,
        "tolerance": ocp.solver.termination_tolerance,
    }


def summary(result: dict) -> dict:
    t = result["solve_times"]
    return {
        "n_solves": int(len(t)),
        "median_s": float(np.median(t)),
        "p95_s": float(np.percentile(t, 95)),
        "max_s": float(np.max(t)),
        "mean_s": float(np.mean(t)),
        "mean_iterations": float(np.mean(result["iterations"])),
        "max_iterations_hit": int(np.sum(result["kkt"] > result["tolerance"])),
        "median_kkt": float(np.median(result["kkt"])),
        "max_kkt": float(np.max(result["kkt"])),
        "finite": bool(np.all(np.isfinite(result["u0"]))),
    }


def _u0_difference(a: np.ndarray, b: np.ndarray) -> dict:
    d = np.max(np.abs(a - b), axis=1)
    return {"max_nm": float(np.max(d)), "median_nm": float(np.median(d)), "p95_nm": float(np.percentile(d, 95))}


# ---------------------------------------------------------------------- synthetic data and checks
def default_weights(dt: float = 0.003, horizon: int = 5) -> dict:
    """DESIGN §4's classical weights, translation per node in the npz."""
    return {
        "dt": dt,
        "horizon": horizon,
        "q_ref": Q0.tolist(),
        "posture": 0.02,
        "posture_q": [20.0, 20.0, 20.0, 10.0, 10.0, 10.0],
        "posture_dq": [2.0] * 6,
        "torque": 1e-4,
        "translation": "npz",
        "velocity": 0.05,
        "velocity_terminal": 1.0,
        "rotation": 20.0,
        "rotation_rpy": [math.pi, 0.0, math.pi],
        "force": 1000.0,
        "baumgarte_gains": [0.0, 10.0],
        "max_iterations": 8,
        "tolerance": 1e-4,
    }


def write_synthetic(path: pathlib.Path, duration: float = 2.0, rate: float = 500.0) -> None:
    """A synthetic sequence: x0 = (q0, 0) at every solve, contact off before 1 s, then on.

    References follow DESIGN §2 (target (0.65, 0, 0.025), force ramp from 5 N at 1 s).
    """
    weights = default_weights()
    N, dt = weights["horizon"], weights["dt"]
    times = np.arange(int(round(duration * rate))) / rate
    T = len(times)
    node_t = times[:, None] + dt * np.arange(N + 1)[None, :]
    target = np.array([0.65, 0.0, 0.025])
    p_ref = np.broadcast_to(target, (T, N + 1, 3)).copy()
    contact = (node_t >= 1.0).astype(float)
    force_ref = np.where(node_t >= 1.0, 5.0 + 45.0 * np.clip(node_t - 1.0, 0.0, 1.0), 0.0)
    translation = np.empty((T, N + 1, 3))
    for i, t in enumerate(times):
        for k in range(N + 1):
            tk = node_t[i, k]
            terminal = k == N
            if tk < 0.5:
                c = 100.0 if terminal else 65.0
            elif tk < 1.0:
                c = 100.0 if terminal else min(2.0 * k, 5.0)
            elif tk < 3.0:
                c = 2.0
            else:
                c = 60.0
            translation[i, k] = c
    x0 = np.tile(np.concatenate([Q0, np.zeros(6)]), (T, 1))
    np.savez(path, times=times, x0=x0, p_ref=p_ref, force_ref=force_ref,
             contact_active=contact, translation=translation)
    path.with_suffix(".json").write_text(json.dumps(weights, indent=2))


def _dynamics_check(ocp: ClassicalOCP, rng: np.random.Generator) -> float:
    """Max deviation of Crocoddyl's free and contact dynamics from direct Pinocchio/numpy ones.

    Free: ddq against ``pin.aba``. Contact: ddq and λ against a numpy solve of the KKT system
    [M −Jzᵀ; Jz 0][ddq; λ] = [u − h; −(J̇z·dq + 10·ṗz)] (λ the force on the robot along +z).
    """
    model, data, nv = ocp.model, ocp.pin_data, ocp.nv
    worst = 0.0
    for _ in range(5):
        q = Q0 + rng.uniform(-0.5, 0.5, nv)
        v = rng.uniform(-1.0, 1.0, nv)
        u = ocp.gravity(q) + rng.uniform(-5.0, 5.0, nv)
        x = np.concatenate([q, v])
        free = ocp.free_nodes[0].iam.differential
        free_data = free.createData()
        free.calc(free_data, x, u)
        worst = max(worst, np.max(np.abs(free_data.xout - pin.aba(model, data, q, v, u))))
        contact = ocp.contact_nodes[0].iam.differential
        contact_data = contact.createData()
        contact.calc(contact_data, x, u)
        pin.forwardKinematics(model, data, q, v, np.zeros(nv))
        pin.updateFramePlacements(model, data)
        jz = pin.computeFrameJacobian(model, data, q, ocp.frame_id, pin.LOCAL_WORLD_ALIGNED)[2]
        drift = pin.getFrameClassicalAcceleration(model, data, ocp.frame_id,
                                                  pin.LOCAL_WORLD_ALIGNED).linear[2]
        vz = pin.getFrameVelocity(model, data, ocp.frame_id, pin.LOCAL_WORLD_ALIGNED).linear[2]
        mass = pin.crba(model, data, q)
        mass = np.triu(mass) + np.triu(mass, 1).T
        h = pin.rnea(model, data, q, v, np.zeros(nv))
        kkt = np.block([[mass, -jz[:, None]], [jz[None, :], np.zeros((1, 1))]])
        rhs = np.concatenate([u - h, [-(drift + ocp.gains[1] * vz)]])
        solution = np.linalg.solve(kkt, rhs)
        force = contact_data.multibody.contacts.contacts["contact_z"].f.linear[2]
        worst = max(worst, np.max(np.abs(contact_data.xout - solution[:nv])),
                    abs(force - solution[nv]) / max(1.0, abs(solution[nv])))
    return float(worst)


def self_check() -> None:
    """Import, compare the dynamics with Pinocchio, solve a tiny problem; fail loudly if broken.

    crocoddyl 3.2.1 with a pin other than 4.0.0 crashes or returns garbage (DESIGN §1c): this
    catches both, the garbage by checking Crocoddyl's dynamics against direct computations and
    the solver's result against what the problem implies (converged, rigid force on reference).
    """
    weights = default_weights()
    ocp = ClassicalOCP(weights)
    N = ocp.horizon
    deviation = _dynamics_check(ocp, np.random.default_rng(0))
    if not deviation < 1e-8:
        sys.exit(f"crocoddyl self-check FAILED: dynamics deviate from Pinocchio by {deviation:.3g}"
                 " (crocoddyl 3.2.1 needs pin==4.0.0)")
    x0 = np.concatenate([Q0, np.zeros(6)])
    pin.framesForwardKinematics(ocp.model, ocp.pin_data, Q0)
    p0 = ocp.pin_data.oMf[ocp.frame_id].translation.copy()
    p_ref = np.tile(p0 + np.array([0.0, 0.0, -0.01]), (N + 1, 1))
    for contact_on in (False, True):
        ocp.set_references(x0, p_ref, np.full(N + 1, 20.0), np.full(N + 1, float(contact_on)),
                           np.full((N + 1, 3), 65.0))
        xs = [x0.copy() for _ in range(N + 1)]
        us = [ocp.gravity(Q0) for _ in range(N)]
        cost_start = ocp.problem.calc(xs, us)
        ocp.solver.solve(xs, us, 50, False)
        u0 = np.array(ocp.solver.us[0])
        ok = bool(np.all(np.isfinite(u0))) and ocp.solver.cost <= cost_start
        ok = ok and ocp.solver.KKT < 1e-4
        if contact_on:
            force = ocp.problem.runningDatas[0].differential.multibody.contacts.contacts[
                "contact_z"].f.linear[2]
            # With a rigid contact the solver reaches the force reference almost exactly.
            ok = ok and abs(force - 20.0) < 0.1
        if not ok:
            sys.exit(
                f"crocoddyl self-check FAILED (contact={contact_on}): cost {cost_start} -> "
                f"{ocp.solver.cost}, KKT {ocp.solver.KKT}, u0 {u0}: the oracle is broken "
                "(crocoddyl 3.2.1 needs pin==4.0.0)"
            )
    print(
        f"crocoddyl self-check OK: pin {pin.__version__}, crocoddyl {crocoddyl.__version__}; "
        f"dynamics match Pinocchio to {deviation:.1e}; free and contact solves converged"
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--npz", type=pathlib.Path, help="sequence of solves (see the docstring)")
    parser.add_argument("--weights", type=pathlib.Path, help="weights JSON (default: next to the npz)")
    parser.add_argument("--out", type=pathlib.Path, help="write the results JSON here")
    parser.add_argument("--warmup", type=int, default=20, help="untimed solves before the run")
    parser.add_argument("--damping-check", action="store_true",
                        help="also solve with a Python actuation model τ = u − D·dq and compare u0")
    parser.add_argument("--synthetic", type=pathlib.Path,
                        help="write a synthetic npz (+ weights JSON) to this path and exit")
    parser.add_argument("--self-check", action="store_true", help="import + tiny solve, then exit")
    args = parser.parse_args(argv)
    if args.self_check:
        self_check()
        return 0
    if args.synthetic is not None:
        write_synthetic(args.synthetic)
        print(f"wrote {args.synthetic} and {args.synthetic.with_suffix('.json')}")
        return 0
    if args.npz is None:
        parser.error("give --npz, --synthetic or --self-check")
    weights_path = args.weights or args.npz.with_suffix(".json")
    weights = json.loads(weights_path.read_text())
    data = dict(np.load(args.npz))

    ocp = ClassicalOCP(weights)
    result = run_sequence(ocp, data, weights, args.warmup)
    report = {
        "oracle": {"pin": pin.__version__, "crocoddyl": crocoddyl.__version__,
                   "solver": "mim_solvers.SolverSQP", "damping": "ignored (native models)"},
        "summary": summary(result),
        "solve_times_s": result["solve_times"].tolist(),
        "iterations": result["iterations"].tolist(),
    }
    s = report["summary"]
    print(
        f"crocoddyl+mim_solvers classical: {s['n_solves']} solves, median "
        f"{s['median_s'] * 1e3:.3f} ms, p95 {s['p95_s'] * 1e3:.3f} ms, max {s['max_s'] * 1e3:.3f} ms, "
        f"mean iterations {s['mean_iterations']:.2f} (linearisations; not converged in "
        f"{s['max_iterations_hit']} solves)"
    )
    if "u0" in data:
        report["u0_vs_ours"] = _u0_difference(result["u0"], np.asarray(data["u0"], float))
        d = report["u0_vs_ours"]
        print(f"  |u0 ours - u0 crocoddyl|: median {d['median_nm']:.3g}, p95 {d['p95_nm']:.3g}, "
              f"max {d['max_nm']:.3g} N·m")
    if args.damping_check:
        damping = np.asarray(weights.get("damping", load_model().damping), float)
        damped = ClassicalOCP(weights, damping=damping)
        result_d = run_sequence(damped, data, weights, min(args.warmup, 2))
        sd = summary(result_d)
        report["damping_check"] = {
            "damping": damping.tolist(),
            "summary_python_actuation": sd,
            "u0_native_vs_damped": _u0_difference(result["u0"], result_d["u0"]),
        }
        d = report["damping_check"]["u0_native_vs_damped"]
        print(f"  damping check (τ = u − D·dq, Python actuation, D = {damping[0]}): "
              f"|u0 native - u0 damped| median {d['median_nm']:.3g}, max {d['max_nm']:.3g} N·m; "
              f"median {sd['median_s'] * 1e3:.3f} ms (Python callbacks, not comparable)")
        if "u0" in data:
            report["damping_check"]["u0_damped_vs_ours"] = _u0_difference(
                result_d["u0"], np.asarray(data["u0"], float))
            d = report["damping_check"]["u0_damped_vs_ours"]
            print(f"  |u0 ours - u0 crocoddyl damped|: median {d['median_nm']:.3g}, "
                  f"max {d['max_nm']:.3g} N·m")
    if args.out is not None:
        args.out.write_text(json.dumps(report))
        print(f"  wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
