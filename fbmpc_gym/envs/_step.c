/* The plant loop of one env step (the one implementation; tests/plant_oracle.py keeps a
 * Python oracle of it that the tests compare bit for bit):
 *
 *   fbmpc_plant_run_period  one control period: Eq. 31 and 33, delays, F/T conversion, mj_step;
 *   fbmpc_plant_observe     the flat observation (Eq. 30, 32, averaging);
 *   fbmpc_plant_force       the F/T reading as the table's force on the tool;
 *   fbmpc_truth_eval        the ground-truth numbers of the info dict, checks and reward terms;
 *   fbmpc_tip_force         the contact force on the tool tip (from MuJoCo's contacts);
 *   fbmpc_env_step          one env step: the action checked and clipped, then the three above
 *                           (called from Python as the module function env_step).
 *
 * Built by setuptools as the extension module fbmpc_gym.envs._step when the package is
 * installed (setup.py: -O2 -fno-fast-math -ffp-contract=off, so no reassociation and no fused
 * multiply-add: each expression is evaluated as written, in IEEE double, as the oracle does).
 * plant.py loads the same file with ctypes for the set-up calls; the env step, once
 * per control period, is also the module's one Python function (env_step below), which takes
 * the action array and the reference row as Python objects: no ctypes argument conversion and
 * no copy of the action per step.
 *
 * MuJoCo is reached through function pointers taken from the libmujoco the Python bindings
 * loaded (no link step: the library must be the very one that owns the mjModel/mjData), and
 * mjData's buffers through pointers of numpy views of them. The headers of the mujoco wheel
 * give the layouts of mjData and mjContact (ncon, contact, efc_address, frame): they are
 * those of the loaded library only if the versions match, which perturbations.c_functions
 * checks (fbmpc_mujoco_header_version) before anything runs.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <math.h>
#include <setjmp.h>
#include <stddef.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>

#include <mujoco/mujoco.h>

#include "_layout.h"
#include "_pyargs.h"

typedef void (*mj_fn)(const mjModel *model, mjData *data);
typedef void (*mj_error_fn)(const char *message);
typedef void (*mj_contact_force_fn)(const mjModel *model, const mjData *data, int id,
                                    mjtNum result[6]);

/* The mjVERSION_HEADER this file was compiled with (the layouts it assumes). */
int64_t fbmpc_mujoco_header_version(void) { return mjVERSION_HEADER; }

/* The struct layouts, declared once (_layout.h). The scalar fields named like a plant parameter
 * (perturbations.PLANT_PARAMETERS) are filled from the config of that name. Arrays are
 * C-contiguous float64 (int64 for need_force, obs_kind, obs_index); histories are rings of
 * `ring` rows. */
