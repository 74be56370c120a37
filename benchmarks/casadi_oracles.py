r"""FATROP and CasADi's SQP with HPIPM beside our solver, on the recorded closed-loop problems.

The benchmark oracles of ``benchmarks/mpc_solve.py`` that run in the main environment (casadi
is a runtime dependency): every recorded problem of a closed-loop episode (``recording.py``:
the delay-predicted x0, the node parameters, our agent's warm start) is solved again by
structure-exploiting solvers that CasADi 3.8 ships, on **our OCP exactly**, for all three
formulations.

**The NLP** (:class:`MultipleShootingNLP`) is built once per formulation from the stage
functions our code generation compiles (``OptimalControlProblem.stage_functions()``: the same
dynamics, residuals and parameters)::

    w = (u_0, x_1, u_1, ..., x_{N-1}, u_{N-1}, x_N)        decision variables, n_w
    q = (x_hat, p_0, ..., p_N)                              NLP parameters, n_q
    f(w, q) = sum_{k<N} 1/2 ||r_k(x_k, u_k, p_k)||^2 + 1/2 ||r_N(x_N, p_N)||^2
    g(w, q) = (x_{k+1} - F(x_k, u_k, p_k))_{k=0..N-1} = 0,  x_0 = x_hat

x_0 is the measured state, not a variable, as in our solver (which sets x_0 = x_hat before the
first iteration). The gap rows are written x_{k+1} - F, the form FATROP's structure detection
requires; with x_0 eliminated, FATROP and HPIPM detect N + 1 stages whose first "state" is u_0
and the others (x_k, u_k), and no constraint but the dynamics (no interior-point iterations on
an initial-state constraint). Every solver gets the same first iterate as ours: the recorded
initial guess after ``SQPOptions.state_guess``.

**The derivatives** are written out per stage (:data:`STAGE_SYMBOLS`) and assembled over the
horizon; the Hessian of the Lagrangian is either

* ``"gauss_newton"``: ``lam_f * blockdiag(J_k^T J_k)``, J_k = d r_k / d(x_k, u_k): ours, or
* ``"exact"``: ``blockdiag(d^2/d(x_k, u_k)^2 [lam_f l_k - lam_k^T F_k])``.

They are compiled to one C library per formulation, solver and Hessian, with our solver's
compiler flags (``SQPOptions.optimization_flag``, ``native_cpu``), cached on disk beside our
solver's libraries, and handed to CasADi as the NLP (``nlpsol(name, plugin, external("nlp",
library))``: CasADi takes ``nlp_f``, ``nlp_jac_g``, ``nlp_hess_l``, ... from the library
instead of generating them, and the oracle checks that it did).

**The oracles** (:data:`ORACLES`):

=============  ==========================================================================
name           solver
=============  ==========================================================================
fatrop         ``nlpsol('fatrop')``, structure detection ``auto``: FATROP's interior-point
               method with its own (exact-Hessian) Newton step and inertia correction; not
               in :data:`DEFAULT_ORACLES` (its library compiles for minutes)
fatrop_gn      the same with our Gauss-Newton Hessian
sqp_hpipm      ``nlpsol('sqpmethod')``, Gauss-Newton Hessian, ``qpsol='hpipm'`` (the Riccati
               interior-point QP solver of acados; structure detected by the interface; mode
               ``speed_abs`` with the equality multipliers computed, see the code)
sqp_fatrop     ``nlpsol('sqpmethod')``, Gauss-Newton Hessian, ``qpsol='fatrop'``: FATROP as
               the QP solver of an SQP, the nearest CasADi 3.8 has to an "SQP mode" of FATROP
=============  ==========================================================================

Every oracle runs with our stopping tolerance and iteration budget (sqpmethod ``tol_pr``,
``tol_du`` and ``max_iter``; FATROP ``tol`` and ``max_iter``).

Each solve reports its status, its iterations counted as linearisations (as ours and the
Crocoddyl oracle's: the solver's calls of ``nlp_jac_g`` / ``nlp_jac_fg``), and its time split
by CasADi's ``stats()`` timers: ``wall_s`` (the Python call, its arguments converted to
``casadi.DM`` before the timer), ``solver_s`` (``t_wall_total``,
the solver inside CasADi), ``function_s`` (the ``t_wall_nlp_*`` timers: our compiled functions
and CasADi's call of them), ``linear_algebra_s`` (HPIPM's QPs, ``t_wall_QP``; FATROP's search
directions, ``compute_sd_time``); ``wall_s - solver_s`` is CasADi's function-call overhead.

**The comparison** (:func:`compare`, as ``mpc_solve.compare_equal_problems`` does for
Crocoddyl), every recorded problem from the same initial guess:

* agreement at ``AGREEMENT_TOLERANCE``: the optimal cost and the first controls of each oracle
  against ours, relative, goal ``AGREEMENT_GOAL``; our KKT residual at the oracle's solution;
* time at ``REPLAY_TOLERANCE`` (each solver its own stopping test: ours the KKT residual,
  sqpmethod ``tol_pr`` and ``tol_du`` at the tolerance, FATROP its scaled NLP error), on the
  solves both converged: the ratio ours / oracle per solve (median, p95), of the wall time and
  of the solver time, the iterations, and the per-iteration ratio.

An oracle that converges none of its first ``--probe`` solves is reported with its statuses
and not run further (a failing solve takes up to the whole iteration budget).

Usage::

    .venv/bin/python benchmarks/casadi_oracles.py                  # 3 formulations, 10 s each
    .venv/bin/python benchmarks/casadi_oracles.py --duration 2 --formulations force
    .venv/bin/python benchmarks/casadi_oracles.py --oracles fatrop fatrop_gn sqp_hpipm sqp_fatrop

``mpc_solve.py --casadi`` runs the same comparison on its recorded episodes (``make bench``).
Output: the table on stdout and ``--out-dir``/``casadi_oracles.json``.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import math
import os
import pathlib
import platform
import sys
import time
from typing import TYPE_CHECKING, Literal, Sequence

import numpy as np

if TYPE_CHECKING:
    import casadi as ca

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
# the equal-problem terms of the Crocoddyl comparison: KKT tolerance of the timed replay
# (REPLAY_TOLERANCE), of the agreement replay (AGREEMENT_TOLERANCE), the goal of the relative
# differences of costs and first controls (AGREEMENT_GOAL), the iteration budget
from mpc_solve import (  # noqa: E402
    AGREEMENT_GOAL,
    AGREEMENT_TOLERANCE,
    FORMULATIONS,
    REPLAY_MAX_ITERATIONS,
    REPLAY_TOLERANCE,
)

PROBE_SOLVES = 25
"""An oracle converging none of its first this many solves is reported and not run further."""
LIBRARY_FORMAT = "fbmpc-casadi-oracle-1"
"""Part of the libraries' cache key: bumped whenever the generated functions change."""

