r"""One Gauss-Newton SQP iteration as a CasADi graph, built phase by phase.

The phases are those of Crocoddyl's ``SolverDDP`` (``calcDiff``, ``backwardPass``,
``forwardPass`` / ``tryStep``, ``stoppingCriteria``), for a multiple-shooting Gauss-Newton
step instead of a DDP rollout. The notation is the symbol table of :mod:`.solver`; states,
controls and residuals are in the model's units, times in s.

1. **Linearise** (:func:`linearise_node`, Crocoddyl's ``calcDiff``), at every running node k::

       f_k = f(x_k, u_k, p_k),  fbar_k = f_k - x_{k+1}           (gap)
       Fx = df/dx, Fu = df/du,  Rx = dr/dx, Ru = dr/du
       l_k = 1/2 ||r_k||^2,  lx = Rx^T r,  lu = Ru^T r            (Gauss-Newton gradient)
       Lxx = Rx^T Rx, Lxu = Rx^T Ru, Luu = Ru^T Ru                (Gauss-Newton Hessian)

2. **Backward pass** (:func:`riccati_step`, :func:`backward_pass`, Crocoddyl's
   ``backwardPass``), from the terminal node ``Vxx_N = Rx_N^T Rx_N + mu I``, ``Vx_N = lx_N``::

       V+   = Vx_{k+1} + Vxx_{k+1} fbar_k
       Qx   = lx + Fx^T V+,           Qu  = lu + Fu^T V+
       [Qxx Qxu; Qux Quu] = [Rx Ru]^T [Rx Ru] + [Fx Fu]^T Vxx_{k+1} [Fx Fu] + mu I
       Quu  = L L^T (Cholesky; NaN when Quu is not positive definite)
       k    = -Quu^-1 Qu,  K = -Quu^-1 Qux
       Vxx_k = Qxx - Qxu Quu^-1 Qux,  Vx_k = Qx - Qxu Quu^-1 Qu

   Linearisation and Riccati step of a node are one SX function, so the Riccati products
   keep the structural zeros of the Jacobians.

3. **Forward pass** (:func:`forward_pass`): the linear rollout of the step from dx_0 = 0, and
   the multipliers of the QP::

       du_k = k_k + K_k dx_k,  dx_{k+1} = Fx dx_k + Fu du_k + fbar_k,  lambda_{k+1} = Vx_{k+1} + Vxx_{k+1} dx_{k+1}

   with lambda_0 = Vx_0. It also gives the Lagrangian's gradient (below) and the cost's
   directional derivative ``dcost = sum_k lx_k^T dx_k + lu_k^T du_k + lx_N^T dx_N``.

4. **Stopping test** (:func:`stopping_test`, Crocoddyl's ``stoppingCriteria``)::

       kkt = max(||grad_x L||_inf (x_1..x_N), ||grad_u L||_inf, ||fbar||_inf)
       grad_{x_k} L = lx_k + Fx^T lambda_{k+1} - lambda_k,  grad_{x_N} L = lx_N - lambda_N,
       grad_{u_k} L = lu_k + Fu^T lambda_{k+1}

5. **Trial step and line search** (:func:`try_steps`, Crocoddyl's ``tryStep``): the cost and
   gaps at (x, u) + alpha (dx, du) for the step lengths alpha of
   ``SQPOptions.line_search_step_lengths`` and the first one passing the acceptance test
   (:func:`acceptance_test`: the l1-merit Armijo test, or the filter test; see :mod:`.solver`).
   The first step length is always tried; the others are a conditional branch evaluated only
   when it is rejected. The accepted iterate (the old one if none) is an output.

The loop around the iteration (regularisation updates, the filter's bookkeeping, the stop) is
the compiled driver of :mod:`.solver`; it reads the scalar results through the ``info``
output, whose layout is :data:`INFO_FIELDS`.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, Sequence

import casadi as ca

from fbmpc_gym.agents.ocp import OptimalControlProblem


class IterationOptions(Protocol):
    """The options the iteration graph is built from (:class:`~fbmpc_gym.agents.solver.
    SQPOptions` has them): declared here so that this module needs nothing from the solver."""

    armijo_coefficient: float
    line_search: str
    filter_size: int
    line_search_step_lengths: Sequence[float]
    merit_penalty_factor: float
    merit_penalty_min: float

__all__ = [
    "ACCEPT_TESTS",
    "FILTER_MARGIN",
    "INFO_FIELDS",
    "THETA_MAX_FACTOR",
    "build_iteration",
    "build_state_guess",
    "linearization_functions",
]

INFO_FIELDS: tuple[str, ...] = (
    "kkt", "stationarity", "gap_norm", "cost", "merit_penalty", "dphi", "step_length", "cost_new",
    "gap_norm_new", "multiplier_norm", "merit", "finite_check", "gap_l1", "dcost", "accepted_by",
    "theta_max", "cost_max",
)
"""The iteration's ``info`` output, in order (scalars of the linearised iterate unless noted):
KKT residual, stationarity (max-norm of the Lagrangian gradient), gap max-norm, cost, merit
penalty c, merit directional derivative, accepted step length (0: none), cost and gap max-norm
of the accepted trial, ||lambda_1..N||_inf, l1 merit, finite check (a plain sum of every
stationarity, gap and step entry: non-finite iff one of them is, which max-norms built on C's
fmax cannot tell), gaps' l1 norm theta, cost directional derivative, which test accepted the
step (index into :data:`ACCEPT_TESTS`), and the filter's bounds theta_max and cost_max."""

