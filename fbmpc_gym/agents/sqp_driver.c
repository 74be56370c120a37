/* The solve loop of GaussNewtonSQP in C, compiled into the same library as the iteration.
 *
 * It is GaussNewtonSQP._iterate_python line for line (stopping test, Levenberg-Marquardt update,
 * filter bookkeeping), so that a solve costs one call from Python instead of one call plus a few
 * microseconds of Python per iteration. tests/agents/test_solver.py checks that both give
 * bit-identical iterates and statistics. @SYMBOL@ is replaced by the iteration's C symbol.
 *
 * Floating-point contraction is off in this function (the attribute for gcc, the pragma for
 * clang): a fused multiply-add would round differently from the Python loop.
 */
#pragma STDC FP_CONTRACT OFF

/* Layout of the iteration's info output: keep in sync with solver._I_*. */
#define FB_KKT 0
#define FB_STAT 1
#define FB_GAP 2
#define FB_COST 3
#define FB_PENALTY 4
#define FB_ALPHA 6
#define FB_COST_NEW 7
#define FB_GAP_NEW 8
#define FB_CHECK 11
#define FB_GAP_L1 12
#define FB_THETA_MAX 15
#define FB_COST_MAX 16

/* options[] */
#define FB_OPT_MAX_ITER 0
#define FB_OPT_TOL 1
#define FB_OPT_MU_INIT 2
#define FB_OPT_MU_MIN 3
#define FB_OPT_MU_MAX 4
#define FB_OPT_FACTOR 5
#define FB_OPT_PENALTY_MIN 6
#define FB_OPT_USE_FILTER 7
#define FB_OPT_FILTER_SIZE 8
#define FB_OPT_MARGIN 9

/* result[] */
#define FB_RES_STATUS 0     /* 0 max_iterations, 1 converged, 2 failed */
#define FB_RES_FAILURE 1    /* 0 none, 1 non-finite cost, 2 non-finite step, 3 no step */
#define FB_RES_ITERATIONS 2
#define FB_RES_KKT 3
#define FB_RES_STAT 4
#define FB_RES_COST 5
#define FB_RES_GAP 6
#define FB_RES_MU 7
#define FB_RES_ALPHA 8
#define FB_RES_CUR 9

/* arg[cur] / res[cur]: the iteration's argument and result pointer arrays for the iterate held
 * in buffer cur (0 or 1), already sized for the iteration's internal calls. mu, c and ls are
 * the buffers both arrays point to for those inputs; info the one for that output. */
__attribute__((optimize("fp-contract=off")))
CASADI_SYMBOL_EXPORT int @SYMBOL@_solve(const casadi_real** arg0, casadi_real** res0,
                                          const casadi_real** arg1, casadi_real** res1,
                                          casadi_int* iw, casadi_real* w,
                                          casadi_real* mu_buf, casadi_real* c_buf, casadi_real* ls,
                                          const casadi_real* info, const casadi_real* options,
                                          casadi_real* result, int cur) {
  const int max_iter = (int)options[FB_OPT_MAX_ITER];
  const casadi_real tol = options[FB_OPT_TOL];
  const casadi_real mu_min = options[FB_OPT_MU_MIN], mu_max = options[FB_OPT_MU_MAX];
  const casadi_real factor = options[FB_OPT_FACTOR];
  const int use_filter = options[FB_OPT_USE_FILTER] != 0;
  const int filter_size = (int)options[FB_OPT_FILTER_SIZE];
  const casadi_real margin = options[FB_OPT_MARGIN];
  const casadi_real nan = NAN, inf = INFINITY;
  casadi_real mu = options[FB_OPT_MU_INIT];
  casadi_real kkt = nan, stat = nan, cost = nan, gap = nan, alpha_last = 0.0;
  casadi_real* ft = ls + 2; /* filter entries (theta, cost) interleaved */
  int n_filter = 0, status = 0, failure = 0, iterations = 0, it, j, k;

  c_buf[0] = options[FB_OPT_PENALTY_MIN];
  ls[0] = ls[1] = 0.0;
  for (j = 0; j < 2 * filter_size; ++j) ft[j] = inf;
  for (it = 0; it < max_iter; ++it) {
    casadi_real alpha = 0.0;
    mu_buf[0] = mu;
    if (cur == 0) @SYMBOL@(arg0, res0, iw, w, 0); else @SYMBOL@(arg1, res1, iw, w, 0);
    ++iterations;
    cost = info[FB_COST];
    gap = info[FB_GAP];
    if (!(isfinite(cost) && isfinite(info[FB_GAP_L1]))) {
      kkt = stat = nan;
      status = 2;
      failure = 1;
    } else {
      const int finite = isfinite(info[FB_CHECK]);
      kkt = finite ? info[FB_KKT] : nan;
      stat = finite ? info[FB_STAT] : nan;
      if (finite && kkt <= tol) {
        status = 1;
      } else {
        alpha = finite ? info[FB_ALPHA] : 0.0;
        if (alpha > 0.0) {
          cur = 1 - cur;
          alpha_last = alpha;
          c_buf[0] = info[FB_PENALTY];
          mu = mu / factor;
          if (mu < mu_min) mu = mu_min;
          if (use_filter) {
            /* the iterate just left enters the filter; entries it dominates leave */
            const casadi_real theta = info[FB_GAP_L1], phi = info[FB_COST];
            const casadi_real e_theta = (1.0 - margin) * theta, e_cost = phi - margin * theta;
            k = 0;
            for (j = 0; j < n_filter; ++j) {
              if (!(ft[2 * j] >= e_theta && ft[2 * j + 1] >= e_cost)) {
                ft[2 * k] = ft[2 * j];
                ft[2 * k + 1] = ft[2 * j + 1];
                ++k;
              }
            }
            n_filter = k;
            if (n_filter == filter_size) { /* full: the oldest goes */
              for (j = 1; j < n_filter; ++j) {
                ft[2 * j - 2] = ft[2 * j];
                ft[2 * j - 1] = ft[2 * j + 1];
              }
              --n_filter;
            }
            ft[2 * n_filter] = e_theta;
            ft[2 * n_filter + 1] = e_cost;
            ++n_filter;
            for (j = n_filter; j < filter_size; ++j) ft[2 * j] = ft[2 * j + 1] = inf;
          }
        } else {
          mu = mu * factor;
          if (mu > mu_max) {
            status = 2;
            failure = isfinite(kkt) ? 3 : 2;
          }
        }
      }
    }
    if (iterations == 1) {
      ls[0] = info[FB_THETA_MAX];
      ls[1] = info[FB_COST_MAX];
    }
    if (alpha > 0.0) {
      cost = info[FB_COST_NEW];
      gap = info[FB_GAP_NEW];
    }
    if (status != 0) break;
  }
  result[FB_RES_STATUS] = status;
  result[FB_RES_FAILURE] = failure;
  result[FB_RES_ITERATIONS] = iterations;
  result[FB_RES_KKT] = kkt;
  result[FB_RES_STAT] = stat;
  result[FB_RES_COST] = cost;
  result[FB_RES_GAP] = gap;
  result[FB_RES_MU] = mu;
  result[FB_RES_ALPHA] = alpha_last;
  result[FB_RES_CUR] = cur;
  return 0;
}
