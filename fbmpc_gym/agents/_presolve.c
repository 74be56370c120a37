/* The MPC agents' pre-solve stage, one call per control step (the one implementation;
 * tests/agents/presolve_oracle.py keeps a numpy oracle of it that the tests compare bit for
 * bit):
 *
 *   measured x̂ -> state estimate -> disturbance observer d̂ -> plan state -> delay predictor
 *
 *   fbmpc_presolve_estimate  the estimate x = A·x_previous + B·x̂, the observer's d̂ and the
 *                            plan state (τ̂ + d̂ for the torque-feedback state);
 *   fbmpc_presolve_predict   the plan state predicted over the command delay δ with the
 *                            formulation's compiled model and the commands in flight;
 *   fbmpc_presolve           both, as the agent calls them (from Python: the module function
 *                            step, which also takes the step's inputs as Python objects);
 *   fbmpc_presolve_send      after the solve: the command to send (− d̂, clipped), recorded
 *                            among the commands in flight (from Python: send);
 *   fbmpc_estimate, fbmpc_observe   the estimator's and the observer's update alone.
 *
 * The equations are in the docstrings of fbmpc_gym/agents/estimation.py (StateEstimator,
 * DisturbanceObserver) and fbmpc_gym/agents/mpc.py (the delay predictor). The formulation's
 * models (the observer's one-period residual and the predictor's sub-steps) are CasADi
 * functions compiled at run time like the solver; this file calls them through their C
 * symbols, so they run the very machine code the CasADi bindings would.
 *
 * Built by setuptools as the extension module fbmpc_gym.agents._presolve when the package is
 * installed, with the plant loop's flags (-O2 -fno-fast-math -ffp-contract=off): no fused
 * multiply-add, no reassociation, every expression rounded as numpy rounds it. The matrix-
 * vector products sum each row in column order; the estimator's matrices have at most two
 * non-zeros per row, for which every summation order (numpy's BLAS included) gives the same
 * double. presolve.py loads the same file with ctypes for the set-up and the one-off calls;
 * the two per-step calls are the module's Python functions step and send (below), which take
 * the step's inputs as Python objects: no ctypes argument conversion, no struct field set and
 * no array copy in Python per step.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <stddef.h>
#include <stdint.h>

#include "_layout.h"
#include "_pyargs.h"

/* A CasADi-generated function: int f(const double** arg, double** res, casadi_int* iw,
 * double* w, int mem). */
typedef int (*casadi_fn)(const double **arg, double **res, int64_t *iw, double *w, int mem);