ACCEPT_TESTS: tuple[str, ...] = ("none", "merit", "cost", "gap")
"""Values of ``info["accepted_by"]``: no step, the l1-merit Armijo test, the filter's Armijo
test on the cost, the filter's gap reduction."""

THETA_MAX_FACTOR = 1e4
"""Filter line search: a cost-decrease step may raise the gaps' l1 norm up to this times
max(1, l1 norm at the solve's first iterate)."""
FILTER_MARGIN = 1e-5
"""gamma of the filter: an iterate (theta, cost) enters the filter as ((1 - gamma) theta,
cost - gamma theta), and a trial reduces the gaps if theta <= (1 - gamma) theta(0)."""

_ACCEPT_NONE, _ACCEPT_MERIT, _ACCEPT_COST, _ACCEPT_GAP = (float(ACCEPT_TESTS.index(n)) for n in ACCEPT_TESTS)

# Common-subexpression elimination: the dynamics and the residuals of a node share most of their
# rigid-body terms (kinematics, ABA, contact force), which SX graphs otherwise evaluate again
# (the instructions it saves: docs/solver.md).
_SX_OPTIONS = {"cse": True}


# ----------------------------------------------------------------------------------------
# Dense helpers
# ----------------------------------------------------------------------------------------


def _sym_products(a: ca.SX, b: ca.SX) -> ca.SX:
    """a^T b for a result known to be symmetric: computes the upper triangle only."""
    n = a.size2()
    out = ca.SX(n, n)
    for i in range(n):
        ai = a[:, i]
        for j in range(i, n):
            e = ca.dot(ai, b[:, j])
            out[i, j] = e
            if i != j:
                out[j, i] = e
    return out


def _cholesky(a: ca.SX) -> list[list[ca.SX]]:
    """Lower Cholesky factor of a symmetric matrix (NaN if not positive definite)."""
    n = a.size1()
    low = [[ca.SX(0) for _ in range(n)] for _ in range(n)]
    for j in range(n):
        s = a[j, j] - sum((low[j][k] * low[j][k] for k in range(j)), ca.SX(0))
        low[j][j] = ca.sqrt(s)
        for i in range(j + 1, n):
            t = a[i, j] - sum((low[i][k] * low[j][k] for k in range(j)), ca.SX(0))
            low[i][j] = t / low[j][j]
    return low


# ----------------------------------------------------------------------------------------
# 1. Linearise (calcDiff)
# ----------------------------------------------------------------------------------------


class NodeLinearisation(NamedTuple):
    """The Gauss-Newton model of one running node (SX): see the module docstring, step 1."""

    f: ca.SX
    fbar: ca.SX
    fx: ca.SX
    fu: ca.SX
    r: ca.SX
    rx: ca.SX
    ru: ca.SX
    cost: ca.SX
    lx: ca.SX
    lu: ca.SX


def linearise_node(problem: OptimalControlProblem, x: ca.SX, u: ca.SX, p: ca.SX, x_next: ca.SX) -> NodeLinearisation:
    """Dynamics, gap, residual and their Jacobians, the cost and its gradient at node (x, u, p)
    with successor state ``x_next`` (module docstring, step 1)."""
    fns = problem.stage_functions()
    f = fns.dynamics(x, u, p)
    r = fns.running_residual(x, u, p)
    rx, ru = ca.jacobian(r, x), ca.jacobian(r, u)
    return NodeLinearisation(
        f=f, fbar=f - x_next, fx=ca.jacobian(f, x), fu=ca.jacobian(f, u), r=r, rx=rx, ru=ru,
        cost=0.5 * ca.dot(r, r), lx=ca.mtimes(rx.T, r), lu=ca.mtimes(ru.T, r),
    )