#define FBMPC_PLANT_FIELDS(X)                                                                   \
    X(mj_fn, p, mj_step)                                                                        \
    X(mj_fn, p, mj_kinematics)                                                                  \
    X(mj_error_fn *, p, user_error)     /* &mju_user_error of that libmujoco */                \
    X(const mjModel *, p, model)                                                                \
    X(mjData *, p, data)                                                                        \
    X(double *, p, qpos)                /* (nq,) views into mjData */                           \
    X(double *, p, qvel)                                                                        \
    X(double *, p, ctrl)                                                                        \
    X(const double *, p, ft_sens)       /* (3,) F/T force in the sensor frame, N */             \
    X(const double *, p, ft_xmat)       /* (9,) sensor site rotation, row-major */              \
    X(const double *, p, tool_weight)   /* (3,) -m_tool * g, N */                               \
    X(const double *, p, lim)           /* (nq,) torque limits, N m */                          \
    X(const double *, p, a)             /* (nq,) actuation gains */                             \
    X(const double *, p, tau_init)      /* (nq,) gravity compensation of the initial state */   \
    X(const int64_t *, p, need_force)   /* (cpp,) whether the force sample of c % cpp is used */\
    X(double *, p, q_hist)              /* (ring, nq) */                                        \
    X(double *, p, dq_hist)             /* (ring, nq) */                                        \
    X(double *, p, tau_hist)            /* (ring, nq) */                                        \
    X(double *, p, force_hist)          /* (ring, 3) */                                         \
    X(double *, p, taum_hist)           /* (ring, nq), indexed by PID tick */                   \
    X(double *, p, cmd_hist)            /* (cmd_ring, nq), indexed by control period */         \
    X(double *, p, integral)            /* (nq,) */                                             \
    X(double *, p, err_prev)            /* (nq,) */                                             \
    X(const double *, p, noise_dq_act)  /* (rows, 2 nq): (nu_dq | b + nu_tau) */                \
    X(const double *, p, noise_tau)     /* (rows, nq) */                                        \
    X(const double *, p, obs_noise)     /* (rows, obs_width), zero off the measurements */      \
    X(const int64_t *, p, obs_kind)     /* (obs_width,) source: 0 q, 1 dq, 2 tau, 3 force, 4 extra */ \
    X(const int64_t *, p, obs_index)    /* (obs_width,) component in that source */             \
    X(double *, p, obs_extra)           /* the noise-free values (time, references) */          \
    X(double *, p, obs_out)             /* (obs_width,) the observation */                      \
    X(double *, p, xfrc)                /* mjData.xfrc_applied (nbody, 6) */                    \
    X(const double *, p, push_table)    /* (n_push, 9): body, first cycle, end cycle, wrench */ \
    X(const double *, p, ripple_phase)  /* (nq,) torque-ripple phases of the episode, rad */    \
    X(const double *, p, filter_coef)   /* (5,) F/T Butterworth b0 b1 b2 a1 a2 */               \
    X(double *, p, filter_state)        /* (3, 2) its transposed direct-form II state, N */     \
    X(const double *, p, slide_qpos)    /* &qpos of the compliant tip's slide joint */          \
    X(double *, p, slide_qfrc)          /* &qfrc_applied of its dof */                          \
    X(int64_t, i, noise_base)           /* instant of noise row 0 */                            \
    X(int64_t, i, n_push)                                                                       \
    X(int64_t, i, force_filter)         /* 1: the F/T reading goes through the Butterworth */   \
    X(int64_t, i, torque_sensor)        /* 1: scale and bias on the observed tau */             \
    X(int64_t, i, stiffness_jump)       /* 1: the foam stiffens past jump_depth */              \
    X(int64_t, i, nq)                                                                           \
    X(int64_t, i, cpp)                  /* cycles per control period */                         \
    X(int64_t, i, ring)                                                                         \
    X(int64_t, i, cmd_ring)                                                                     \
    X(int64_t, i, kinematics)                                                                   \
    X(int64_t, i, obs_width)                                                                    \
    X(int64_t, i, extra_width)          /* entries of obs_extra */                              \
    X(int64_t, i, measurement_delay)    /* max(sensing_delay, 1): tau and force, cycles */      \
    X(int64_t, i, sensing_delay)                                                                \
    X(int64_t, i, measurement_averaging)                                                        \
    X(int64_t, i, actuation_delay)                                                              \
    X(int64_t, i, torque_pid)                                                                   \
    X(int64_t, i, pid_period)                                                                   \
    X(double, d, sim_dt)                /* s */                                                 \
    X(double, d, ocp_delay)             /* s */                                                 \
    X(double, d, torque_noise_std)                                                              \
    X(double, d, static_friction)                                                               \
    X(double, d, viscous_friction)                                                              \
    X(double, d, pid_kp)                                                                        \
    X(double, d, pid_ki)                                                                        \
    X(double, d, pid_kd)                                                                        \
    X(double, d, torque_ripple_amplitude)      /* N m */                                        \
    X(double, d, torque_ripple_cycles_per_rad) /* ripple periods per rad of joint travel */     \
    X(double, d, torque_sensor_scale)                                                           \
    X(double, d, torque_sensor_bias)           /* N m */                                        \
    X(double, d, jump_depth)                   /* foam compression of the jump, m */            \
    X(double, d, jump_stiffness)               /* added stiffness past it, N/m */