/* The struct, declared once (_layout.h): arrays are C-contiguous float64. */
#define FBMPC_PRESOLVE_FIELDS(X)                                                               \
    X(int64_t, i, nq)                                                                          \
    X(int64_t, i, nx)              /* 2 nq, 3 nq or 2 nq + 1 */                                \
    X(int64_t, i, torque_in_state) /* 1: x[2nq:3nq] is the sensed torque τ̂ */                 \
    X(const double *, p, gain_a)   /* (nx, nx) A of the estimate's update interval */          \
    X(const double *, p, gain_b)   /* (nx, nx) B */                                            \
    X(int64_t, i, passthrough)     /* 1: the estimate is the measurement */                    \
    X(double *, p, measured)       /* (nx,) x̂ */                                              \
    X(double *, p, previous)       /* (nx,) previous estimate (used if has_previous) */        \
    X(int64_t, i, has_previous)                                                                \
    X(double, d, dt)               /* s since the previous estimate (if has_previous) */       \
    X(double, d, t)                /* s, the time of the measurement */                        \
    X(double *, p, estimate)       /* (nx,) out */                                             \
    X(double *, p, plan_state)     /* (nx,) out: the solve's initial state */                  \
    /* disturbance observer (observer_on = 0: none) */                                         \
    X(int64_t, i, observer_on)                                                                 \
    X(double, d, observer_period)  /* s, the residual model's step */                          \
    X(double, d, observer_gain)    /* β */                                                     \
    X(const double *, p, observer_limit) /* (nq,) |d̂| bound, N·m */                           \
    X(int64_t, i, observer_size)   /* observer state: nq (d̂), or 3 nq + 3 with jumps */       \
    X(double *, p, disturbance_previous) /* (observer_size,) (used if has_disturbance) */      \
    X(int64_t, i, has_disturbance)                                                             \
    X(double, d, contact_previous) /* 1.0: the model's contact is active over [t − dt, t) */   \
    X(double *, p, disturbance)    /* (observer_size,) out: d̂ (N·m) first */                 \
    /* jump detector (jump_on = 0: none); state d̂, LP_fast, LP_slow, until, started, armed */ \
    X(int64_t, i, jump_on)                                                                     \
    X(double, d, jump_fast_gain)   /* low-pass gains of the band h = LP_fast(r) − LP_slow(r) */ \
    X(double, d, jump_slow_gain)                                                               \
    X(double, d, jump_gate)        /* a jump: |h_j| > gate·limit_j on some joint */            \
    X(double, d, jump_hold)        /* s after a jump with the gain jump_gain */                \
    X(double, d, jump_gain)        /* the observer's gain then (0: d̂ held) */                 \
    X(casadi_fn, p, residual)      /* r(x_previous, torque, contact, dq, d̂), N·m */           \
    X(const double **, p, residual_arg) /* its argument pointers: the five buffers below */    \
    X(double **, p, residual_res)                                                              \
    X(int64_t *, p, residual_iw)                                                               \
    X(double *, p, residual_w)                                                                 \
    X(double *, p, residual_x)     /* (nx,) */                                                 \
    X(double *, p, residual_torque) /* (nq,) */                                                \
    X(double *, p, residual_contact) /* (1,) */                                                \
    X(double *, p, residual_dq)    /* (nq,) */                                                 \
    X(double *, p, residual_disturbance) /* (nq,) the previous d̂ */                           \
    X(const double *, p, residual_out) /* (nq,) */                                             \
    /* the commands in flight, oldest first: the arrays of a presolve.SentCommands */          \
    X(double *, p, sent_times_base) /* (sent_rows,) s */                                       \
    X(double *, p, sent_commands_base) /* (sent_rows, nq) N·m */                               \
    X(int64_t *, p, sent_window)   /* (2,) first row in use, rows in use; NULL: none */        \
    X(int64_t, i, sent_capacity)   /* most rows in use */                                      \
    X(int64_t, i, sent_rows)                                                                   \
    /* the command to send (fbmpc_presolve_send) */                                            \
    X(const double *, p, torque_limits) /* (nq,) N·m */                                       \
    X(double *, p, command)        /* (nq,) out */                                             \
    X(double, d, delay)            /* δ, s */                                                  \
    /* delay predictor (predictor_on = 0: none) */                                             \
    X(int64_t, i, predictor_on)                                                                \
    X(int64_t, i, substeps)                                                                    \
    X(const double *, p, substep_offsets) /* (substeps,) t_j − t of each sub-step's middle */  \
    X(double, d, contact_now)      /* 1.0: the model's contact is active at t */               \
    X(const double *, p, gravity)  /* (nq,) the torque before the first command, N·m */        \
    X(casadi_fn, p, predictor)     /* x(t + δ) of (x, torques (nq, substeps), contact) */      \
    X(const double **, p, predictor_arg)                                                       \
    X(double **, p, predictor_res)                                                             \
    X(int64_t *, p, predictor_iw)                                                              \
    X(double *, p, predictor_w)                                                                \
    X(double *, p, predictor_x)    /* (nx,) */                                                 \
    X(double *, p, predictor_torques) /* (substeps, nq): column j of CasADi's (nq, substeps) */ \
    X(double *, p, predictor_contact) /* (1,) */                                               \
    X(const double *, p, predictor_out) /* (nx,) */

typedef struct { FBMPC_PRESOLVE_FIELDS(FBMPC_DECLARE_FIELD) } fbmpc_presolve_state;

#define DESCRIBE(type, kind, name) FBMPC_LAYOUT_ROW(fbmpc_presolve_state, kind, name)
static const fbmpc_field presolve_layout[] = {
    FBMPC_PRESOLVE_FIELDS(DESCRIBE) FBMPC_LAYOUT_END(fbmpc_presolve_state)};

const fbmpc_field *fbmpc_presolve_layout(void) { return presolve_layout; }