def linearization_functions(problem: OptimalControlProblem) -> tuple[ca.Function, ca.Function]:
    """The node linearisations the solver uses (for tests and diagnostics).

    :return: ``running(x, u, p) -> (f, Fx, Fu, r, Rx, Ru)`` and ``terminal(x, p) -> (r_N, Rx_N)``,
        with the shapes of the symbol table (all dense).
    """
    nx, nu, npar = problem.nx, problem.nu, problem.n_params
    x, u, p = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar)
    lin = linearise_node(problem, x, u, p, ca.SX.zeros(nx))
    rn = problem.stage_functions().terminal_residual(x, p)
    d = ca.densify
    running = ca.Function(
        "linearize_running", [x, u, p], [lin.f, d(lin.fx), d(lin.fu), lin.r, d(lin.rx), d(lin.ru)],
        ["x", "u", "p"], ["f", "Fx", "Fu", "r", "Rx", "Ru"],
    )
    terminal = ca.Function(
        "linearize_terminal", [x, p], [rn, d(ca.jacobian(rn, x))], ["x", "p"], ["r_N", "Rx_N"]
    )
    return running, terminal


# ----------------------------------------------------------------------------------------
# 2. Backward pass (Riccati)
# ----------------------------------------------------------------------------------------


def riccati_step(lin: NodeLinearisation, vxx_next: ca.SX, vx_next: ca.SX, mu: ca.SX) -> tuple[ca.SX, ...]:
    """One Riccati step (module docstring, step 2): (Vxx_k, Vx_k, k_k, K_k) from the node's
    linearisation and the successor's value function; only the upper triangle of ``vxx_next``
    is read."""
    nx, nu = lin.fx.size1(), lin.fu.size2()
    vsym = ca.SX(nx, nx)
    for i in range(nx):
        for j in range(i, nx):
            vsym[i, j] = vxx_next[i, j]
            vsym[j, i] = vxx_next[i, j]
    vplus = vx_next + ca.mtimes(vsym, lin.fbar)
    fxu = ca.horzcat(lin.fx, lin.fu)
    rxu = ca.horzcat(lin.rx, lin.ru)
    hess = _sym_products(rxu, rxu) + _sym_products(fxu, ca.mtimes(vsym, fxu))
    hess = hess + mu * ca.SX.eye(nx + nu)
    qx = lin.lx + ca.mtimes(lin.fx.T, vplus)
    qu = lin.lu + ca.mtimes(lin.fu.T, vplus)
    qxx, qxu, quu = hess[:nx, :nx], hess[:nx, nx:], hess[nx:, nx:]
    low = _cholesky(quu)
    # W = L^-1 [Qu, Qux] (forward substitution, row by row)
    rhs = ca.horzcat(qu, qxu.T)
    w_rows: list[ca.SX] = []
    for i in range(nu):
        row = rhs[i, :]
        for k in range(i):
            row = row - low[i][k] * w_rows[k]
        w_rows.append(row / low[i][i])
    w_mat = ca.vertcat(*w_rows)  # nu x (1 + nx)
    # [k, K] = -L^-T W (back substitution)
    z_rows: list[ca.SX | None] = [None] * nu
    for i in reversed(range(nu)):
        row = -w_rows[i]
        for k in range(i + 1, nu):
            row = row - low[k][i] * z_rows[k]
        z_rows[i] = row / low[i][i]
    z_mat = ca.vertcat(*z_rows)
    kff, gain = z_mat[:, 0], z_mat[:, 1:]
    wx, wv = w_mat[:, 1:], w_mat[:, 0]
    vxx = qxx - _sym_products(wx, wx)
    vx = qx - ca.mtimes(wx.T, wv)
    return vxx, vx, kff, gain


class _Phases(NamedTuple):
    """The SX functions the MX iteration calls."""

    stage: ca.Function
    terminal: ca.Function
    forward: ca.Function
    trial: ca.Function
    trial_terminal: ca.Function