#define FBMPC_TRUTH_FIELDS(X)                                                                   \
    X(const double *, p, site_pos)      /* (3,) world position of the contact site, m */        \
    X(const double *, p, qpos)          /* (nq_all,) all of mjData.qpos */                      \
    X(const double *, p, qvel)          /* (nv_all,) */                                         \
    X(const double *, p, jnt_lo)        /* (nq,) robot joint ranges, rad */                     \
    X(const double *, p, jnt_hi)                                                                \
    X(const char *, p, warn_number)     /* mjData.warning[0].number; warn_stride bytes apart */ \
    X(const double *, p, tangents)      /* (6,) the tilted table's tangent axes t1, t2 */       \
    X(const double *, p, inv_lim2)      /* (nq,) 1 / torque limit^2 */                          \
    X(const double *, p, inv_vel_lim)   /* (nq,) 1 / joint velocity limit, s/rad */             \
    X(double *, p, out)                 /* see fbmpc_truth_eval */                              \
    X(mj_contact_force_fn, p, contact_force) /* mj_contactForce of that libmujoco */           \
    X(int64_t, i, tip_geom)             /* the geom whose contact force is the ground truth */  \
    X(int64_t, i, nq)                                                                           \
    X(int64_t, i, nq_all)                                                                       \
    X(int64_t, i, nv_all)                                                                       \
    X(int64_t, i, warn_stride)                                                                  \
    X(int64_t, i, warn0)                                                                        \
    X(int64_t, i, warn1)                                                                        \
    X(int64_t, i, warn2)                                                                        \
    X(int64_t, i, warn_base)

typedef struct { FBMPC_PLANT_FIELDS(FBMPC_DECLARE_FIELD) } fbmpc_plant;
typedef struct { FBMPC_TRUTH_FIELDS(FBMPC_DECLARE_FIELD) } fbmpc_truth;

#define DESCRIBE_PLANT(type, kind, name) FBMPC_LAYOUT_ROW(fbmpc_plant, kind, name)
#define DESCRIBE_TRUTH(type, kind, name) FBMPC_LAYOUT_ROW(fbmpc_truth, kind, name)
static const fbmpc_field plant_layout[] = {
    FBMPC_PLANT_FIELDS(DESCRIBE_PLANT) FBMPC_LAYOUT_END(fbmpc_plant)};
static const fbmpc_field truth_layout[] = {
    FBMPC_TRUTH_FIELDS(DESCRIBE_TRUTH) FBMPC_LAYOUT_END(fbmpc_truth)};

const fbmpc_field *fbmpc_plant_layout(void) { return plant_layout; }
const fbmpc_field *fbmpc_truth_layout(void) { return truth_layout; }

/* Python's floor division and modulo (the cycle offsets may be negative). */
static inline int64_t floordiv(int64_t a, int64_t b) {
    int64_t q = a / b;
    return (a % b != 0 && ((a < 0) != (b < 0))) ? q - 1 : q;
}
static inline int64_t pymod(int64_t a, int64_t b) {
    int64_t r = a % b;
    return (r != 0 && ((r < 0) != (b < 0))) ? r + b : r;
}
static inline double clip(double u, double li) {
    return u > li ? li : (u < -li ? -li : u);
}

/* mju_error inside mj_step: MuJoCo's default handler prints and exits the process, and the
 * bindings' handler only guards calls made through the bindings. While the loop runs, its thread
 * traps the error instead (longjmp back to fbmpc_plant_run_period, which returns 1), so that
 * Python raises mujoco.FatalError as the Python loop does. Errors of other threads go to the
 * handler that was installed before (or MuJoCo's default behaviour). */
static _Thread_local jmp_buf *trap_jump = NULL;
static _Thread_local char trap_message[1024];
static mj_error_fn previous_handler = NULL;

static void trap_error(const char *message) {
    if (trap_jump != NULL) {
        snprintf(trap_message, sizeof trap_message, "%s", message);
        longjmp(*trap_jump, 1);
    }
    if (previous_handler != NULL) {
        previous_handler(message);
        return;
    }
    fprintf(stderr, "ERROR: %s\n", message);
    exit(EXIT_FAILURE);
}

/* The message of this thread's last trapped MuJoCo error. */
const char *fbmpc_plant_error(void) { return trap_message; }

static void run_period(const fbmpc_plant *p, int64_t c);

/* The external wrenches of cycle c into xfrc_applied: the rows of the pushed bodies are
 * zeroed, then every push whose window [first, end) holds c adds its wrench. */