/* Return codes of fbmpc_presolve and fbmpc_presolve_predict. */
enum {
    FBMPC_PRESOLVE_OK = 0,
    FBMPC_PRESOLVE_NOT_FINITE = -1,   /* the measurement has a NaN or inf: nothing computed */
    FBMPC_PRESOLVE_NEEDS_GRAVITY = 1, /* no command acts at the first sub-step and gravity is
                                         NULL: fill it from the estimate, call predict */
};

int64_t fbmpc_presolve_code_not_finite(void) { return FBMPC_PRESOLVE_NOT_FINITE; }
int64_t fbmpc_presolve_code_needs_gravity(void) { return FBMPC_PRESOLVE_NEEDS_GRAVITY; }

/* out = a·x + b·y, (n, n) row-major a and b, each product row summed in column order from
 * 0.0 (numpy's a.dot(x) then += b.dot(y)). */
void fbmpc_estimate(int64_t n, const double *a, const double *b, const double *x, const double *y,
                    double *out) {
    for (int64_t i = 0; i < n; ++i) {
        double sa = 0.0, sb = 0.0;
        const double *ra = a + i * n, *rb = b + i * n;
        for (int64_t j = 0; j < n; ++j) sa += ra[j] * x[j];
        for (int64_t j = 0; j < n; ++j) sb += rb[j] * y[j];
        out[i] = sa + sb;
    }
}

/* The jump detector of the observer (EstimatorConfig.disturbance_jump_gate): the band
 * h = LP_fast(r) − LP_slow(r) of the residual r (nq,) N·m, in state = (LP_fast (nq),
 * LP_slow (nq), until s, started, armed) updated in place. A jump is |h_j| > gate·limit_j on
 * some joint while armed: it sets until = t + hold and disarms the detector, which re-arms
 * once the band is back under the gate after the hold (so a jump's hold is never extended,
 * and a loop that keeps the band up cannot keep the observer fast). Returns the observer's
 * gain at t: jump_gain before until, else gain. The filters start at the first residual. */
double fbmpc_jump_gain(const fbmpc_presolve_state *s, double t, const double *r, double *state) {
    const int64_t nq = s->nq;
    double *fast = state, *slow = state + nq, *until = state + 2 * nq, *started = state + 2 * nq + 1;
    double *armed = state + 2 * nq + 2;
    int jump = 0;
    for (int64_t k = 0; k < nq; ++k) {
        if (*started == 0.0) {
            fast[k] = r[k];
            slow[k] = r[k];
        } else {
            fast[k] = fast[k] + s->jump_fast_gain * (r[k] - fast[k]);
            slow[k] = slow[k] + s->jump_slow_gain * (r[k] - slow[k]);
        }
        if (fabs(fast[k] - slow[k]) > s->jump_gate * s->observer_limit[k]) jump = 1;
    }
    if (*started == 0.0) *armed = 1.0;
    *started = 1.0;
    if (!(t < *until)) {
        if (jump && *armed != 0.0) {
            *until = t + s->jump_hold;
            *armed = 0.0;
        } else if (!jump) {
            *armed = 1.0;
        }
    }
    return t < *until ? s->jump_gain : s->observer_gain;
}

/* The observer's low-pass and bound: out = clip(d + β·(r − d), −limit, limit); returns 0, or
 * 1 (out = d) when r·r is not finite (a residual too large to be a torque). */
int64_t fbmpc_observe(int64_t nq, double gain, const double *limit, const double *d,
                      const double *r, double *out) {
    double rr = 0.0;
    for (int64_t k = 0; k < nq; ++k) rr += r[k] * r[k];
    if (!isfinite(rr)) {
        for (int64_t k = 0; k < nq; ++k) out[k] = d[k];
        return 1;
    }
    for (int64_t k = 0; k < nq; ++k) {
        double v = d[k] + gain * (r[k] - d[k]);
        if (v > limit[k]) v = limit[k];  /* np.minimum then np.maximum; NaN is not possible */
        if (v < -limit[k]) v = -limit[k];
        out[k] = v;
    }
    return 0;
}

static int all_finite(const double *x, int64_t n) {
    for (int64_t k = 0; k < n; ++k)
        if (!isfinite(x[k])) return 0;
    return 1;
}

/* The commands in flight, in time order: the rows of sent_window. */
typedef struct {
    const double *times;     /* (count,) s */
    const double *commands;  /* (count, nq) N·m */
    int64_t count;
} in_flight;