def _phase_functions(problem: OptimalControlProblem) -> _Phases:
    """The node-level SX functions of every phase: ``stage`` (linearise + Riccati step),
    ``terminal`` (terminal value function and cost), ``forward`` (one node of the forward
    pass), ``trial`` and ``trial_terminal`` (cost and gaps at a trial point, no derivatives)."""
    nx, nu, npar = problem.nx, problem.nu, problem.n_params
    fns = problem.stage_functions()
    x, u, p, xn = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("p", npar), ca.SX.sym("x_next", nx)
    vxx_next, vx_next, mu = ca.SX.sym("Vxx_next", nx, nx), ca.SX.sym("Vx_next", nx), ca.SX.sym("mu")
    lin = linearise_node(problem, x, u, p, xn)
    vxx, vx, kff, gain = riccati_step(lin, vxx_next, vx_next, mu)
    stage = ca.Function(
        "sqp_stage", [x, u, p, xn, vxx_next, vx_next, mu],
        [ca.densify(vxx), ca.densify(vx), ca.densify(kff), ca.densify(gain), lin.fx, lin.fu, ca.densify(lin.fbar),
         ca.densify(lin.lx), ca.densify(lin.lu), lin.cost],
        _SX_OPTIONS,
    )
    rn = fns.terminal_residual(x, p)
    rnx = ca.jacobian(rn, x)
    terminal = ca.Function(
        "sqp_terminal", [x, p, mu],
        [ca.densify(_sym_products(rnx, rnx) + mu * ca.SX.eye(nx)), ca.densify(ca.mtimes(rnx.T, rn)),
         0.5 * ca.dot(rn, rn)],
        _SX_OPTIONS,
    )
    # one node of the forward pass: step, multiplier, stationarity (max-norm, and a plain sum
    # for the finite check), cost directional derivative
    sfx, sfu = ca.SX.sym("Fx", lin.fx.sparsity()), ca.SX.sym("Fu", lin.fu.sparsity())
    sfbar, skff, sgain = ca.SX.sym("fbar", nx), ca.SX.sym("k", nu), ca.SX.sym("K", nu, nx)
    slx, slu = ca.SX.sym("lx", nx), ca.SX.sym("lu", nu)
    svxx, svx = ca.SX.sym("Vxx_next", nx, nx), ca.SX.sym("Vx_next", nx)
    sdx, slam, sfree = ca.SX.sym("dx", nx), ca.SX.sym("lam", nx), ca.SX.sym("x_free")
    sdu = skff + ca.mtimes(sgain, sdx)
    sdxn = ca.mtimes(sfx, sdx) + ca.mtimes(sfu, sdu) + sfbar
    slamn = svx + ca.mtimes(svxx, sdxn)
    stat_u = slu + ca.mtimes(sfu.T, slamn)
    stat_x = sfree * (slx + ca.mtimes(sfx.T, slamn) - slam)
    forward = ca.Function(
        "sqp_forward", [sfx, sfu, sfbar, skff, sgain, slx, slu, svxx, svx, sdx, slam, sfree],
        [sdu, sdxn, slamn, ca.fmax(ca.mmax(ca.fabs(stat_u)), ca.mmax(ca.fabs(stat_x))),
         ca.dot(slx, sdx) + ca.dot(slu, sdu), ca.sum1(stat_u) + ca.sum1(stat_x)],
    )
    trial = ca.Function(
        "sqp_trial", [x, u, p, xn], [lin.cost, ca.sum1(ca.fabs(lin.fbar)), ca.mmax(ca.fabs(lin.fbar))], _SX_OPTIONS
    )
    trial_terminal = ca.Function("sqp_trial_terminal", [x, p], [0.5 * ca.dot(rn, rn)], _SX_OPTIONS)
    return _Phases(stage, terminal, forward, trial, trial_terminal)


class BackwardPass(NamedTuple):
    """MX results of the backward pass: per running node the ``stage`` outputs (Vxx, Vx, k,
    K, Fx, Fu, fbar, lx, lu, cost), the value functions Vxx_k, Vx_k of nodes 0..N, the
    terminal cost."""

    nodes: list
    vxx: list
    vx: list
    terminal_cost: ca.MX


def backward_pass(phases: _Phases, X: ca.MX, U: ca.MX, P: ca.MX, mu: ca.MX) -> BackwardPass:  # noqa: N803
    """Linearise every node and run the Riccati recursion from node N down to node 0."""
    n = U.size2()
    vxx_n, vx_n, cost_n = phases.terminal(X[:, n], P[:, n], mu)
    vxx, vx = [None] * (n + 1), [None] * (n + 1)
    vxx[n], vx[n] = vxx_n, vx_n
    nodes = [None] * n
    for k in reversed(range(n)):
        nodes[k] = phases.stage(X[:, k], U[:, k], P[:, k], X[:, k + 1], vxx[k + 1], vx[k + 1], mu)
        vxx[k], vx[k] = nodes[k][0], nodes[k][1]
    return BackwardPass(nodes, vxx, vx, cost_n)