static void apply_pushes(const fbmpc_plant *p, int64_t c) {
    for (int64_t k = 0; k < p->n_push; ++k) {
        double *w = p->xfrc + (int64_t)p->push_table[k * 9] * 6;
        for (int64_t j = 0; j < 6; ++j) w[j] = 0.0;
    }
    for (int64_t k = 0; k < p->n_push; ++k) {
        const double *row = p->push_table + k * 9;
        if (row[1] <= (double)c && (double)c < row[2]) {
            double *w = p->xfrc + (int64_t)row[0] * 6;
            for (int64_t j = 0; j < 6; ++j) w[j] += row[3 + j];
        }
    }
}

/* The contact force of the current mjData from the F/T sensor (no noise), N, world, into
 * out[3]. The sensor gives the force of the arm on the tool in the sensor frame; the table's
 * force on the tool is lambda = -R f - m_tool g (tool weight removed; while the tool
 * accelerates, its inertia m_tool a is included, as on a real sensor). */
void fbmpc_plant_force(const fbmpc_plant *p, double *out) {
    const double *f = p->ft_sens, *r = p->ft_xmat, *w = p->tool_weight;
    out[0] = -(r[0] * f[0] + r[1] * f[1] + r[2] * f[2]) + w[0];
    out[1] = -(r[3] * f[0] + r[4] * f[1] + r[5] * f[2]) + w[1];
    out[2] = -(r[6] * f[0] + r[7] * f[1] + r[8] * f[2]) + w[2];
}

/* One sample of the second-order Butterworth low-pass on each axis (transposed direct form
 * II; the coefficients come from the bilinear transform at the cycle rate). */
static void filter_force(const fbmpc_plant *p, const double *x, double *y) {
    const double *k = p->filter_coef;
    for (int64_t j = 0; j < 3; ++j) {
        double *z = p->filter_state + 2 * j;
        const double out = k[0] * x[j] + z[0];
        z[0] = k[1] * x[j] - k[3] * out + z[1];
        z[1] = k[2] * x[j] - k[4] * out;
        y[j] = out;
    }
}

/* One control period (run_period below) with MuJoCo errors trapped: 0, or 1 after an error
 * (message: fbmpc_plant_error; mjData is then in MuJoCo's post-error state). */
int64_t fbmpc_plant_run_period(const fbmpc_plant *p, int64_t c) {
    jmp_buf jump;
    mj_error_fn *volatile slot = p->user_error;
    if (*slot != trap_error) {
        previous_handler = *slot;
        *slot = trap_error;
    }
    if (setjmp(jump) != 0) {
        trap_jump = NULL;
        return 1;
    }
    trap_jump = &jump;
    run_period(p, c);
    trap_jump = NULL;
    return 0;
}

/* Simulate one control period from cycle `c`; the new command is already in cmd_hist.
 */