STAGE_SYMBOLS = """
=========  ===================  ==============================================================
symbol     dimension            meaning
=========  ===================  ==============================================================
N          --                   horizon (running nodes)
x_k, u_k   nx, nu               state and control of node k (the model's units)
z_k        nz = nx + nu         (x_k, u_k)
p_k        n_params             node parameters
r_k        nr                   running residual; l_k = 1/2 ||r_k||^2
F_k        nx                   discrete dynamics F(x_k, u_k, p_k)
J_k        nr x nz              d r_k / d z_k
lam_f      --                   the cost's multiplier in CasADi's Lagrangian lam_f f + lam_g^T g
lam_k      nx                   multiplier of the gap row x_{k+1} - F_k
w          n_w = N nu + N nx    (u_0, x_1, u_1, ..., x_N)
q          nx + (N+1) n_params  (x_hat, p_0, ..., p_N)
=========  ===================  ==============================================================
"""


@dataclasses.dataclass(frozen=True)
class OracleSpec:
    """One CasADi solver configuration."""

    name: str
    """Key of :data:`ORACLES`."""
    plugin: Literal["fatrop", "sqpmethod"]
    """The ``nlpsol`` plugin."""
    hessian: Literal["exact", "gauss_newton"]
    """The Hessian of the Lagrangian the library's ``nlp_hess_l`` returns."""
    qpsol: str | None
    """sqpmethod's QP solver (``conic`` plugin); None for FATROP."""
    summary: str
    """One line for the report."""


ORACLES: dict[str, OracleSpec] = {
    spec.name: spec for spec in (
        OracleSpec("fatrop", "fatrop", "exact", None, "FATROP (interior point, exact Hessian)"),
        OracleSpec("fatrop_gn", "fatrop", "gauss_newton", None, "FATROP with our Gauss-Newton Hessian"),
        OracleSpec("sqp_hpipm", "sqpmethod", "gauss_newton", "hpipm", "sqpmethod + HPIPM, Gauss-Newton"),
        OracleSpec("sqp_fatrop", "sqpmethod", "gauss_newton", "fatrop", "sqpmethod + FATROP's QP, Gauss-Newton"),
    )
}
"""The oracles, by name (module docstring)."""

DEFAULT_ORACLES = ("fatrop_gn", "sqp_hpipm", "sqp_fatrop")
"""The oracles ``make bench`` runs. ``fatrop`` (the exact Hessian) only on request: compiling its
second derivatives of the contact dynamics took 5 min (classical) and 27 min (torque-feedback)
of wall time on the shared 2-core machine, once per formulation and machine."""

FATROP_RETURN_FLAGS = (
    "Success", "MaxIterExceeded", "StopAtTinyStep", "StopAtAcceptablePoint", "LocalInfeasibility",
    "FeasiblePointFound", "DivergingIterates", "ErrorInStepComputation", "InvalidOption", "InternalError", "Unknown",
)
"""FATROP 1.x's ``IpSolverReturnFlag`` by value (``stats()["fatrop"]["return_flag"]``)."""

_PLUGIN_FUNCTIONS = {
    "fatrop": ("nlp_f", "nlp_g", "nlp_grad_f", "nlp_jac_g", "nlp_hess_l", "nlp_grad"),
    "sqpmethod": ("nlp_fg", "nlp_jac_fg", "nlp_hess_l"),
}
"""The functions each plugin asks its oracle for (CasADi 3.8; ``no_nlp_grad`` drops sqpmethod's
``nlp_grad``, not FATROP's): the library provides exactly these, with the inputs and outputs
CasADi names."""


def check_available() -> None:
    """:raises RuntimeError: if this casadi lacks the fatrop nlpsol or the hpipm/fatrop conic
    plugins (casadi 3.8.x wheels ship them)."""
    import casadi as ca

    missing = [f"nlpsol {n!r}" for n in ("fatrop", "sqpmethod") if not ca.has_nlpsol(n)]
    missing += [f"conic {n!r}" for n in ("hpipm", "fatrop") if not ca.has_conic(n)]
    if missing:
        raise RuntimeError(
            f"casadi {ca.__version__} lacks the plugins {', '.join(missing)}: install a casadi 3.8 "
            "wheel (pip install 'casadi>=3.8,<3.9'), which ships FATROP and HPIPM")