# ----------------------------------------------------------------------------------------
# 3. Forward pass (linear rollout of the step, multipliers)
# ----------------------------------------------------------------------------------------


class ForwardPass(NamedTuple):
    """MX results of the forward pass: steps dX (nx, N+1), dU (nu, N), multipliers Lam
    (nx, N+1), per-node stationarity max-norms (N+1 entries, the last grad_{x_N} L), cost
    directional derivative, per-node finite-check sums and the terminal node's."""

    dX: ca.MX
    dU: ca.MX
    lam: ca.MX
    stationarity: list
    dcost: ca.MX
    checks: list
    terminal_check: ca.MX


def forward_pass(phases: _Phases, bwd: BackwardPass) -> ForwardPass:
    """The linear rollout from dx_0 = 0 and the multipliers lambda_k (module docstring, step 3)."""
    n = len(bwd.nodes)
    nx = bwd.vx[0].size1()
    dx = ca.MX.zeros(nx, 1)
    lam = bwd.vx[0]
    dxs, dus, lams, stats, dcosts, checks = [dx], [], [lam], [], [], []
    for k in range(n):
        _, _, kff_k, gain_k, fx_k, fu_k, fbar_k, lx_k, lu_k, _ = bwd.nodes[k]
        du, dx, lam, stat_k, dc_k, check_k = phases.forward(
            fx_k, fu_k, fbar_k, kff_k, gain_k, lx_k, lu_k, bwd.vxx[k + 1], bwd.vx[k + 1], dx, lam,
            1.0 if k > 0 else 0.0,  # x_0 is fixed: its stationarity is not counted
        )
        dxs.append(dx)
        dus.append(du)
        lams.append(lam)
        stats.append(stat_k)
        dcosts.append(dc_k)
        checks.append(check_k)
    vx_n = bwd.vx[n]
    stats.append(ca.mmax(ca.fabs(vx_n - lam)))  # grad_{x_N} L = lx_N - lambda_N (Vx_N = lx_N)
    dcosts.append(ca.dot(vx_n, dx))
    dX, dU = ca.horzcat(*dxs), ca.horzcat(*dus)  # noqa: N806
    return ForwardPass(dX, dU, ca.horzcat(*lams), stats, sum(dcosts[1:], dcosts[0]), checks, ca.sum1(vx_n - lam))


# ----------------------------------------------------------------------------------------
# 4. Stopping test
# ----------------------------------------------------------------------------------------


class StoppingTest(NamedTuple):
    """MX scalars of the current iterate: KKT residual, stationarity, gap max-norm and l1
    norm theta, cost, ||lambda_1..N||_inf, finite check."""

    kkt: ca.MX
    stationarity: ca.MX
    gap_norm: ca.MX
    gap_l1: ca.MX
    cost: ca.MX
    multiplier_norm: ca.MX
    finite_check: ca.MX


def stopping_test(bwd: BackwardPass, fwd: ForwardPass) -> StoppingTest:
    """The KKT residual of the iterate (module docstring, step 4) and the norms the line search
    and the driver need."""
    fbars = ca.horzcat(*[node[6] for node in bwd.nodes])
    cost = sum((node[9] for node in bwd.nodes), bwd.terminal_cost)
    gap_l1 = ca.sum1(ca.sum2(ca.fabs(fbars)))
    gap_inf = ca.mmax(ca.fabs(fbars))
    stat_inf = ca.mmax(ca.vertcat(*fwd.stationarity))
    lam_inf = ca.mmax(ca.fabs(fwd.lam[:, 1:]))
    check = sum(fwd.checks, fwd.terminal_check + gap_l1 + ca.sum1(ca.sum2(fwd.dX)) + ca.sum1(ca.sum2(fwd.dU))
                + cost + lam_inf)
    return StoppingTest(ca.fmax(stat_inf, gap_inf), stat_inf, gap_inf, gap_l1, cost, lam_inf, check)


# ----------------------------------------------------------------------------------------
# 5. Trial step and line search (tryStep)
# ----------------------------------------------------------------------------------------