static void run_period(const fbmpc_plant *p, int64_t c) {
    const int64_t nq = p->nq, R = p->ring, period = p->pid_period;
    /* validated on the Python side as a whole number of cycles */
    const int64_t ocp_delay_cycles = llround(p->ocp_delay / p->sim_dt);
    for (int64_t k = 0; k < p->cpp; ++k, ++c) {
        if (pymod(c, period) == 0) {
            const int64_t jd = floordiv(c - ocp_delay_cycles, p->cpp);
            const double *td = jd >= 0 ? p->cmd_hist + pymod(jd, p->cmd_ring) * nq : p->tau_init;
            double *taum = p->taum_hist + pymod(floordiv(c, period), R) * nq;
            if (p->torque_pid) {
                const double *meas = p->tau_hist + pymod(c - p->measurement_delay, R) * nq;
                const double *nz = p->noise_tau + (c - p->noise_base) * nq;
                for (int64_t i = 0; i < nq; ++i) {
                    const double m = p->torque_noise_std > 0 ? meas[i] + nz[i] : meas[i];
                    const double e = m - td[i];
                    p->integral[i] += e;
                    const double u = td[i] - p->pid_kp * e - p->pid_ki * p->integral[i]
                                     - p->pid_kd * (e - p->err_prev[i]);
                    p->err_prev[i] = e;
                    taum[i] = clip(u, p->lim[i]);
                }
            } else {
                for (int64_t i = 0; i < nq; ++i) taum[i] = clip(td[i], p->lim[i]);
            }
        }
        const int64_t ke = floordiv(c - p->actuation_delay, period);
        const double *tm = ke >= 0 ? p->taum_hist + pymod(ke, R) * nq : p->tau_init;
        const double *dqs = p->dq_hist + pymod(c - p->sensing_delay, R) * nq;
        const double *nz = p->noise_dq_act + (c - p->noise_base) * 2 * nq;
        double *tau = p->tau_hist + pymod(c, R) * nq;
        const double *qc = p->q_hist + pymod(c, R) * nq;
        for (int64_t i = 0; i < nq; ++i) {
            const double v = dqs[i] + nz[i];
            double t = p->a[i] * tm[i] + nz[nq + i] - p->static_friction * tanh(10.0 * v)
                       - p->viscous_friction * v;
            if (p->torque_ripple_amplitude > 0)
                t += p->torque_ripple_amplitude
                     * sin(p->torque_ripple_cycles_per_rad * qc[i] + p->ripple_phase[i]);
            tau[i] = clip(t, p->lim[i]);
            p->ctrl[i] = tau[i];
        }
        if (p->n_push) apply_pushes(p, c);
        if (p->stiffness_jump) {
            /* the tip slides towards the tool (negative qpos) as the foam compresses */
            const double over = -*p->slide_qpos - p->jump_depth;
            *p->slide_qfrc = over > 0 ? p->jump_stiffness * over : 0.0;
        }
        p->mj_step(p->model, p->data);
        if (p->force_filter) {
            double raw[3];
            fbmpc_plant_force(p, raw);
            filter_force(p, raw, p->force_hist + pymod(c, R) * 3);
        } else if (p->need_force[pymod(c, p->cpp)]) {
            fbmpc_plant_force(p, p->force_hist + pymod(c, R) * 3);
        }
        double *q = p->q_hist + pymod(c + 1, R) * nq, *dq = p->dq_hist + pymod(c + 1, R) * nq;
        for (int64_t i = 0; i < nq; ++i) {
            q[i] = p->qpos[i];
            dq[i] = p->qvel[i];
        }
    }
    if (p->kinematics) p->mj_kinematics(p->model, p->data);
}

/* The observation at instant T into obs_out. */
void fbmpc_plant_observe(const fbmpc_plant *p, int64_t T) {
    const int64_t W = p->obs_width, R = p->ring, nq = p->nq, navg = p->measurement_averaging;
    const int64_t delay[4] = {p->sensing_delay, p->sensing_delay, p->measurement_delay,
                               p->measurement_delay};
    const int64_t width[4] = {nq, nq, nq, 3};
    const double *hist[4] = {p->q_hist, p->dq_hist, p->tau_hist, p->force_hist};
    /* the torque sensor's scale and bias act on each tau sample (before noise and averaging) */
    const double scale = p->torque_sensor_scale, bias = p->torque_sensor_bias;
    const int64_t sensed = p->torque_sensor ? 2 : -1;
    if (navg == 1) {
        /* The delayed sample plus the noise of this instant; the noise row (zero there) is
         * added to the noise-free entries too, as numpy adds the whole row. */
        const double *noise = p->obs_noise + (T - p->noise_base) * W;
        for (int64_t j = 0; j < W; ++j) {
            const int64_t k = p->obs_kind[j], i = p->obs_index[j];
            double v = k == 4 ? p->obs_extra[i]
                              : hist[k][pymod(T - delay[k], R) * width[k] + i];
            if (k == sensed) v = scale * v + bias;
            p->obs_out[j] = v + noise[j];
        }
        return;
    }
    /* Mean of the last navg samples: (((0 + x_T) + x_T-1) + ...) + (sum of the navg noise
     * rows, oldest first), divided by navg. Noise rows start at
     * instant 1 - navg (reset), so all navg rows exist from the first observation on. */
    const double *noise = p->obs_noise + (T - p->noise_base - navg + 1) * W;
    for (int64_t j = 0; j < W; ++j) {
        const int64_t k = p->obs_kind[j], i = p->obs_index[j];
        if (k == 4) {
            p->obs_out[j] = p->obs_extra[i];
            continue;
        }
        double acc = 0.0;
        for (int64_t s = 0; s < navg; ++s) {
            const double v = hist[k][pymod(T - s - delay[k], R) * width[k] + i];
            acc += k == sensed ? scale * v + bias : v;
        }
        double nz = noise[j];
        for (int64_t r = 1; r < navg; ++r) nz += noise[r * W + j];
        acc += nz;
        p->obs_out[j] = acc / (double)navg;
    }
}