@contextlib.contextmanager
def quiet_output():
    """Silence stdout at the C level and in Python: FATROP prints a banner at its first solve,
    HPIPM's structure detection its block sizes, FATROP's QP interface a debug line per
    entry; none of it through an option."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(io.StringIO()):
            os.dup2(devnull.fileno(), 1)
            try:
                yield
            finally:
                try:
                    import ctypes

                    ctypes.CDLL(None).fflush(None)
                except OSError:  # pragma: no cover - no C library handle
                    pass
    finally:
        os.dup2(saved, 1)
        os.close(saved)


# ----------------------------------------------------------------------------------------
# The NLP
# ----------------------------------------------------------------------------------------


class MultipleShootingNLP:
    """The OCP of an :class:`~fbmpc_gym.agents.ocp.OptimalControlProblem` as one CasADi NLP
    (module docstring), with its derivatives assembled from per-stage functions.

    :param problem: the OCP (our agent's ``agent.problem``).

    Symbols: :data:`STAGE_SYMBOLS`.
    """

    def __init__(self, problem) -> None:
        from fbmpc_gym.agents.ocp import OptimalControlProblem

        if not isinstance(problem, OptimalControlProblem):
            raise TypeError(f"problem must be an OptimalControlProblem, got {type(problem).__name__}")
        self.problem = problem
        n, nx, nu, npar = problem.horizon, problem.nx, problem.nu, problem.n_params
        self.horizon, self.nx, self.nu, self.n_params = n, nx, nu, npar
        nz = nx + nu
        self.n_w = n * nu + n * nx
        """Decision variables."""
        self.n_g = n * nx
        """Constraints (the gaps; all equalities)."""
        self.n_q = nx + (n + 1) * npar
        """NLP parameters."""
        self._libraries: dict[tuple, pathlib.Path] = {}
        self._fns = problem.stage_functions()
        self._nz = nz
        self._stage_cache: dict[str, "ca.Function"] = {}

    def _stage(self, name: str) -> "ca.Function":
        """A per-stage SX function (built on first use: the exact Hessians take seconds)."""
        import casadi as ca

        if name in self._stage_cache:
            return self._stage_cache[name]
        nx, nu, npar = self.nx, self.nu, self.n_params
        fns = self._fns
        x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar)
        lam_f, lam = ca.SX.sym("lam_f"), ca.SX.sym("lam", nx)
        z = ca.vertcat(x, u)
        cse = {"cse": True}
        if name.startswith("terminal"):
            r_n = fns.terminal_residual(x, p)
            cost_n, jac_rn = 0.5 * ca.dot(r_n, r_n), ca.jacobian(r_n, x)
            grad_n = ca.mtimes(jac_rn.T, r_n)
            outputs = {
                "terminal_cost": [cost_n],
                "terminal_gradient": [grad_n],
                "terminal_cost_gradient": [cost_n, grad_n],
                "terminal_hessian_gauss_newton": [lam_f * ca.mtimes(jac_rn.T, jac_rn)],
                "terminal_hessian_exact": [ca.hessian(lam_f * cost_n, x)[0]],
            }[name]
            inputs = [x, p] + ([lam_f] if "hessian" in name else [])
        else:
            r, dyn = fns.running_residual(x, u, p), fns.dynamics(x, u, p)
            cost = 0.5 * ca.dot(r, r)
            jac_r = ca.jacobian(r, z)
            grad = ca.mtimes(jac_r.T, r)
            if name == "hessian_exact":
                outputs = [ca.hessian(lam_f * cost - ca.dot(lam, dyn), z)[0]]
            elif name == "hessian_gauss_newton":
                outputs = [lam_f * ca.mtimes(jac_r.T, jac_r)]
            else:
                jac_f = ca.jacobian(dyn, z)
                outputs = {"cost": [cost], "dynamics": [dyn], "cost_dynamics": [cost, dyn], "gradient": [grad],
                           "jacobian": [dyn, jac_f], "cost_jacobian": [cost, grad, dyn, jac_f]}[name]
            inputs = [x, u, p] + {"hessian_exact": [lam_f, lam], "hessian_gauss_newton": [lam_f]}.get(name, [])
        self._stage_cache[name] = ca.Function("stage_" + name, inputs, outputs, cse)
        return self._stage_cache[name]

    # ------------------------------------------------------------------ packing
    def pack(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        """w of a trajectory (row 0 of ``xs``, x_0, is not a variable).

        :param xs: states, (N + 1, nx). :param us: controls, (N, nu). :return: (n_w,).
        """
        n = self.horizon
        xs = _checked(xs, "xs", (n + 1, self.nx))
        us = _checked(us, "us", (n, self.nu))
        return np.concatenate([us[0]] + [np.concatenate([xs[k], us[k]]) for k in range(1, n)] + [xs[n]])

    def unpack(self, w: np.ndarray, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The trajectory of w, x_0 = ``x0``. :return: xs (N + 1, nx), us (N, nu)."""
        n, nx, nu = self.horizon, self.nx, self.nu
        w = np.asarray(w, dtype=float).ravel()
        if w.size != self.n_w:
            raise ValueError(f"w must have {self.n_w} entries, got {w.size}")
        xs, us = np.empty((n + 1, nx)), np.empty((n, nu))
        xs[0], us[0] = x0, w[:nu]
        body = w[nu:nu + (n - 1) * (nx + nu)].reshape(n - 1, nx + nu)
        xs[1:n], us[1:] = body[:, :nx], body[:, nx:]
        xs[n] = w[nu + (n - 1) * (nx + nu):]
        return xs, us

    def parameters(self, x0: np.ndarray, params: np.ndarray) -> np.ndarray:
        """q of a solve. :param x0: (nx,). :param params: (N + 1, n_params). :return: (n_q,)."""
        x0 = _checked(x0, "x0", (self.nx,))
        params = _checked(params, "params", (self.horizon + 1, self.n_params))
        return np.concatenate([x0, params.ravel()])

    # ------------------------------------------------------------------ functions
    def _symbols(self):
        """The MX arguments and their per-node views: w, q, lam_f, lam_g; X (nx, N) the nodes'
        states x_0..x_{N-1} (x_0 = x_hat), U (nu, N), X_next (nx, N), P (n_params, N), p_N, x_N."""
        import casadi as ca

        n, nx, nu, npar = self.horizon, self.nx, self.nu, self.n_params
        w, q = ca.MX.sym("x", self.n_w), ca.MX.sym("p", self.n_q)
        lam_f, lam_g = ca.MX.sym("lam_f"), ca.MX.sym("lam_g", self.n_g)
        x_hat = q[:nx]
        u0 = w[:nu]
        body = ca.reshape(w[nu:nu + (n - 1) * (nx + nu)], nx + nu, n - 1)
        x_n = w[nu + (n - 1) * (nx + nu):]
        states = ca.horzcat(x_hat, body[:nx, :])
        controls = ca.horzcat(u0, body[nx:, :])
        x_next = ca.horzcat(body[:nx, :], x_n)
        params = ca.reshape(q[nx:nx + n * npar], npar, n)
        p_n = q[nx + n * npar:]
        return w, q, lam_f, lam_g, states, controls, x_next, params, p_n, x_n

    def _jacobian(self, jac_f) -> "ca.MX":
        """d g / d w from the stages' dF/dz blocks (nx, nz * N): row block k is
        (-dF_k/dz_k at z_k's columns, I at x_{k+1}'s); for k = 0 only dF_0/du_0 (x_0 is data)."""
        import casadi as ca

        n, nx, nu, nz = self.horizon, self.nx, self.nu, self._nz
        widths = [nu] + [nz] * (n - 1) + [nx]  # column blocks of w: u_0, z_1..z_{N-1}, x_N
        eye = ca.MX.eye(nx)
        rows = []
        for k in range(n):
            blocks = [ca.MX(nx, width) for width in widths]
            block = -jac_f[:, k * nz:(k + 1) * nz]
            blocks[k] = block[:, nx:] if k == 0 else block
            blocks[k + 1] = eye if k + 1 == n else ca.horzcat(eye, ca.MX(nx, nu))
            rows.append(ca.horzcat(*blocks))
        return ca.vertcat(*rows)

    def _hessian(self, kind: str, states, controls, params, p_n, x_n, lam_f, lam_g) -> "ca.MX":
        """The Hessian of the Lagrangian w.r.t. w: block-diagonal over the stages."""
        import casadi as ca

        n, nx, nz = self.horizon, self.nx, self._nz
        if kind == "gauss_newton":
            blocks = self._stage("hessian_gauss_newton").map(n)(states, controls, params, lam_f)
            terminal = self._stage("terminal_hessian_gauss_newton")(x_n, p_n, lam_f)
        else:
            lam = ca.reshape(lam_g, nx, n)
            blocks = self._stage("hessian_exact").map(n)(states, controls, params, lam_f, lam)
            terminal = self._stage("terminal_hessian_exact")(x_n, p_n, lam_f)
        first = blocks[:, :nz][nx:, nx:]  # u_0's block: x_0 is data
        return ca.diagcat(first, *[blocks[:, k * nz:(k + 1) * nz] for k in range(1, n)], terminal)

    def functions(self, plugin: str, hessian: str) -> dict[str, "ca.Function"]:
        """The oracle ``nlp`` (w, q) -> (f, g) and the derivative functions ``plugin`` asks for
        (:data:`_PLUGIN_FUNCTIONS`), named and laid out as CasADi expects them.

        :param plugin: "fatrop" or "sqpmethod". :param hessian: "gauss_newton" or "exact".
        """
        import casadi as ca

        if plugin not in _PLUGIN_FUNCTIONS:
            raise ValueError(f"plugin must be one of {sorted(_PLUGIN_FUNCTIONS)}, got {plugin!r}")
        if hessian not in ("gauss_newton", "exact"):
            raise ValueError(f"hessian must be 'gauss_newton' or 'exact', got {hessian!r}")
        n = self.horizon
        w, q, lam_f, lam_g, states, controls, x_next, params, p_n, x_n = self._symbols()
        st = self._stage
        costs, dyn = st("cost_dynamics").map(n)(states, controls, params)
        f = ca.sum2(costs) + st("terminal_cost")(x_n, p_n)
        g = ca.vec(x_next - dyn)
        c, grad, dyn_j, jac_f = st("cost_jacobian").map(n)(states, controls, params)
        c_n, grad_n = st("terminal_cost_gradient")(x_n, p_n)
        gradient = ca.vertcat(grad[self.nx:, 0], ca.vec(grad[:, 1:]), grad_n)
        jac_g = self._jacobian(jac_f)
        hess = self._hessian(hessian, states, controls, params, p_n, x_n, lam_f, lam_g)
        xp, xpl = ["x", "p"], ["x", "p", "lam_f", "lam_g"]
        out = {"nlp": ca.Function("nlp", [w, q], [f, g], xp, ["f", "g"])}
        if plugin == "fatrop":
            f_only = ca.sum2(st("cost").map(n)(states, controls, params)) + st("terminal_cost")(x_n, p_n)
            g_only = ca.vec(x_next - st("dynamics").map(n)(states, controls, params))
            grad_f = st("gradient").map(n)(states, controls, params)
            grad_only = ca.vertcat(grad_f[self.nx:, 0], ca.vec(grad_f[:, 1:]), st("terminal_gradient")(x_n, p_n))
            d_j, jf = st("jacobian").map(n)(states, controls, params)
            jac_only = self._jacobian(jf)
            lagrangian_gradient = lam_f * gradient + ca.mtimes(jac_g.T, lam_g)
            out["nlp_f"] = ca.Function("nlp_f", [w, q], [f_only], xp, ["f"])
            out["nlp_g"] = ca.Function("nlp_g", [w, q], [g_only], xp, ["g"])
            out["nlp_grad_f"] = ca.Function("nlp_grad_f", [w, q], [grad_only], xp, ["grad_f_x"])
            out["nlp_jac_g"] = ca.Function("nlp_jac_g", [w, q], [ca.vec(x_next - d_j), jac_only], xp,
                                           ["g", "jac_g_x"])
            out["nlp_hess_l"] = ca.Function("nlp_hess_l", [w, q, lam_f, lam_g], [lagrangian_gradient, hess], xpl,
                                            ["grad_gamma_x", "hess_gamma_x_x"])
            # FATROP's interface evaluates it once after a solve (for multipliers CasADi derives;
            # calc_lam_p is off): q's gradient by CasADi's AD through the stage functions
            lagrangian = lam_f * f + ca.dot(lam_g, g)
            out["nlp_grad"] = ca.Function("nlp_grad", [w, q, lam_f, lam_g],
                                          [f, g, lagrangian_gradient, ca.gradient(lagrangian, q)], xpl,
                                          ["f", "g", "grad_gamma_x", "grad_gamma_p"])
        else:
            f_j = ca.sum2(c) + c_n
            out["nlp_fg"] = ca.Function("nlp_fg", [w, q], [f, g], xp, ["f", "g"])
            out["nlp_jac_fg"] = ca.Function("nlp_jac_fg", [w, q], [f_j, gradient, ca.vec(x_next - dyn_j), jac_g], xp,
                                            ["f", "grad_f_x", "g", "jac_g_x"])
            out["nlp_hess_l"] = ca.Function("nlp_hess_l", [w, q, lam_f, lam_g], [hess], xpl, ["hess_gamma_x_x"])
        return out

    def library(self, plugin: str, hessian: str, *, optimization_flag: str = "-O2", native_cpu: bool = True,
                compiler: str = "gcc", cache_dir: str | None = None) -> pathlib.Path:
        """The compiled C library of :meth:`functions` (built, or found in the cache).

        The cache key is what the library is generated from, so a hit needs no differentiation
        and no code generation: the OCP's stage functions (serialised), the horizon, the plugin
        and Hessian, the source of the methods that assemble them, CasADi's version, the
        compiler, its flags and (native builds) the CPU.

        :param optimization_flag, native_cpu, compiler, cache_dir: as ``SQPOptions``'.
        :return: its path (remembered per process as well).
        :raises fbmpc_gym.agents.codegen.CompilationError: if the compiler fails.
        """
        import inspect

        import casadi as ca

        from fbmpc_gym._compile import (
            build_library,
            cache_directory,
            cache_key,
            compiler_identity,
            cpu_identity,
            find_compiler,
        )

        memo = (plugin, hessian, optimization_flag, native_cpu, compiler, cache_dir)
        if memo in self._libraries:
            return self._libraries[memo]
        if plugin not in _PLUGIN_FUNCTIONS:
            raise ValueError(f"plugin must be one of {sorted(_PLUGIN_FUNCTIONS)}, got {plugin!r}")
        compiler_path = find_compiler(compiler)
        flags = (optimization_flag, "-shared", "-fPIC")
        optional = ("-march=native",) if native_cpu else ()
        generation = "".join(inspect.getsource(method) for method in (
            MultipleShootingNLP._stage, MultipleShootingNLP._symbols, MultipleShootingNLP._jacobian,
            MultipleShootingNLP._hessian, MultipleShootingNLP.functions))
        fns = self._fns
        key = cache_key(
            LIBRARY_FORMAT, ca.__version__, plugin, hessian, str(self.horizon), generation,
            compiler_identity(compiler_path) + ("|" + cpu_identity(compiler_path) if native_cpu else ""),
            " ".join(flags + optional),
            *(fn.serialize() for fn in (fns.dynamics, fns.running_residual, fns.terminal_residual)))
        path = cache_directory(cache_dir) / f"casadi_oracle_{plugin}_{key[:16]}.so"
        if not path.is_file():
            generator = ca.CodeGenerator("casadi_oracle.c", {"with_header": False})
            for fn in self.functions(plugin, hessian).values():
                generator.add(fn)
            build_library(generator.dump(), path, compiler_path, flags, optional)
        self._libraries[memo] = path
        return path


def _checked(value, name: str, shape: tuple[int, ...]) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite")
    return arr


# ----------------------------------------------------------------------------------------
# The oracles
# ----------------------------------------------------------------------------------------


@dataclasses.dataclass
class OracleSolve:
    """One solve of a :class:`CasadiOracle`: its outcome and its time split (s)."""

    status: Literal["converged", "max_iterations", "failed"]
    """"converged": the solver's own stopping test passed; "max_iterations": the budget ran
    out; "failed": anything else (``return_status`` says what)."""
    return_status: str
    """The solver's own return status."""
    iterations: int
    """Linearisations (calls of ``nlp_jac_g`` / ``nlp_jac_fg``)."""
    cost: float
    """Cost of the returned iterate."""
    xs: np.ndarray
    """States (N + 1, nx), row 0 = x0."""
    us: np.ndarray
    """Controls (N, nu)."""
    wall_s: float
    """The Python call of the solver (its arguments already ``casadi.DM``)."""
    solver_s: float
    """``t_wall_total``: the solver inside CasADi."""
    function_s: float
    """Sum of the ``t_wall_nlp_*`` timers: the compiled NLP functions and CasADi's calls of them."""
    linear_algebra_s: float
    """sqpmethod: ``t_wall_QP`` (the QP solver); FATROP: ``compute_sd_time`` (its search directions)."""


class CasadiOracle:
    """A CasADi solver of a :class:`MultipleShootingNLP`.

    :param nlp: the NLP.
    :param spec: an :class:`OracleSpec` or a key of :data:`ORACLES`.
    :param tolerance: the stopping tolerance (sqpmethod ``tol_pr`` and ``tol_du``, FATROP
        ``tol``), > 0.
    :param max_iterations: iteration budget (sqpmethod ``max_iter``, FATROP ``max_iter``), int >= 1.
    :param compile_options: ``optimization_flag``, ``native_cpu``, ``compiler``, ``cache_dir``
        of :meth:`MultipleShootingNLP.library` (use the agent's ``SQPOptions``').
    """

    def __init__(self, nlp: MultipleShootingNLP, spec: OracleSpec | str, *, tolerance: float,
                 max_iterations: int, **compile_options) -> None:
        import casadi as ca

        if isinstance(spec, str):
            if spec not in ORACLES:
                raise ValueError(f"spec must be one of {list(ORACLES)}, got {spec!r}")
            spec = ORACLES[spec]
        if not isinstance(spec, OracleSpec):
            raise TypeError(f"spec must be an OracleSpec or a name, got {type(spec).__name__}")
        if isinstance(tolerance, bool) or not isinstance(tolerance, (int, float)) or not (
                math.isfinite(tolerance) and tolerance > 0):
            raise ValueError(f"tolerance must be a finite float > 0, got {tolerance!r}")
        if isinstance(max_iterations, bool) or not isinstance(max_iterations, (int, np.integer)) or max_iterations < 1:
            raise ValueError(f"max_iterations must be an int >= 1, got {max_iterations!r}")
        check_available()
        self.nlp, self.spec = nlp, spec
        self.tolerance, self.max_iterations = float(tolerance), int(max_iterations)
        self.library = nlp.library(spec.plugin, spec.hessian, **compile_options)
        common = {"print_time": False, "record_time": True, "calc_lam_p": False,
                  "equality": [True] * nlp.n_g, "error_on_fail": False}
        if spec.plugin == "fatrop":
            options = common | {"structure_detection": "auto", "fatrop": {
                "print_level": 0, "tol": self.tolerance, "max_iter": self.max_iterations}}
        else:
            qp_options = {"error_on_fail": False}
            if spec.qpsol == "hpipm":
                # HPIPM's relative stopping test fails on QPs of this scaling (Hessian eigenvalues
                # 4e-8 to 4e4): "robust" and "speed" run into their caps of 100 and 15
                # interior-point iterations on some; "speed_abs" stops after the 2 of an equality
                # QP, but computes the dynamics' multipliers (which sqpmethod's stopping test
                # needs) only when asked
                qp_options |= {"hpipm": {"mode": "speed_abs", "comp_dual_sol_eq": 1, "comp_res_exit": 1}}
            if spec.qpsol == "fatrop":
                qp_options |= {"structure_detection": "auto", "fatrop": {"print_level": 0}}
            options = common | {
                "no_nlp_grad": True, "qpsol": spec.qpsol, "qpsol_options": qp_options, "hessian_approximation": "exact",
                "max_iter": self.max_iterations, "tol_pr": self.tolerance, "tol_du": self.tolerance,
                "print_header": False, "print_iteration": False, "print_status": False}
        with quiet_output():
            self.solver = ca.nlpsol(spec.name, spec.plugin, ca.external("nlp", str(self.library)), options)
        foreign = [name for name in self.solver.get_function()
                   if not self.solver.get_function(name).is_a("External")]
        if foreign:
            raise RuntimeError(
                f"casadi {ca.__version__}'s {spec.plugin} generated {foreign} itself instead of taking them "
                f"from the compiled library (which has {list(_PLUGIN_FUNCTIONS[spec.plugin])}): the comparison "
                "would time CasADi's virtual machine; update _PLUGIN_FUNCTIONS for this casadi version")
        self._jacobian_name = "nlp_jac_g" if spec.plugin == "fatrop" else "nlp_jac_fg"
        self._bounds = {"lbg": ca.DM.zeros(nlp.n_g), "ubg": ca.DM.zeros(nlp.n_g)}

    def solve(self, x0: np.ndarray, params: np.ndarray, xs_init: np.ndarray, us_init: np.ndarray) -> OracleSolve:
        """Solve from the initial guess (``xs_init`` row 0 is ignored: x_0 = ``x0``).

        :param x0: (nx,). :param params: (N + 1, n_params). :param xs_init: (N + 1, nx).
        :param us_init: (N, nu). :return: :class:`OracleSolve`.
        """
        import casadi as ca

        nlp = self.nlp
        # converted before the timer: numpy arguments would add ~100 µs of conversion to the call
        w0, q = ca.DM(nlp.pack(xs_init, us_init)), ca.DM(nlp.parameters(x0, params))
        t0 = time.perf_counter()
        out = self.solver(x0=w0, p=q, **self._bounds)
        wall = time.perf_counter() - t0
        stats = self.solver.stats()
        xs, us = nlp.unpack(np.asarray(out["x"]), x0)
        functions = sum(v for k, v in stats.items() if k.startswith("t_wall_nlp_"))
        if self.spec.plugin == "fatrop":
            algebra = float(stats.get("fatrop", {}).get("compute_sd_time", math.nan))
        else:
            algebra = float(stats.get("t_wall_QP", math.nan))
        iterations = int(stats.get("n_call_" + self._jacobian_name, 0))
        if self.spec.plugin == "fatrop":  # its IpSolverReturnFlag ("return_status" is 0 or 1)
            flag = int(stats.get("fatrop", {}).get("return_flag", -1))
            return_status = FATROP_RETURN_FLAGS[flag] if 0 <= flag < len(FATROP_RETURN_FLAGS) else f"flag {flag}"
        else:
            return_status = str(stats.get("return_status", ""))
        if stats.get("success", False) and return_status in ("Success", "Solve_Succeeded"):
            status = "converged"
        elif return_status in ("MaxIterExceeded", "Maximum_Iterations_Exceeded"):
            status = "max_iterations"
        else:
            status = "failed"
        return OracleSolve(status=status, return_status=return_status, iterations=iterations,
                           cost=float(out["f"]), xs=xs, us=us, wall_s=wall,
                           solver_s=float(stats.get("t_wall_total", math.nan)), function_s=float(functions),
                           linear_algebra_s=algebra)


# ----------------------------------------------------------------------------------------
# Replay and comparison
# ----------------------------------------------------------------------------------------


def first_iterate(agent, solve) -> tuple[np.ndarray, np.ndarray]:
    """The first iterate our solver starts a recorded solve from: the recorded guess with row 0
    set to x0, then ``SQPOptions.state_guess`` applied. :return: xs (N + 1, nx), us (N, nu)."""
    xs, us = np.array(solve.xs_init, dtype=float), np.array(solve.us_init, dtype=float)
    xs[0] = solve.x0
    kind = agent.solver.options.state_guess
    if kind != "given":
        from fbmpc_gym.agents.sqp_iteration import build_state_guess

        guess = build_state_guess(agent.problem, kind)
        xs = np.asarray(guess(xs.T, us.T, np.asarray(solve.params, dtype=float).T)).T
    return xs, us


_FIELDS = ("wall_s", "solver_s", "function_s", "linear_algebra_s", "iterations", "converged", "cost", "u0")


def replay(agent, solves: Sequence, oracle_names: Sequence[str], *, tolerance: float, max_iterations: int,
           probe: int = PROBE_SOLVES, warmup: int = 20, keep_solutions: bool = False,
           compile_options: dict | None = None, nlp: MultipleShootingNLP | None = None) -> dict:
    """Every recorded solve from its recorded first iterate, by our solver and by each oracle,
    interleaved solve by solve (a load change on the shared machine hits all alike).

    :param agent: the MPC agent whose problem and solver options are replayed.
    :param solves: its recorded solves (``recording.RecordedSolve``).
    :param oracle_names: keys of :data:`ORACLES`.
    :param tolerance: every solver's stopping tolerance. :param max_iterations: every budget.
    :param probe: an oracle that converged none of its first ``probe`` solves stops there.
    :param warmup: solves run by each solver before the timed ones (cold caches), not recorded.
    :param keep_solutions: also keep every solution's ``xs``, ``us``.
    :param compile_options: the oracles' library flags (:meth:`MultipleShootingNLP.library`);
        None: our solver's (``optimization_flag``, ``native_cpu``, ``compiler``, ``cache_dir``).
    :param nlp: the problem's :class:`MultipleShootingNLP` (None: built here).
    :return: ``{"ours": arrays, name: arrays, ...}``; arrays of ``_FIELDS`` (s, counts, bools)
        plus ``status`` and ``return_status`` (strings), one entry per solve run, and for an
        oracle ``stopped_after`` (solves run; None: all).
    """
    from fbmpc_gym.agents.solver import GaussNewtonSQP

    for name in oracle_names:
        if name not in ORACLES:
            raise ValueError(f"oracle_names: {name!r} is not one of {list(ORACLES)}")
    if isinstance(probe, bool) or not isinstance(probe, int) or probe < 1:
        raise ValueError(f"probe must be an int >= 1, got {probe!r}")
    if isinstance(warmup, bool) or not isinstance(warmup, int) or warmup < 0:
        raise ValueError(f"warmup must be an int >= 0, got {warmup!r}")
    if len(solves) == 0:
        raise ValueError("solves is empty: record an episode first (recording.run_recorded_episode)")
    options = dataclasses.replace(agent.solver.options, kkt_tolerance=tolerance, max_iterations=max_iterations)
    ours = GaussNewtonSQP(agent.problem, options)
    nlp = MultipleShootingNLP(agent.problem) if nlp is None else nlp
    build = {k: getattr(options, k) for k in ("optimization_flag", "native_cpu", "compiler", "cache_dir")}
    build |= compile_options or {}
    oracles = {name: CasadiOracle(nlp, name, tolerance=tolerance, max_iterations=max_iterations, **build)
               for name in oracle_names}
    starts = [first_iterate(agent, r) for r in solves]
    rows: dict[str, list] = {name: [] for name in ("ours", *oracles)}
    active = dict(oracles)
    stopped: dict[str, int | None] = {name: None for name in oracles}
    with quiet_output():
        for r, (xs0, us0) in list(zip(solves, starts))[:warmup]:
            ours.solve(r.x0, r.params, r.xs_init, r.us_init)
            for oracle in oracles.values():
                oracle.solve(r.x0, r.params, xs0, us0)
        for i, (r, (xs0, us0)) in enumerate(zip(solves, starts)):
            stats = ours.solve(r.x0, r.params, r.xs_init, r.us_init)
            rows["ours"].append(dict(
                wall_s=stats.solve_time_s, solver_s=stats.solve_time_s, function_s=math.nan,
                linear_algebra_s=math.nan, iterations=stats.iterations, converged=stats.status == "converged",
                cost=stats.cost, u0=ours.us[0], status=stats.status, return_status=stats.message or stats.status,
                kkt=stats.kkt, **({"xs": ours.xs, "us": ours.us} if keep_solutions else {})))
            for name, oracle in list(active.items()):
                out = oracle.solve(r.x0, r.params, xs0, us0)
                rows[name].append(dict(
                    wall_s=out.wall_s, solver_s=out.solver_s, function_s=out.function_s,
                    linear_algebra_s=out.linear_algebra_s, iterations=out.iterations,
                    converged=out.status == "converged", cost=out.cost, u0=out.us[0], status=out.status,
                    return_status=out.return_status, **({"xs": out.xs, "us": out.us} if keep_solutions else {})))
                if i + 1 == probe and not any(row["converged"] for row in rows[name]):
                    del active[name]
                    stopped[name] = probe
    result = {}
    for name, entries in rows.items():
        arrays = {key: np.array([e[key] for e in entries]) for key in entries[0]} if entries else {}
        if name != "ours":
            arrays["stopped_after"] = stopped[name]
        result[name] = arrays
    return result


def _relative(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """|a - b| / |b| row by row (max-norm for 2-D), 0/0 = 0."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if a.ndim == 2:
        return np.max(np.abs(a - b), axis=1) / np.maximum(np.max(np.abs(b), axis=1), 1e-300)
    return np.abs(a - b) / np.maximum(np.abs(b), 1e-300)


def _statuses(arrays: dict) -> dict[str, int]:
    names, counts = np.unique(arrays["return_status"], return_counts=True) if len(arrays.get("return_status", [])) else ([], [])
    return {str(n): int(c) for n, c in zip(names, counts)}


def compare(timed: dict, agreement: dict, our_kkt_at: dict[str, np.ndarray] | None = None) -> dict:
    """Per oracle: the agreement with ours (at the agreement replay's tolerance) and the time
    ratio ours / oracle (on the timed replay's solves that both converged).

    :param timed: :func:`replay` at the timed tolerance. :param agreement: :func:`replay` at the
        agreement tolerance (on the same or a subsampled sequence).
    :param our_kkt_at: per oracle, our KKT residual at its agreement solutions (optional).
    :return: ``{name: {"agreement": {...}, "timing": {...}}}``.
    """
    out = {}
    ours_t, ours_a = timed["ours"], agreement["ours"]
    for name in timed:
        if name == "ours":
            continue
        th_t, th_a = timed[name], agreement[name]
        entry: dict = {"summary": ORACLES[name].summary}
        n_a = len(th_a.get("converged", []))
        agree = {"n_solves": int(len(ours_a["converged"])), "run": n_a,
                 "stopped_after": th_a.get("stopped_after"), "oracle_converged": int(np.sum(th_a["converged"])) if n_a else 0,
                 "statuses": _statuses(th_a) if n_a else {}}
        if n_a:
            both = ours_a["converged"][:n_a] & th_a["converged"]
            cost_rel = _relative(th_a["cost"], ours_a["cost"][:n_a])
            u0_rel = _relative(th_a["u0"], ours_a["u0"][:n_a])
            agree["both_converged"] = int(np.sum(both))
            if both.any():
                agree |= {
                    "cost_relative_median": float(np.median(cost_rel[both])),
                    "cost_relative_max": float(np.max(cost_rel[both])),
                    "u0_relative_median": float(np.median(u0_rel[both])),
                    "u0_relative_max": float(np.max(u0_rel[both])),
                    "within_goal": int(np.sum((cost_rel[both] <= AGREEMENT_GOAL) & (u0_rel[both] <= AGREEMENT_GOAL))),
                    "goal": AGREEMENT_GOAL,
                }
            if our_kkt_at is not None and name in our_kkt_at and both.any():
                kkt = np.asarray(our_kkt_at[name])[both]
                agree |= {"our_kkt_at_oracle_median": float(np.median(kkt)), "our_kkt_at_oracle_max": float(np.max(kkt))}
        entry["agreement"] = agree
        n_t = len(th_t.get("converged", []))
        timing = {"n_solves": int(len(ours_t["converged"])), "run": n_t, "stopped_after": th_t.get("stopped_after"),
                  "ours_converged": int(np.sum(ours_t["converged"])),
                  "oracle_converged": int(np.sum(th_t["converged"])) if n_t else 0,
                  "statuses": _statuses(th_t) if n_t else {}}
        both = ours_t["converged"][:n_t] & th_t["converged"] if n_t else np.zeros(0, bool)
        timing["both_converged"] = int(np.sum(both))
        if both.any():
            t_ours, t_wall, t_solver = ours_t["wall_s"][:n_t][both], th_t["wall_s"][both], th_t["solver_s"][both]
            it_ours, it_theirs = ours_t["iterations"][:n_t][both], th_t["iterations"][both]
            ratio, solver_ratio = t_ours / t_wall, t_ours / t_solver
            per_it = (t_ours / it_ours) / (t_wall / np.maximum(it_theirs, 1))
            timing |= {
                "ratio_median": float(np.median(ratio)), "ratio_p95": float(np.percentile(ratio, 95)),
                "solver_ratio_median": float(np.median(solver_ratio)),
                "solver_ratio_p95": float(np.percentile(solver_ratio, 95)),
                "ours_median_s": float(np.median(t_ours)), "oracle_median_s": float(np.median(t_wall)),
                "oracle_solver_median_s": float(np.median(t_solver)),
                "oracle_function_median_s": float(np.median(th_t["function_s"][both])),
                "oracle_linear_algebra_median_s": float(np.median(th_t["linear_algebra_s"][both])),
                "oracle_call_overhead_median_s": float(np.median(t_wall - t_solver)),
                "ours_iterations_median": float(np.median(it_ours)), "oracle_iterations_median": float(np.median(it_theirs)),
                "ours_iterations_mean": float(np.mean(it_ours)), "oracle_iterations_mean": float(np.mean(it_theirs)),
                "per_iteration_ratio_median": float(np.median(per_it)),
                "ours_per_iteration_median_s": float(np.median(t_ours / it_ours)),
                "oracle_per_iteration_median_s": float(np.median(t_wall / np.maximum(it_theirs, 1))),
                "oracle_function_per_iteration_median_s": float(np.median(th_t["function_s"][both] / np.maximum(it_theirs, 1))),
                "oracle_linear_algebra_per_iteration_median_s": float(
                    np.median(th_t["linear_algebra_s"][both] / np.maximum(it_theirs, 1))),
            }
        entry["timing"] = timing
        out[name] = entry
    return out


def our_kkt_at_solutions(agent, solves: Sequence, agreement: dict) -> dict[str, np.ndarray]:
    """Our KKT residual (``GaussNewtonSQP.evaluate_iteration``) at each oracle's agreement
    solutions: the oracle's optimum is ours if this is small."""
    mu = agent.solver.options.regularization_min
    out = {}
    for name, arrays in agreement.items():
        if name == "ours" or "xs" not in arrays:
            continue
        out[name] = np.array([agent.solver.evaluate_iteration(xs, us, r.params, mu)["kkt"]
                              for xs, us, r in zip(arrays["xs"], arrays["us"], solves)])
    return out


def run_comparison(agent, solves: Sequence, oracle_names: Sequence[str] = DEFAULT_ORACLES, *,
                   agreement_stride: int = 10, probe: int = PROBE_SOLVES, warmup: int = 20,
                   compile_options: dict | None = None) -> dict:
    """The timed replay of every solve, the agreement replay of every ``agreement_stride``-th,
    and their comparison (:func:`compare`) for one formulation's recorded episode.

    :return: ``{"n_solves", "agreement_stride", "oracles": compare(...), "build_s"}``.
    """
    if isinstance(agreement_stride, bool) or not isinstance(agreement_stride, int) or agreement_stride < 1:
        raise ValueError(f"agreement_stride must be an int >= 1, got {agreement_stride!r}")
    t0 = time.perf_counter()
    nlp = MultipleShootingNLP(agent.problem)
    timed = replay(agent, solves, oracle_names, tolerance=REPLAY_TOLERANCE, max_iterations=REPLAY_MAX_ITERATIONS,
                   probe=probe, warmup=warmup, compile_options=compile_options, nlp=nlp)
    sample = list(solves)[::agreement_stride]
    agreement = replay(agent, sample, oracle_names, tolerance=AGREEMENT_TOLERANCE,
                       max_iterations=REPLAY_MAX_ITERATIONS, probe=max(1, min(probe, len(sample))),
                       warmup=0, keep_solutions=True, compile_options=compile_options, nlp=nlp)
    kkt = our_kkt_at_solutions(agent, sample, agreement)
    return {"n_solves": len(solves), "agreement_stride": agreement_stride,
            "oracles": compare(timed, agreement, kkt), "wall_s": time.perf_counter() - t0}


# ----------------------------------------------------------------------------------------
# Report
# ----------------------------------------------------------------------------------------


def _fmt(value, spec: str, missing: str = "-") -> str:
    return missing if value is None or (isinstance(value, float) and math.isnan(value)) else format(value, spec)


def table_rows(results: dict[str, dict]) -> list[str]:
    """The comparison table (Markdown) of ``{formulation: run_comparison(...)}``."""
    rows = [
        "| formulation | oracle | converged (both / solves) | agreement: max rel. cost, u0 (within goal) "
        "| median ratio | p95 ratio | solver-only median ratio | iterations ours / oracle (median) "
        "| per-iteration ratio | µs per iteration: ours / oracle (its functions, linear algebra) "
        "| oracle call overhead (µs) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for formulation, result in results.items():
        for name, entry in result["oracles"].items():
            a, t = entry["agreement"], entry["timing"]
            if t["both_converged"] == 0:
                stop = f", stopped after {t['stopped_after']}" if t.get("stopped_after") else ""
                statuses = ", ".join(f"{k} {v}" for k, v in t["statuses"].items())
                rows.append(f"| {formulation} | {name} | 0 / {t['n_solves']} ({statuses}{stop}) "
                            "| - | - | - | - | - | - | - | - |")
                continue
            agree = (f"{_fmt(a.get('cost_relative_max'), '.0e')}, {_fmt(a.get('u0_relative_max'), '.0e')} "
                     f"({a.get('within_goal', 0)} / {a.get('both_converged', 0)})")
            rows.append(
                f"| {formulation} | {name} | {t['both_converged']} / {t['n_solves']} | {agree} "
                f"| {t['ratio_median']:.2f} | {t['ratio_p95']:.2f} | {t['solver_ratio_median']:.2f} "
                f"| {t['ours_iterations_median']:.0f} / {t['oracle_iterations_median']:.0f} "
                f"| {t['per_iteration_ratio_median']:.2f} "
                f"| {1e6 * t['ours_per_iteration_median_s']:.0f} / {1e6 * t['oracle_per_iteration_median_s']:.0f} "
                f"({1e6 * t['oracle_function_per_iteration_median_s']:.0f}, "
                f"{1e6 * t['oracle_linear_algebra_per_iteration_median_s']:.0f}) "
                f"| {1e6 * t['oracle_call_overhead_median_s']:.0f} |")
    return rows


def print_report(results: dict[str, dict]) -> None:
    """The table, then per oracle the converged counts, statuses and medians."""
    print("\nours against the CasADi oracles (ratio = ours / oracle per solve: < 1, ours faster)")
    print("\n".join(table_rows(results)))
    for formulation, result in results.items():
        for name, entry in result["oracles"].items():
            a, t = entry["agreement"], entry["timing"]
            line = (f"  {formulation:<9} {name:<10} timed: {t['oracle_converged']}/{t['run']} converged "
                    f"(ours {t['ours_converged']}/{t['n_solves']}), statuses {t['statuses']}")
            if "ours_median_s" in t:
                line += (f"; median ours {1e3 * t['ours_median_s']:.3f} ms, oracle {1e3 * t['oracle_median_s']:.3f} ms "
                         f"(solver {1e3 * t['oracle_solver_median_s']:.3f}, functions "
                         f"{1e3 * t['oracle_function_median_s']:.3f}, linear algebra "
                         f"{1e3 * t['oracle_linear_algebra_median_s']:.3f})")
            print(line)
            print(f"  {'':<9} {'':<10} agreement (every {result['agreement_stride']}-th solve, tolerance "
                  f"{AGREEMENT_TOLERANCE:g}): {a['oracle_converged']}/{a['run']} converged, statuses {a['statuses']}"
                  + (f"; our KKT at its solutions max {a['our_kkt_at_oracle_max']:.1e}" if "our_kkt_at_oracle_max" in a else ""))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=10.0, help="episode length, s")
    parser.add_argument("--formulations", nargs="+", default=list(FORMULATIONS), choices=FORMULATIONS)
    parser.add_argument("--oracles", nargs="+", default=list(DEFAULT_ORACLES), choices=list(ORACLES),
                        help=f"which oracles (default {' '.join(DEFAULT_ORACLES)}; 'fatrop' compiles for minutes)")
    parser.add_argument("--seed", type=int, default=0, help="env reset seed")
    parser.add_argument("--tilt", type=float, default=0.0, help="table tilt, deg")
    parser.add_argument("--robot", default="iiwa14", help="a key of fbmpc_gym.robots.ROBOTS")
    parser.add_argument("--agreement-stride", type=int, default=10,
                        help="the agreement replay takes every this many-th recorded solve")
    parser.add_argument("--probe", type=int, default=PROBE_SOLVES,
                        help="an oracle converging none of its first this many solves is stopped")
    parser.add_argument("--out-dir", type=pathlib.Path, default=REPO / "results" / "bench")
    args = parser.parse_args(argv)
    if not args.duration > 0:
        parser.error(f"--duration must be > 0 s, got {args.duration}")
    if args.agreement_stride < 1:
        parser.error(f"--agreement-stride must be >= 1, got {args.agreement_stride}")
    if args.probe < 1:
        parser.error(f"--probe must be >= 1, got {args.probe}")
    from fbmpc_gym.robots import robot_choices

    if args.robot not in robot_choices():
        parser.error(f"--robot must be one of {robot_choices()}, got {args.robot!r}")
    check_available()
    import mpc_solve

    args.out_dir.mkdir(parents=True, exist_ok=True)
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.2f} (shared machine: the ratios are of solves interleaved in one run)")
    results = {}
    for formulation in args.formulations:
        print(f"running {formulation} ({args.duration:g} s episode) ...", flush=True)
        run = mpc_solve.run_episode(formulation, args.duration, args.seed, args.tilt, args.robot)
        print(f"  replaying its {len(run['solves'])} solves with ours and {', '.join(args.oracles)} ...", flush=True)
        results[formulation] = run_comparison(run["agent"], run["solves"], args.oracles,
                                              agreement_stride=args.agreement_stride, probe=args.probe)
        print(f"  done in {results[formulation]['wall_s']:.0f} s", flush=True)
    print_report(results)
    out = args.out_dir / "casadi_oracles.json"
    out.write_text(json.dumps({"duration_s": args.duration, "seed": args.seed, "tilt_deg": args.tilt,
                               "robot": args.robot, "load_average": os.getloadavg()[0], "results": results},
                              default=json_default))
    print(f"\nwrote {os.path.relpath(out, REPO)}")
    return 0


def json_default(value):
    """``json.dumps``' default for the numpy scalars in the results."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


if __name__ == "__main__":
    sys.exit(main())