def acceptance_test(options: IterationOptions, n: int, group: tuple[float, ...]) -> ca.Function:
    """SX: the first step length of ``group`` whose trial passes the acceptance test (0 if
    none), with the trial's cost and gap max-norm and which test accepted it (index into
    :data:`ACCEPT_TESTS`).

    Inputs: phi(0) the merit, Dphi, c, cost(0), dcost, theta(0), theta_max, cost_max, the filter
    (2, filter_size), and per trial the node costs, gap l1 and max-norms (1, N·len(group)) and
    terminal costs (1, len(group)). The tests are those of :mod:`.solver` (*Line search*).
    """
    m = len(group)
    eta = float(options.armijo_coefficient)
    use_filter = options.line_search == "filter"
    n_filter = options.filter_size
    s_merit0, s_dphi, s_pen = ca.SX.sym("merit0"), ca.SX.sym("dphi"), ca.SX.sym("c")
    s_cost0, s_dcost, s_theta0 = ca.SX.sym("cost0"), ca.SX.sym("dcost"), ca.SX.sym("theta0")
    s_theta_max, s_cost_max = ca.SX.sym("theta_max"), ca.SX.sym("cost_max")
    s_filter = ca.SX.sym("filter", 2, n_filter)
    s_costs, s_l1, s_inf = (ca.SX.sym(nm, 1, n * m) for nm in ("costs", "l1", "inf"))
    s_tcost = ca.SX.sym("terminal_costs", 1, m)
    slack = 1e-12 * (1 + ca.fabs(s_merit0))
    slack_cost = 1e-12 * (1 + ca.fabs(s_cost0))
    descent = ca.fmin(s_dphi, 0)
    alpha_sel, cost_sel, gap_sel, how_sel = ca.SX(0), ca.SX(0), ca.SX(0), ca.SX(_ACCEPT_NONE)
    for j in reversed(range(m)):
        blk = slice(j * n, (j + 1) * n)
        cost_j = ca.sum2(s_costs[0, blk]) + s_tcost[0, j]
        theta_j = ca.sum2(s_l1[0, blk])
        merit_j = cost_j + s_pen * theta_j
        ok = merit_j <= s_merit0 + eta * group[j] * descent + slack
        how = ca.if_else(ok, _ACCEPT_MERIT, _ACCEPT_NONE)
        if use_filter:
            # inside the bounds, not dominated by any filter entry (entries: margins
            # already applied; padding +inf), and Armijo on the cost or less infeasible
            dominated = ca.SX(0)
            for e in range(n_filter):
                dominated = ca.logic_or(
                    dominated, ca.logic_and(theta_j >= s_filter[0, e], cost_j >= s_filter[1, e])
                )
            admissible = ca.logic_and(
                ca.logic_and(theta_j <= s_theta_max, cost_j <= s_cost_max), ca.logic_not(dominated)
            )
            ok_cost = ca.logic_and(s_dcost < 0, cost_j <= s_cost0 + eta * group[j] * s_dcost + slack_cost)
            ok_gap = theta_j <= (1.0 - FILTER_MARGIN) * s_theta0
            how = ca.if_else(ok, _ACCEPT_MERIT, ca.if_else(
                admissible, ca.if_else(ok_cost, _ACCEPT_COST, ca.if_else(ok_gap, _ACCEPT_GAP, _ACCEPT_NONE)),
                _ACCEPT_NONE))
            ok = how > _ACCEPT_NONE
        alpha_sel = ca.if_else(ok, group[j], alpha_sel)
        cost_sel = ca.if_else(ok, cost_j, cost_sel)
        gap_sel = ca.if_else(ok, ca.mmax(s_inf[0, blk]), gap_sel)
        how_sel = ca.if_else(ok, how, how_sel)
    return ca.Function(
        f"sqp_select_{m}",
        [s_merit0, s_dphi, s_pen, s_cost0, s_dcost, s_theta0, s_theta_max, s_cost_max, s_filter,
         s_costs, s_l1, s_inf, s_tcost],
        [alpha_sel, cost_sel, gap_sel, how_sel],
    )