/* The force of everything touching geom `tip` on it, N, world, into out[3], summed over the
 * contacts of `data` that involve it and are in the constraint set (efc_address >= 0). Each
 * contact's force (mj_contactForce: normal, then the two tangential components of condim >= 3)
 * acts on geom[1]; it goes to world through the rows of the contact frame. That product is
 * fma(f2, r2j, fma(f1, r1j, f0 * r0j)), the order and rounding of numpy's `f @ frame` on an
 * FMA machine (OpenBLAS's gemv), with which the golden trajectories were recorded. */
void fbmpc_tip_force(mj_contact_force_fn contact_force, const mjModel *m, const mjData *d,
                     int64_t tip, double *out) {
    out[0] = out[1] = out[2] = 0.0;
    for (int i = 0; i < d->ncon; ++i) {
        const mjContact *con = d->contact + i;
        const int64_t g1 = con->geom[0], g2 = con->geom[1];
        if ((g1 != tip && g2 != tip) || con->efc_address < 0) continue;
        mjtNum f[6];
        contact_force(m, d, i, f);
        const mjtNum *r = con->frame;
        for (int j = 0; j < 3; ++j) {
            const double w = con->dim >= 3 ? fma(f[2], r[6 + j], fma(f[1], r[3 + j], f[0] * r[j]))
                                           : f[0] * r[j];
            /* the force of geom1 on geom2: on the tip as is when the tip is geom2 */
            out[j] = g2 == tip ? out[j] + w : out[j] - w;
        }
    }
}

static inline int64_t warning(const fbmpc_truth *t, int64_t i) {
    return *(const int32_t *)(t->warn_number + i * t->warn_stride);
}

/* The ground truth at instant T (the plant's cycle) with reference position (rx, ry, rz): out
 * holds the contact force on the tip, its position, tangential error, applied and desired
 * torque, the reward terms and the joint velocity ratios. Returns 1 for a non-finite state or
 * a new instability warning, 2 for a joint out of its range, else 0.
 * The reward terms are those of PolishingEnv.step without their weights. */
int64_t fbmpc_truth_eval(const fbmpc_truth *t, const fbmpc_plant *p, int64_t T,
                         double rx, double ry, double rz) {
    const int64_t nq = t->nq;
    double *out = t->out;
    fbmpc_tip_force(t->contact_force, p->model, p->data, t->tip_geom, out);
    const double px = t->site_pos[0], py = t->site_pos[1], pz = t->site_pos[2];
    out[3] = px;
    out[4] = py;
    out[5] = pz;
    const double ex = px - rx, ey = py - ry, ez = pz - rz;
    const double *t1 = t->tangents, *t2 = t->tangents + 3;
    const double e1 = t1[0] * ex + t1[1] * ey + t1[2] * ez;
    const double e2 = t2[0] * ex + t2[1] * ey + t2[2] * ez;
    out[6] = e1;
    out[7] = e2;
    const double *tau = p->tau_hist + pymod(T - 1, p->ring) * nq;
    const double *tau_d = p->cmd_hist + pymod(floordiv(T, p->cpp) - 1, p->cmd_ring) * nq;
    double acc = 0.0;
    for (int64_t i = 0; i < nq; ++i) {
        out[8 + i] = tau[i];
        out[8 + nq + i] = tau_d[i];
        acc += tau_d[i] * tau_d[i] * t->inv_lim2[i];
    }
    /* The reward terms without their weights (env attributes, applied in Python). */
    out[8 + 2 * nq] = sqrt(e1 * e1 + e2 * e2);
    out[9 + 2 * nq] = acc;
    for (int64_t i = 0; i < nq; ++i) out[10 + 2 * nq + i] = fabs(t->qvel[i]) * t->inv_vel_lim[i];
    /* whether the sums of qpos and of qvel (sequential, from 0) are finite */
    double sq = 0.0, sv = 0.0;
    for (int64_t i = 0; i < t->nq_all; ++i) sq += t->qpos[i];
    for (int64_t i = 0; i < t->nv_all; ++i) sv += t->qvel[i];
    const int64_t warnings = warning(t, t->warn0) + warning(t, t->warn1) + warning(t, t->warn2);
    if (warnings != t->warn_base || !(isfinite(sq) && isfinite(sv))) return 1;
    for (int64_t i = 0; i < nq; ++i)
        if (t->qpos[i] < t->jnt_lo[i] || t->qpos[i] > t->jnt_hi[i]) return 2;
    return 0;
}