static in_flight sent_in_flight(const fbmpc_presolve_state *s) {
    in_flight rows = {NULL, NULL, 0};
    if (s->sent_window != NULL) {
        rows.times = s->sent_times_base + s->sent_window[0];
        rows.commands = s->sent_commands_base + s->sent_window[0] * s->nq;
        rows.count = s->sent_window[1];
    }
    return rows;
}

/* Append (t s, command (nq,) N m) to the commands in flight (times (rows,) s, commands
 * (rows, nq) N m, window = (first row in use, rows in use)): the oldest is dropped when
 * capacity are in use, and the window moves to the arrays' first row when it reaches their
 * end. */
void fbmpc_sent_append(double *times, double *commands, int64_t *window, int64_t capacity,
                       int64_t rows, int64_t nq, double t, const double *command) {
    int64_t start = window[0], count = window[1];
    if (count == capacity) {
        ++start;
        --count;
    }
    int64_t end = start + count;
    if (end == rows) {
        for (int64_t k = 0; k < count; ++k) {
            times[k] = times[start + k];
            for (int64_t j = 0; j < nq; ++j) commands[k * nq + j] = commands[(start + k) * nq + j];
        }
        start = 0;
        end = count;
    }
    times[end] = t;
    for (int64_t j = 0; j < nq; ++j) commands[end * nq + j] = command[j];
    window[0] = start;
    window[1] = count + 1;
}

/* The command acting at time tau: the last one sent by tau (entries in time order), or NULL. */
static const double *acting_at(const fbmpc_presolve_state *s, double tau) {
    const in_flight sent = sent_in_flight(s);
    const double *acting = NULL;
    for (int64_t k = 0; k < sent.count; ++k) {
        if (sent.times[k] > tau) break;
        acting = sent.commands + k * s->nq;
    }
    return acting;
}

/* The d̂ the plan state and the prediction use: this step's, or with the jump detector the
 * previous step's (a fast d̂ of this step holds this sample's velocity error, which the
 * estimate holds already: the plan would count it twice). */
static const double *plan_disturbance(const fbmpc_presolve_state *s) {
    if (s->jump_on && s->has_disturbance && s->has_previous) return s->disturbance_previous;
    return s->disturbance;
}

int64_t fbmpc_presolve_estimate(fbmpc_presolve_state *s) {
    const int64_t nq = s->nq, nx = s->nx;
    if (!all_finite(s->measured, nx)) return FBMPC_PRESOLVE_NOT_FINITE;
    if (s->has_previous && !s->passthrough)
        fbmpc_estimate(nx, s->gain_a, s->gain_b, s->previous, s->measured, s->estimate);
    else
        for (int64_t k = 0; k < nx; ++k) s->estimate[k] = s->measured[k];
    for (int64_t k = 0; k < nx; ++k) s->plan_state[k] = s->estimate[k];
    if (!s->observer_on) return FBMPC_PRESOLVE_OK;
    double *d = s->disturbance;
    if (!s->has_disturbance || !s->has_previous) {
        /* an episode's start: d̂ = 0, the jump detector's filters not started */
        for (int64_t k = 0; k < s->observer_size; ++k) d[k] = 0.0;
    } else {
        const double *d_previous = s->disturbance_previous;
        for (int64_t k = nq; k < s->observer_size; ++k) d[k] = d_previous[k];
        /* the command acting at the middle of [t − dt, t) was sent δ earlier */
        const double *acting = acting_at(s, s->t - 0.5 * s->dt - s->delay + 1e-9);
        const double step = s->dt - s->observer_period;
        if (acting == NULL || !(-1e-9 <= step && step <= 1e-9)) {
            /* the command that acted is not known yet, or the interval is not the model's
             * step: d̂ unchanged */
            for (int64_t k = 0; k < nq; ++k) d[k] = d_previous[k];
        } else {
            const double *torque = s->torque_in_state ? s->previous + 2 * nq : acting;
            for (int64_t k = 0; k < nx; ++k) s->residual_x[k] = s->previous[k];
            for (int64_t k = 0; k < nq; ++k) s->residual_torque[k] = torque[k];
            s->residual_contact[0] = s->contact_previous;
            for (int64_t k = 0; k < nq; ++k) s->residual_dq[k] = s->estimate[nq + k];
            for (int64_t k = 0; k < nq; ++k) s->residual_disturbance[k] = d_previous[k];
            s->residual(s->residual_arg, s->residual_res, s->residual_iw, s->residual_w, 0);
            const double *r = s->residual_out;
            double gain = s->observer_gain, rr = 0.0;
            for (int64_t k = 0; k < nq; ++k) rr += r[k] * r[k];
            if (s->jump_on && isfinite(rr)) gain = fbmpc_jump_gain(s, s->t, r, d + nq);
            fbmpc_observe(nq, gain, s->observer_limit, d_previous, r, d);
        }
    }
    if (s->torque_in_state) { /* the torque that acts is τ̂ + d̂ */
        const double *dp = plan_disturbance(s);
        for (int64_t k = 0; k < nq; ++k) s->plan_state[2 * nq + k] = s->estimate[2 * nq + k] + dp[k];
    }
    return FBMPC_PRESOLVE_OK;
}