def _line_search(phases: _Phases, options: IterationOptions, group: tuple[float, ...], X, U, P, dX, dU,  # noqa: N803
                 merit0, dphi, penalty, cost0, dcost, theta0, theta_max, cost_max, filt):
    """MX: the trial costs and gaps of the step lengths ``group`` by one mapped call, then
    :func:`acceptance_test`: (alpha, cost_new, gap_new, accepted_by)."""
    m = len(group)
    n = U.size2()
    xa = [X + a * dX for a in group]
    ua = [U + a * dU for a in group]
    t_cost, t_l1, t_inf = phases.trial.map(n * m)(
        ca.horzcat(*[xi[:, :n] for xi in xa]), ca.horzcat(*ua),
        ca.repmat(P[:, :n], 1, m), ca.horzcat(*[xi[:, 1:] for xi in xa]),
    )
    t_term = phases.trial_terminal.map(m)(ca.horzcat(*[xi[:, n] for xi in xa]), ca.repmat(P[:, n], 1, m))
    return acceptance_test(options, n, group)(merit0, dphi, penalty, cost0, dcost, theta0, theta_max, cost_max,
                                              filt, t_cost, t_l1, t_inf, t_term)


def try_steps(phases: _Phases, options: IterationOptions, X, U, P, fwd: ForwardPass, stop: StoppingTest,  # noqa: N803
              c_in: ca.MX, ls: ca.MX) -> tuple[ca.MX, ...]:
    """The line search of the iteration (module docstring, step 5).

    :return: MX (alpha, cost_new, gap_new, accepted_by, merit penalty c, merit phi(0), Dphi,
        theta_max, cost_max).
    """
    alphas = tuple(float(a) for a in options.line_search_step_lengths)
    n, nx, nu, npar = U.size2(), X.size1(), U.size1(), P.size1()
    n_filter = options.filter_size
    # the merit penalty c never decreases within a solve (c_in: the previous iteration's)
    penalty = ca.fmax(ca.fmax(c_in, options.merit_penalty_factor * stop.multiplier_norm), options.merit_penalty_min)
    merit0 = stop.cost + penalty * stop.gap_l1
    dphi = fwd.dcost - penalty * stop.gap_l1
    # filter bounds: theta_max <= 0 on input (first iteration of a solve) -> from this iterate
    first = ls[0] <= 0
    theta_max = ca.if_else(first, THETA_MAX_FACTOR * ca.fmax(1, stop.gap_l1), ls[0])
    cost_max = ca.if_else(first, stop.cost, ls[1])
    filt = ca.reshape(ls[2:], 2, n_filter)
    ls_args = (X, U, P, fwd.dX, fwd.dU, merit0, dphi, penalty, stop.cost, fwd.dcost, stop.gap_l1, theta_max,
               cost_max, filt)
    alpha, cost_new, gap_new, how = _line_search(phases, options, alphas[:1], *ls_args)
    if len(alphas) > 1:
        # the backtracking step lengths: a branch evaluated only when the first is rejected
        # (switch index 0 -> backtrack, anything else -> skip)
        b_args = [ca.MX.sym(nm, sh) for nm, sh in (
            ("X", (nx, n + 1)), ("U", (nu, n)), ("P", (npar, n + 1)), ("dX", (nx, n + 1)), ("dU", (nu, n)),
            ("merit0", (1, 1)), ("dphi", (1, 1)), ("c", (1, 1)), ("cost0", (1, 1)), ("dcost", (1, 1)),
            ("theta0", (1, 1)), ("theta_max", (1, 1)), ("cost_max", (1, 1)), ("filter", (2, n_filter)))]
        b_fn = ca.Function("sqp_backtrack", b_args, list(_line_search(phases, options, alphas[1:], *b_args)))
        skip_fn = ca.Function("sqp_backtrack_skip", b_args, [ca.MX(0), ca.MX(0), ca.MX(0), ca.MX(_ACCEPT_NONE)])
        backtrack = ca.Function.conditional("sqp_backtrack_switch", [b_fn], skip_fn)
        b_alpha, b_cost, b_gap, b_how = backtrack(alpha > 0, *ls_args)
        first_ok = alpha > 0
        alpha, cost_new, gap_new, how = (
            ca.if_else(first_ok, alpha, b_alpha), ca.if_else(first_ok, cost_new, b_cost),
            ca.if_else(first_ok, gap_new, b_gap), ca.if_else(first_ok, how, b_how),
        )
    return alpha, cost_new, gap_new, how, penalty, merit0, dphi, theta_max, cost_max


# ----------------------------------------------------------------------------------------
# The iteration
# ----------------------------------------------------------------------------------------