/* One env step from instant c: the action (nq,) N m, element i at byte offset i * stride, is
 * checked and clipped to the torque limits into cmd_hist, the control period runs, and the
 * ground truth and the observation are evaluated at the new instant c + cpp. reference[6] is
 * the row of the new instant (time, p_ref x y z, force_ref, phase): its first extra_width values
 * become the observation's noise-free values, its p_ref the ground truth's. Returns -1 - i if
 * action[i] is not finite (nothing is changed), else clipped + 256 * status + 65536 * error:
 * the number of clipped components, the status of fbmpc_truth_eval and 1 if MuJoCo raised an
 * error in the period (message: fbmpc_plant_error; then neither truth nor observation is
 * evaluated, and the status is 0). */
static int64_t fbmpc_env_step(const fbmpc_truth *t, const fbmpc_plant *p, int64_t c,
                              const char *action, int64_t stride, const double *reference) {
    const int64_t nq = p->nq;
    for (int64_t i = 0; i < nq; ++i)
        if (!isfinite(*(const double *)(action + i * stride))) return -1 - i;
    double *cmd = p->cmd_hist + pymod(floordiv(c, p->cpp), p->cmd_ring) * nq;
    int64_t clipped = 0;
    for (int64_t i = 0; i < nq; ++i) {
        const double a = *(const double *)(action + i * stride);
        cmd[i] = clip(a, p->lim[i]);
        clipped += cmd[i] != a;
    }
    if (fbmpc_plant_run_period(p, c)) return clipped + 65536;
    const int64_t status = fbmpc_truth_eval(t, p, c + p->cpp, reference[1], reference[2],
                                            reference[3]);
    for (int64_t i = 0; i < p->extra_width && i < 6; ++i) p->obs_extra[i] = reference[i];
    fbmpc_plant_observe(p, c + p->cpp);
    return clipped + 256 * status;
}

/* Python: env_step(truth_address, plant_address, c, action, time, rx, ry, rz, force_ref, phase)
 * -> code. action: any buffer of nq float64 (a 1-D numpy array, strided or not); else TypeError.
 * The code is that of fbmpc_env_step: -1 - i for a non-finite action[i], else
 * clipped + 256 * status + 65536 * mujoco_error. The GIL is released around the period, as
 * ctypes does. */
static PyObject *py_env_step(PyObject *module, PyObject *const *args, Py_ssize_t nargs) {
    (void)module;
    if (fbmpc_check_nargs("env_step", nargs, 10) != 0) return NULL;
    const fbmpc_truth *t = fbmpc_address(args[0], "env_step: the truth");
    if (t == NULL) return NULL;
    const fbmpc_plant *p = fbmpc_address(args[1], "env_step: the plant");
    if (p == NULL) return NULL;
    const int64_t c = PyLong_AsLongLong(args[2]);
    double reference[6];
    for (int k = 0; k < 6; ++k) reference[k] = PyFloat_AsDouble(args[4 + k]);
    if (PyErr_Occurred()) return NULL;
    Py_buffer view;
    if (fbmpc_float64_vector(args[3], p->nq, "env_step: the action", &view) != 0) return NULL;
    int64_t code;
    Py_BEGIN_ALLOW_THREADS
    code = fbmpc_env_step(t, p, c, (const char *)view.buf, (int64_t)view.strides[0], reference);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&view);
    return PyLong_FromLongLong(code);
}

static PyMethodDef step_methods[] = {
    {"env_step", (PyCFunction)(void (*)(void))py_env_step, METH_FASTCALL,
     "One env step (see fbmpc_env_step in _step.c): the packed code."},
    {NULL, NULL, 0, NULL}};

/* The extension module: the set-up calls go through ctypes, the env step through env_step. */
static struct PyModuleDef step_module = {
    PyModuleDef_HEAD_INIT, "_step",
    "The env's plant loop in C (fbmpc_gym.envs.perturbations calls it).", -1,
    step_methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__step(void) { return PyModule_Create(&step_module); }
