"""The optimal control problem shared by every MPC: one OCP over a small stage-model interface.

The paper's generic MPC (Section III-A, Eq. 2) transcribed as a nonlinear least-squares program
over multiple shooting::

    min_{x_0..x_N, u_0..u_{N-1}}  sum_{k<N} 1/2 ||r_k(x_k, u_k, p_k)||^2 + 1/2 ||r_N(x_N, p_N)||^2
    s.t.  x_0 = x_hat,   x_{k+1} = f(x_k, u_k, p_k),   k = 0..N-1

There are no inequality constraints. The three MPC formulations (classical, torque-feedback,
force-feedback) differ only in the :class:`StageModel` they plug in; the solver
(:class:`fbmpc_gym.agents.solver.GaussNewtonSQP`) is the same for all of them.

Symbols (the solver module's table has the derivative symbols):

=========  ====================  ==========================================================
symbol     dimension             meaning
=========  ====================  ==========================================================
x          nx                    state (Euclidean: the tangent dimension ndx equals nx)
u          nu                    control
p          n_params              per-node parameters (references, weights, phase flags)
f          nx                    discrete dynamics x_{k+1} = f(x_k, u_k, p_k)
r_k        nr (any)              running residual; the stage cost is 1/2 ``||r_k||^2``
r_N        nr_N (any, may be 0)  terminal residual; the terminal cost is 1/2 ``||r_N||^2``
N          --                    horizon: number of running nodes (nodes 0..N)
P          (N + 1, n_params)     parameters of all nodes; row N feeds the terminal residual
=========  ====================  ==========================================================

Weights and the time step Δt are inside the residuals (a running cost c·Δt·||w ⊙ e||^2 / 2 is
the residual sqrt(c·Δt)·w ⊙ e).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import casadi as ca
import numpy as np

__all__ = ["OptimalControlProblem", "StageFunctions", "StageModel"]


@runtime_checkable
class StageModel(Protocol):
    """A discrete-time stage: dynamics and residuals as symbolic CasADi SX expressions.

    Implementations must be pure functions of their symbolic arguments (they are traced once,
    when a solver is built) and must only use operations CasADi can differentiate.
    """

    nx: int
    """State dimension (Euclidean state: no manifold, ndx == nx)."""
    nu: int
    """Control dimension."""
    n_params: int
    """Per-node parameter dimension (time-varying references, weights, flags), set at every solve."""

    def discrete_dynamics(self, x: ca.SX, u: ca.SX, p: ca.SX) -> ca.SX:
        """Next state.

        :param x: state, shape (nx, 1).
        :param u: control, shape (nu, 1).
        :param p: node parameters, shape (n_params, 1).
        :return: x_{k+1}, shape (nx, 1) (or (nx,)).
        """
        ...

    def running_residual(self, x: ca.SX, u: ca.SX, p: ca.SX) -> ca.SX:
        """Running residual r_k; the stage cost is 0.5 * ||r_k||^2 (weights and Δt inside r).

        :return: column of any length nr >= 1.
        """
        ...

    def terminal_residual(self, x: ca.SX, p: ca.SX) -> ca.SX:
        """Terminal residual r_N; the terminal cost is 0.5 * ||r_N||^2.

        :return: column of any length nr_N >= 0.
        """
        ...


@dataclass(frozen=True)
class StageFunctions:
    """The model traced into CasADi functions (SX), with the shapes checked.

    ``dynamics(x, u, p) -> x_next`` (nx,), ``running_residual(x, u, p) -> r`` (nr,),
    ``terminal_residual(x, p) -> r_N`` (nr_N,).
    """

    dynamics: ca.Function
    running_residual: ca.Function
    terminal_residual: ca.Function
    nr: int
    """Running residual length."""
    nr_terminal: int
    """Terminal residual length."""


def _as_column(expr: object, method: str, expected_rows: int | None) -> ca.SX:
    try:
        if isinstance(expr, ca.MX):
            raise TypeError
        e = ca.SX(expr)
    except (TypeError, NotImplementedError, RuntimeError):
        raise TypeError(
            f"StageModel.{method} must return a casadi.SX expression, got {type(expr).__name__}"
            " (hint: build it from the SX arguments, not from MX symbols)"
        ) from None
    if e.size2() != 1 and e.size1() == 1:
        e = e.T
    if e.size2() != 1 and e.numel() > 0:
        raise ValueError(f"StageModel.{method} must return a column vector, got shape {e.shape}")
    if expected_rows is not None and e.size1() != expected_rows:
        raise ValueError(
            f"StageModel.{method} must return shape ({expected_rows}, 1), got {e.shape}"
        )
    return ca.densify(ca.reshape(e, e.numel(), 1))


def _check_dim(model: object, name: str, minimum: int) -> int:
    value = getattr(model, name, None)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"model.{name} must be an int >= {minimum}, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class OptimalControlProblem:
    """One OCP: a stage model repeated over a horizon of N running nodes plus a terminal node.

    :param model: the :class:`StageModel` (dynamics and residuals).
    :param horizon: N, the number of running nodes (the trajectory has N + 1 states).
    """

    model: StageModel
    """The stage model (dynamics, running and terminal residuals)."""
    horizon: int = 5
    """N, number of running nodes (N + 1 states, N controls). Legal: int >= 1."""

    def __post_init__(self) -> None:
        for method in ("discrete_dynamics", "running_residual", "terminal_residual"):
            if not callable(getattr(self.model, method, None)):
                raise TypeError(
                    f"OptimalControlProblem.model must implement StageModel.{method}; "
                    f"{type(self.model).__name__} does not"
                )
        _check_dim(self.model, "nx", 1)
        _check_dim(self.model, "nu", 1)
        _check_dim(self.model, "n_params", 0)
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, (int, np.integer)) or self.horizon < 1:
            raise ValueError(f"OptimalControlProblem.horizon must be an int >= 1, got {self.horizon!r}")

    @property
    def nx(self) -> int:
        """State dimension."""
        return int(self.model.nx)

    @property
    def nu(self) -> int:
        """Control dimension."""
        return int(self.model.nu)

    @property
    def n_params(self) -> int:
        """Per-node parameter dimension."""
        return int(self.model.n_params)

    def stage_functions(self) -> StageFunctions:
        """Trace the model into CasADi SX functions, checking the output shapes.

        :raises ValueError: if a model method returns a wrongly shaped expression.
        """
        nx, nu, npar = self.nx, self.nu, self.n_params
        x = ca.SX.sym("x", nx)
        u = ca.SX.sym("u", nu)
        p = ca.SX.sym("p", npar)
        f = _as_column(self.model.discrete_dynamics(x, u, p), "discrete_dynamics", nx)
        r = _as_column(self.model.running_residual(x, u, p), "running_residual", None)
        if r.size1() < 1:
            raise ValueError("StageModel.running_residual must return at least one element")
        r_n = _as_column(self.model.terminal_residual(x, p), "terminal_residual", None)
        return StageFunctions(
            dynamics=ca.Function("dynamics", [x, u, p], [f], ["x", "u", "p"], ["x_next"]),
            running_residual=ca.Function("running_residual", [x, u, p], [r], ["x", "u", "p"], ["r"]),
            terminal_residual=ca.Function("terminal_residual", [x, p], [r_n], ["x", "p"], ["r_N"]),
            nr=int(r.size1()),
            nr_terminal=int(r_n.size1()),
        )

    def evaluate(
        self, xs: np.ndarray, us: np.ndarray, params: np.ndarray
    ) -> tuple[float, np.ndarray]:
        """Cost and gaps of a trajectory (slow numeric path, for tests and diagnostics).

        :param xs: states, shape (N + 1, nx).
        :param us: controls, shape (N, nu).
        :param params: node parameters, shape (N + 1, n_params).
        :return: (cost, gaps) with gaps[k] = f(x_k, u_k, p_k) - x_{k+1}, shape (N, nx).
        """
        fns = self.stage_functions()
        n = self.horizon
        xs = np.asarray(xs, dtype=float).reshape(n + 1, self.nx)
        us = np.asarray(us, dtype=float).reshape(n, self.nu)
        params = np.asarray(params, dtype=float).reshape(n + 1, self.n_params)
        cost = 0.0
        gaps = np.empty((n, self.nx))
        for k in range(n):
            r = np.asarray(fns.running_residual(xs[k], us[k], params[k])).ravel()
            cost += 0.5 * float(r @ r)
            gaps[k] = np.asarray(fns.dynamics(xs[k], us[k], params[k])).ravel() - xs[k + 1]
        r_n = np.asarray(fns.terminal_residual(xs[n], params[n])).ravel()
        cost += 0.5 * float(r_n @ r_n)
        return cost, gaps