int64_t fbmpc_presolve_predict(fbmpc_presolve_state *s) {
    const int64_t nq = s->nq, nx = s->nx;
    if (!s->predictor_on) return FBMPC_PRESOLVE_OK;
    const in_flight sent = sent_in_flight(s);
    /* the last command sent by the middle of sub-step j acts during it */
    const double *active = NULL;
    const double *dp = s->observer_on ? plan_disturbance(s) : NULL;
    int64_t next = 0;
    for (int64_t j = 0; j < s->substeps; ++j) {
        const double t_j = s->t + s->substep_offsets[j];
        while (next < sent.count && sent.times[next] <= t_j) {
            active = sent.commands + next * nq;
            ++next;
        }
        if (active == NULL) {
            if (s->gravity == NULL) return FBMPC_PRESOLVE_NEEDS_GRAVITY;
            active = s->gravity;
        }
        double *row = s->predictor_torques + j * nq;
        if (s->observer_on)
            for (int64_t k = 0; k < nq; ++k) row[k] = active[k] + dp[k];
        else
            for (int64_t k = 0; k < nq; ++k) row[k] = active[k];
    }
    for (int64_t k = 0; k < nx; ++k) s->predictor_x[k] = s->plan_state[k];
    s->predictor_contact[0] = s->contact_now;
    s->predictor(s->predictor_arg, s->predictor_res, s->predictor_iw, s->predictor_w, 0);
    if (!all_finite(s->predictor_out, nx)) return FBMPC_PRESOLVE_OK;  /* plan from the estimate */
    /* (q, dq) predicted; the sensed τ̂ or λ̂ stays the feedback (mpc._DelayPredictor) */
    for (int64_t k = 0; k < 2 * nq; ++k) s->plan_state[k] = s->predictor_out[k];
    return FBMPC_PRESOLVE_OK;
}

int64_t fbmpc_presolve(fbmpc_presolve_state *s) {
    const int64_t status = fbmpc_presolve_estimate(s);
    if (status != FBMPC_PRESOLVE_OK) return status;
    return fbmpc_presolve_predict(s);
}

/* The command to send from the command rule's torque u (nq,) N·m: u − d̂ (the plan's torque is
 * what acts: command + d̂) if subtract_disturbance, clipped to ±torque_limits as numpy's
 * maximum then minimum do, into command; with record, appended at time t to the commands in
 * flight. */
void fbmpc_presolve_send(fbmpc_presolve_state *s, double t, const char *u, int64_t stride,
                         int64_t subtract_disturbance, int64_t record) {
    const int64_t nq = s->nq;
    for (int64_t k = 0; k < nq; ++k) {
        double v = *(const double *)(u + k * stride);
        if (subtract_disturbance) v = v - s->disturbance[k];
        const double lo = -s->torque_limits[k], hi = s->torque_limits[k];
        /* a NaN passes, as through numpy's maximum then minimum */
        v = v < lo ? lo : v;
        v = v > hi ? hi : v;
        s->command[k] = v;
    }
    if (record && s->sent_window != NULL)
        fbmpc_sent_append(s->sent_times_base, s->sent_commands_base, s->sent_window,
                          s->sent_capacity, s->sent_rows, nq, t, s->command);
}