def build_iteration(problem: OptimalControlProblem, options: IterationOptions) -> ca.Function:
    """One whole SQP iteration as a CasADi MX function calling the phases' SX functions.

    Inputs: X (nx, N+1), U (nu, N), P (n_params, N+1), mu (1), c (1) (CasADi column-major, i.e.
    the memory of numpy C-order arrays of shapes (N+1, nx), (N, nu), (N+1, n_params)), ls
    (2 + 2 filter_size: theta_max, cost_max (theta_max <= 0: both from this iterate), then the
    filter entries (theta_e, cost_e) column by column, +inf padding).
    Outputs: X_new, U_new (the accepted iterate), dX, dU (the step), Lam (nx, N+1, multipliers),
    K0 (nu, nx), info (:data:`INFO_FIELDS`).
    """
    n, nx, nu, npar = problem.horizon, problem.nx, problem.nu, problem.n_params
    phases = _phase_functions(problem)
    X, U, P = ca.MX.sym("X", nx, n + 1), ca.MX.sym("U", nu, n), ca.MX.sym("P", npar, n + 1)  # noqa: N806
    mu, c_in = ca.MX.sym("mu"), ca.MX.sym("c")
    ls = ca.MX.sym("ls", 2 + 2 * options.filter_size)
    bwd = backward_pass(phases, X, U, P, mu)
    fwd = forward_pass(phases, bwd)
    stop = stopping_test(bwd, fwd)
    alpha, cost_new, gap_new, how, penalty, merit0, dphi, theta_max, cost_max = try_steps(
        phases, options, X, U, P, fwd, stop, c_in, ls
    )
    # the accepted iterate (the same one if alpha = 0)
    s_z, s_dz, s_a = ca.SX.sym("z", nx * (n + 1) + nu * n), ca.SX.sym("dz", nx * (n + 1) + nu * n), ca.SX.sym("a")
    update = ca.Function("sqp_update", [s_z, s_dz, s_a], [ca.if_else(s_a > 0, s_z + s_a * s_dz, s_z)])
    z_new = update(ca.vertcat(ca.vec(X), ca.vec(U)), ca.vertcat(ca.vec(fwd.dX), ca.vec(fwd.dU)), alpha)
    X_new = ca.reshape(z_new[: nx * (n + 1)], nx, n + 1)  # noqa: N806
    U_new = ca.reshape(z_new[nx * (n + 1):], nu, n)  # noqa: N806
    values = {
        "kkt": stop.kkt, "stationarity": stop.stationarity, "gap_norm": stop.gap_norm, "cost": stop.cost,
        "merit_penalty": penalty, "dphi": dphi, "step_length": alpha, "cost_new": cost_new, "gap_norm_new": gap_new,
        "multiplier_norm": stop.multiplier_norm, "merit": merit0, "finite_check": stop.finite_check,
        "gap_l1": stop.gap_l1, "dcost": fwd.dcost, "accepted_by": how, "theta_max": theta_max, "cost_max": cost_max,
    }
    if set(values) != set(INFO_FIELDS):
        raise AssertionError(f"info values {sorted(values)} do not match INFO_FIELDS {sorted(INFO_FIELDS)}")
    info = ca.vertcat(*(values[name] for name in INFO_FIELDS))
    return ca.Function(
        "fbmpc_sqp_iteration", [X, U, P, mu, c_in, ls],
        [X_new, U_new, fwd.dX, fwd.dU, fwd.lam, bwd.nodes[0][3], info],
        ["X", "U", "P", "mu", "c", "ls"], ["X_new", "U_new", "dX", "dU", "Lam", "K0", "info"],
    )


def build_state_guess(problem: OptimalControlProblem, kind: str) -> ca.Function:
    """guess(X (nx, N+1), U (nu, N), P (n_params, N+1)) -> X_guess (nx, N+1), the memory
    layouts of :func:`build_iteration`: "rollout": X_0, then X_{k+1} = f(X_k, U_k, P_k);
    "predict_last": X with its last column f(X_{N-1}, U_{N-1}, P_{N-1})."""
    n, nx, nu, npar = problem.horizon, problem.nx, problem.nu, problem.n_params
    dynamics = problem.stage_functions().dynamics
    xs, us, ps = ca.SX.sym("X", nx, n + 1), ca.SX.sym("U", nu, n), ca.SX.sym("P", npar, n + 1)
    if kind == "rollout":
        states = [xs[:, 0]]
        for k in range(n):
            states.append(dynamics(states[-1], us[:, k], ps[:, k]))
    else:
        states = [xs[:, k] for k in range(n)] + [dynamics(xs[:, n - 1], us[:, n - 1], ps[:, n - 1])]
    return ca.Function(f"fbmpc_guess_{kind}", [xs, us, ps], [ca.horzcat(*states)], ["X", "U", "P"], ["X_guess"],
                       _SX_OPTIONS)