/* The n float64 of a 1-D buffer (strided or not) into out; -1 with a TypeError otherwise. */
static int read_vector(PyObject *obj, double *out, int64_t n, const char *name) {
    Py_buffer view;
    if (fbmpc_float64_vector(obj, n, name, &view) != 0) return -1;
    const char *buf = view.buf;
    for (int64_t k = 0; k < n; ++k) out[k] = *(const double *)(buf + k * view.strides[0]);
    PyBuffer_Release(&view);
    return 0;
}

/* Python: step(state_address, t, measured, previous, dt, disturbance, contact_previous,
 * contact_now) -> the status of fbmpc_presolve. The step's inputs, copied into the state and
 * its buffers: the time t (s); the measurement x̂ (nx float64); the previous estimate (nx
 * float64) and dt (s) since it, or None and None at an episode's start; the previous observer
 * state (observer_size float64: d̂ first) or None; the contact flags (1.0 or 0.0) of [t − dt, t) and of t. The commands in
 * flight are those of the bound SentCommands. The GIL is released around the arithmetic, as
 * ctypes does. */
static PyObject *py_step(PyObject *module, PyObject *const *args, Py_ssize_t nargs) {
    (void)module;
    if (fbmpc_check_nargs("step", nargs, 8) != 0) return NULL;
    fbmpc_presolve_state *s = fbmpc_address(args[0], "the pre-solve state");
    if (s == NULL) return NULL;
    s->t = PyFloat_AsDouble(args[1]);
    if (read_vector(args[2], s->measured, s->nx, "presolve step: measured") != 0) return NULL;
    s->has_previous = args[3] != Py_None;
    if (s->has_previous) {
        if (read_vector(args[3], s->previous, s->nx, "presolve step: previous") != 0) return NULL;
        s->dt = PyFloat_AsDouble(args[4]);
    }
    if (s->observer_on) {
        s->has_disturbance = s->has_previous && args[5] != Py_None;
        if (s->has_disturbance) {
            if (read_vector(args[5], s->disturbance_previous, s->observer_size,
                            "presolve step: disturbance") != 0)
                return NULL;
            s->contact_previous = PyFloat_AsDouble(args[6]);
        }
    }
    if (s->predictor_on) s->contact_now = PyFloat_AsDouble(args[7]);
    if (PyErr_Occurred()) return NULL;
    int64_t status;
    Py_BEGIN_ALLOW_THREADS
    status = fbmpc_presolve(s);
    Py_END_ALLOW_THREADS
    return PyLong_FromLongLong(status);
}

/* Python: send(state_address, t, u, subtract_disturbance, record) -> None: fbmpc_presolve_send
 * with the command rule's torque u (nq float64, any 1-D buffer). */
static PyObject *py_send(PyObject *module, PyObject *const *args, Py_ssize_t nargs) {
    (void)module;
    if (fbmpc_check_nargs("send", nargs, 5) != 0) return NULL;
    fbmpc_presolve_state *s = fbmpc_address(args[0], "the pre-solve state");
    if (s == NULL) return NULL;
    const double t = PyFloat_AsDouble(args[1]);
    const int subtract = PyObject_IsTrue(args[3]), record = PyObject_IsTrue(args[4]);
    if (PyErr_Occurred()) return NULL;
    Py_buffer view;
    if (fbmpc_float64_vector(args[2], s->nq, "send: the torque", &view) != 0) return NULL;
    fbmpc_presolve_send(s, t, view.buf, view.strides[0], subtract, record);
    PyBuffer_Release(&view);
    Py_RETURN_NONE;
}

static PyMethodDef presolve_methods[] = {
    {"step", (PyCFunction)(void (*)(void))py_step, METH_FASTCALL,
     "One pre-solve step (see fbmpc_presolve in _presolve.c): its status."},
    {"send", (PyCFunction)(void (*)(void))py_send, METH_FASTCALL,
     "The command to send (see fbmpc_presolve_send in _presolve.c), into the state's buffer."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef presolve_module = {
    PyModuleDef_HEAD_INIT, "_presolve",
    "The MPC agents' pre-solve stage in C (fbmpc_gym.agents.presolve calls it).",
    -1, presolve_methods,
};

PyMODINIT_FUNC PyInit__presolve(void) { return PyModule_Create(&presolve_module); }
