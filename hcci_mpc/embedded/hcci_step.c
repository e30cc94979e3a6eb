/* hcci_step.c: the linear MPC of the HCCI engine as one C99 function (the controller contract of
 * hcci_mpc.control.contract, written once here for firmware and for the bench's one-call step).
 *
 *   hcci_init(ws)                         once: zero the workspace (counters, warm starts, estimator);
 *   hcci_step(ws, z, u_prev, R, u, info)  once per engine cycle: u(k) from z(k), u(k-1), r(k+1..k+Ny).
 *
 * Inside one step: the input check; the measurement gate and the output-disturbance observer (generated
 * `observer`, or the gate's model prediction `elm_f` without it); the condensed QP of the cycle (hcci_qp.c's
 * loops over the model's generated linearization `elm_lin`); the linked QP solver on it (hcci_qp_solver.h: DAQP
 * or the dual gradient method, within its iteration cap), warm-started from the previous cycle's
 * shifted multipliers; the verification of the candidate against the QP's rows and the hard increment and input
 * bounds (hcci_qp.c); the soft re-solve of a failed hard cycle; the hold; the clipped move. Nothing is allocated by the
 * step (the solver's scratch lives in the workspace), no file I/O, no printf; one workspace per controller.
 *
 * Sizes and constants come from hcci_step_config.h, written for one model and configuration by
 * hcci_mpc.embedded.build. Units: bar, deg, mg/cycle, bar/deg (as in the Python package).
 */
#include <math.h>
#include <stddef.h>
#include <string.h>

#include "hcci_internal.h"
#include "hcci_qp_solver.h"

/* ------------------------------------------------------------------ generated functions (CasADi: the model only) */
HCCI_GEN(elm_f);
#if HCCI_OFFSET
HCCI_GEN(observer);
#endif

size_t hcci_workspace_size(void) { return sizeof(hcci_workspace); }
size_t hcci_info_size(void) { return sizeof(hcci_info); }
unsigned long hcci_checksum(void) { return HCCI_CHECKSUM; }

static const hcci_real U_MIN[HCCI_NU] = HCCI_U_MIN, U_MAX[HCCI_NU] = HCCI_U_MAX;
static const hcci_real U_LO[HCCI_NU] = HCCI_U_LO, U_HI[HCCI_NU] = HCCI_U_HI;
static const hcci_real Y_MIN[HCCI_P] = HCCI_Y_MIN, Y_MAX[HCCI_P] = HCCI_Y_MAX;
static const hcci_real Z_LO[HCCI_NZ] = HCCI_Z_LO, Z_HI[HCCI_NZ] = HCCI_Z_HI;

void hcci_init(hcci_workspace* ws) {
  memset(ws, 0, sizeof *ws);
  ws->checksum = HCCI_CHECKSUM;
  ws->qp_budget.max_iter = HCCI_QP_MAX_ITER;
  ws->verify_tol = HCCI_QP_SOLVER.tolerance(&ws->qp_budget);
#if HCCI_SQP
  ws->max_iter = HCCI_SQP_MAX_ITER, ws->change_max_iter = HCCI_SQP_CHANGE_MAX_ITER;
#endif
}

const char* hcci_qp_solver_name(void) { return HCCI_QP_SOLVER.name; }

int hcci_set_qp_budget(hcci_workspace* ws, int max_iter, int fixed) {
  hcci_qp_budget b;
  b.max_iter = max_iter, b.fixed = fixed != 0;
  if (ws == NULL || ws->checksum != HCCI_CHECKSUM || !HCCI_QP_SOLVER.budget_ok(&b)) return -1;
  ws->qp_budget = b;
  ws->verify_tol = HCCI_QP_SOLVER.tolerance(&b);
  return 0;
}

long hcci_counter(const hcci_workspace* ws, int i) { return (i >= 0 && i < HCCI_N_COUNTERS) ? ws->counters[i] : -1; }
size_t hcci_arena_peak_bytes(const hcci_workspace* ws) { return ws->qp_mem.peak; }
size_t hcci_arena_bytes(void) { return HCCI_ARENA_BYTES; }

/* ------------------------------------------------------------------ the cycle */
static int inputs_ok(const hcci_real* z, const hcci_real* u_prev, const hcci_real* R) {
  int i;
  for (i = 0; i < HCCI_NZ; ++i)
    if (!isfinite(z[i])) return 0;
  for (i = 0; i < HCCI_NU; ++i)
    if (!(u_prev[i] >= U_LO[i] && u_prev[i] <= U_HI[i])) return 0;
  for (i = 0; i < HCCI_N_Y * HCCI_P; ++i)
    if (!(R[i] >= Y_MIN[i % HCCI_P] && R[i] <= Y_MAX[i % HCCI_P])) return 0;
  return 1;
}

static int plausible(const hcci_real* z) {
  int i;
  for (i = 0; i < HCCI_NZ; ++i)
    if (!(z[i] >= Z_LO[i] && z[i] <= Z_HI[i])) return 0;
  return 1;
}

#if !HCCI_OFFSET
static void model_step(hcci_workspace* ws, const hcci_real* x, const hcci_real* u, hcci_real* out) {
  const casadi_real* arg[HCCI_SZ_ARG] = {x, u};
  casadi_real* res[HCCI_SZ_RES] = {out};
  elm_f(arg, res, ws->iw, ws->w, 0);
}
#endif

/* The state the QP is built at (the gate and the observer); returns 0 when there is none yet (hold). */
static int estimate(hcci_workspace* ws, const hcci_real* z, const hcci_real* u_prev, int* verdict) {
  hcci_real x_new[HCCI_NZ], d_new[HCCI_NZ], v_new[HCCI_NZ], m_new[HCCI_NZ], pl = 0, acc = 0;
  int ok = plausible(z);
  *verdict = ok ? HCCI_MEASURED : HCCI_IMPLAUSIBLE;
#if HCCI_OFFSET
  if (!ws->started) {
    if (!ok) return 0;
    memcpy(ws->x_hat, z, sizeof ws->x_hat);
    ws->started = 1;
    ws->n_taken = 1;
    return 1;
  }
  {
    hcci_real forced = (hcci_real)((ws->n_taken < HCCI_WARMUP || ws->in_row >= HCCI_MAX_IN_ROW) ? 1 : 0);
    const casadi_real* arg[HCCI_SZ_ARG] = {z, u_prev, ws->x_hat, ws->d_hat, ws->var, &forced};
    casadi_real* res[HCCI_SZ_RES] = {x_new, d_new, v_new, m_new, &pl, &acc};
    observer(arg, res, ws->iw, ws->w, 0);
  }
  memcpy(ws->x_hat, x_new, sizeof x_new);
  memcpy(ws->d_hat, d_new, sizeof d_new);
  memcpy(ws->var, v_new, sizeof v_new);
  memcpy(ws->margin, m_new, sizeof m_new);
  if (acc == (hcci_real)1) {
    ws->in_row = 0;
    ws->n_taken += 1;
    *verdict = HCCI_MEASURED;
  } else if (pl == (hcci_real)1) {
    ws->in_row += 1;
    *verdict = HCCI_INNOVATION;
  } else {
    *verdict = HCCI_IMPLAUSIBLE;
  }
  return 1;
#else
  (void)x_new, (void)d_new, (void)v_new, (void)m_new, (void)pl, (void)acc;
  if (ok) {
    memcpy(ws->x_last, z, sizeof ws->x_last);
    ws->started = 1;
    return 1;
  }
  if (!ws->started) return 0;
  model_step(ws, ws->x_last, u_prev, x_new);
  memcpy(ws->x_last, x_new, sizeof x_new);
  return 1;
#endif
}

static const hcci_real* build_state(const hcci_workspace* ws) {
#if HCCI_OFFSET
  return ws->x_hat;
#else
  return ws->x_last;
#endif
}

#if HCCI_RTI
/* The RTI's linearization for this cycle (rti.RTIPlan, measurement embedding): along the previous plan (its
 * moves from its u(k-1), the input applied since first, shifted one stage) from the state x, or at x with u(k-1)
 * held on the first cycle (the free response, its sensitivities to the state and to the moves). */
static void rti_linearize(hcci_workspace* ws, const hcci_real* x, const hcci_real* u_prev) {
  int i, j, a, stage;
  if (ws->plan_valid) {
    for (i = 0; i < HCCI_N_Y; ++i) {
      stage = i + 1 < HCCI_N_Y ? i + 1 : HCCI_N_Y - 1; /* shifted: stage i is the plan's stage i + 1, the last held */
      for (a = 0; a < HCCI_NU; ++a) {
        hcci_real v = ws->last_u_prev[a];
        if (stage == 0) {
          v = u_prev[a];
        } else {
          for (j = 0; j <= (stage < HCCI_N_U - 1 ? stage : HCCI_N_U - 1); ++j) v += ws->last_du[j * HCCI_NU + a];
        }
        ws->U_bar[i * HCCI_NU + a] = v;
      }
    }
  } else {
    if (ws->lin_u_valid && memcmp(ws->lin_u, u_prev, sizeof ws->lin_u) == 0) return;
    for (i = 0; i < HCCI_N_Y; ++i) memcpy(ws->U_bar + i * HCCI_NU, u_prev, HCCI_NU * sizeof(hcci_real));
    memcpy(ws->lin_u, u_prev, sizeof ws->lin_u);
    ws->lin_u_valid = 1;
  }
  memcpy(ws->x_bar0, x, sizeof ws->x_bar0);
  hcci_predict_ltv(ws, ws->x_bar0, ws->U_bar, u_prev);
}

/* After a step: the plan kept (u(k-1) and the applied moves; zero moves after a hold). */
static void rti_keep_plan(hcci_workspace* ws, const hcci_real* u_prev, const hcci_info* info) {
  memcpy(ws->last_u_prev, u_prev, sizeof ws->last_u_prev);
  if (info->fallback == HCCI_FALLBACK_HOLD)
    memset(ws->last_du, 0, sizeof ws->last_du);
  else
    memcpy(ws->last_du, info->du, sizeof ws->last_du);
  ws->plan_valid = 1;
}
#endif

#if !HCCI_SQP
/* The free response at the state x: the RTI's from its linearization (one matrix-vector product), the paper's
 * by linearizing at (x, u(k-1)). */
static void predict(hcci_workspace* ws, const hcci_real* x, const hcci_real* u_prev) {
#if HCCI_RTI
  int r, c;
  (void)u_prev;
  for (r = 0; r < HCCI_NFREE; ++r) {
    hcci_real v = ws->free0[r];
    for (c = 0; c < HCCI_NZ; ++c) v += ws->PhiS[r * HCCI_NZ + c] * (x[c] - ws->x_bar0[c]);
    ws->free[r] = v;
  }
#else
  hcci_predict_lti(ws, x, u_prev);
#endif
}
#endif

static void build_qp(hcci_workspace* ws, int soft, const hcci_real* u_prev, const hcci_real* R) {
#if HCCI_OFFSET
  hcci_qp_matrices(ws, soft);
  hcci_qp_vectors(ws, soft, u_prev, R, ws->d_hat, HCCI_BACKOFF ? ws->margin : NULL);
#else
  hcci_qp_matrices(ws, soft);
  hcci_qp_vectors(ws, soft, u_prev, R, NULL, NULL);
#endif
}

/* The linked QP solver (hcci_qp_solver.h) on this attempt's QP within the workspace's budget, warm-started from
 * multipliers `warm` (NULL: cold). */
static int solve_qp(hcci_workspace* ws, const hcci_real* warm, int* iterations) {
  return HCCI_QP_SOLVER.solve(&ws->qp, &ws->qp_mem, &ws->qp_budget, warm, iterations);
}

/* A solution the policy may apply (the contract's candidates: a solution, solved or stopped at an iteration limit). */
static int candidate(int status, const hcci_check* c) { return c->x != NULL && (status == HCCI_SOLVED || status == HCCI_MAX_ITER); }

#if !HCCI_SQP
/* Attempt `which` (0: the configuration's own problem, soft in soft mode; 1: the soft re-solve): the QP, its solve,
 * the check of its solution. */
static int attempt(hcci_workspace* ws, int which, const hcci_real* x0, const hcci_real* u_prev, const hcci_real* R, hcci_check* c,
                   int* iterations) {
  int status;
  (void)x0;
  build_qp(ws, which || HCCI_SOFT_MODE, u_prev, R);
  status = solve_qp(ws, ws->has_warm[which] ? ws->warm[which] : NULL, iterations);
  memset(c, 0, sizeof *c);
  c->residual = NAN, c->x = ws->qp.x, c->lam = ws->qp.lam;
  if (candidate(status, c)) hcci_qp_check(ws, u_prev, c);
  return status;
}
#else
int hcci_set_budget(hcci_workspace* ws, int max_iter, int change_max_iter) {
  if (ws == NULL || ws->checksum != HCCI_CHECKSUM || max_iter < 1 || change_max_iter < 0) return -1;
  ws->max_iter = max_iter, ws->change_max_iter = change_max_iter;
  return 0;
}

/* The SQP's QPs for this cycle (sqp.ReferenceWatch): change_max_iter when the reference window changed. */
static void sqp_watch(hcci_workspace* ws, const hcci_real* R) {
  int changed = !ws->has_last_R || memcmp(ws->last_R, R, sizeof ws->last_R) != 0;
  ws->cycle_max_iter = (ws->change_max_iter > 0 && changed) ? ws->change_max_iter : ws->max_iter;
  memcpy(ws->last_R, R, sizeof ws->last_R);
  ws->has_last_R = 1;
}

static hcci_real dot(const hcci_real* a, const hcci_real* b, int n) {
  hcci_real v = 0;
  int i;
  for (i = 0; i < n; ++i) v += a[i] * b[i];
  return v;
}

/* Armijo backtracking on phi = J + mu |g+|_1 from x along p = x_qp - x (sqp._line_search); x, J, viol, g_max
 * become the accepted point's. Returns the step length t. */
static hcci_real line_search(hcci_workspace* ws, int soft, const hcci_real* x0, const hcci_real* u_prev, const hcci_real* R,
                             const hcci_real* d2, const hcci_real* margin, hcci_real slope_J, hcci_real mu, hcci_real* J,
                             hcci_real* viol, hcci_real* g_max) {
  const int nv = hcci_qp_nv(soft);
  const hcci_real phi = *J + mu * *viol, slope = slope_J - mu * *viol;
  hcci_real t = 1, J_t, viol_t, g_t, mag = HCCI_ABS(phi) > 1 ? HCCI_ABS(phi) : 1;
  int i;
  for (;;) {
    for (i = 0; i < nv; ++i) ws->sqp_xt[i] = ws->sqp_x[i] + t * (ws->qp.x[i] - ws->sqp_x[i]);
    hcci_nl_eval(ws, soft, x0, u_prev, R, d2, margin, ws->sqp_xt, &J_t, &viol_t, &g_t);
    if (J_t + mu * viol_t <= phi + (hcci_real)1e-4 * t * (slope < 0 ? slope : 0) || -slope <= (hcci_real)HCCI_SQP_ROUND_OFF * mag ||
        t < (hcci_real)1e-6)
      break;
    t *= (hcci_real)0.5;
  }
  memcpy(ws->sqp_x, ws->sqp_xt, nv * sizeof(hcci_real));
  *J = J_t, *viol = viol_t, *g_max = g_t;
  return t;
}

/* sqp.SQPOptions.converged: the rows met, and a full step with no predicted decrease left or a small step. */
static int converged(const hcci_real* p, const hcci_real* x, int n, hcci_real t, hcci_real slope, hcci_real J, hcci_real g_max) {
  hcci_real aJ = HCCI_ABS(J) > (hcci_real)1e-12 ? HCCI_ABS(J) : (hcci_real)1e-12;
  if (g_max > (hcci_real)HCCI_SQP_VIOLATION_TOL) return 0;
  if (t == 1 && HCCI_ABS(slope) <= (hcci_real)HCCI_SQP_DECREASE_TOL * aJ) return 1;
#if HCCI_SINGLE
  /* float: no decrease left above round-off is converged too (the QP's step is then float noise) */
  if (HCCI_ABS(slope) <= (hcci_real)HCCI_SQP_ROUND_OFF * (aJ > 1 ? aJ : 1)) return 1;
#endif
  return dot(p, p, n) <= (hcci_real)(HCCI_SQP_STEP_TOL * HCCI_SQP_STEP_TOL) * (1 + dot(x, x, n));
}

/* Attempt `which` as Gauss-Newton SQP (sqp.sqp): the QP along the rollout of the iterate, its solve, the merit line
 * search, up to the cycle's budget; then the check of the iterate on the NLP's rows and the hard bounds. */
static int attempt(hcci_workspace* ws, int which, const hcci_real* x0, const hcci_real* u_prev, const hcci_real* R, hcci_check* c,
                   int* iterations) {
  const int soft = which || HCCI_SOFT_MODE, nv = hcci_qp_nv(soft), m = hcci_qp_rows(soft);
  const hcci_real* warm = ws->has_warm[which] ? ws->warm[which] : NULL;
  hcci_real J, viol, g_max, mu = 0, p[HCCI_NV];
  int it, i, k, status = HCCI_MAX_ITER, qp_iters, done = 0;
#if HCCI_OFFSET
  const hcci_real *d2 = ws->d_hat, *margin = HCCI_BACKOFF ? ws->margin : NULL;
#else
  const hcci_real *d2 = NULL, *margin = NULL;
#endif
  if (ws->has_warm[which])
    memcpy(ws->sqp_x, ws->warm_x[which], nv * sizeof(hcci_real));
  else
    memset(ws->sqp_x, 0, sizeof ws->sqp_x);
  hcci_nl_eval(ws, soft, x0, u_prev, R, d2, margin, ws->sqp_x, &J, &viol, &g_max);
  memset(c, 0, sizeof *c);
  c->residual = NAN, c->x = ws->sqp_x, c->lam = ws->sqp_lam;
  for (it = 1; it <= ws->cycle_max_iter && !done; ++it) {
    hcci_real slope = 0, ymax = 0, t, J_before;
    *iterations = it;
    hcci_inputs(u_prev, ws->sqp_x, ws->U_bar);
    hcci_predict_ltv(ws, x0, ws->U_bar, u_prev);
    memcpy(ws->x_bar0, x0, sizeof ws->x_bar0);
    memcpy(ws->free, ws->free0, sizeof ws->free);
    build_qp(ws, soft, u_prev, R);
    status = solve_qp(ws, warm, &qp_iters);
    if (status != HCCI_SOLVED) { /* no candidate (sqp.sqp) */
      c->x = NULL;
      return status;
    }
    for (i = 0; i < nv; ++i) {
      hcci_real v = ws->qp.q[i];
      for (k = 0; k < nv; ++k) v += ws->qp.P[i * nv + k] * ws->sqp_x[k];
      p[i] = ws->qp.x[i] - ws->sqp_x[i];
      slope += v * p[i];
    }
    for (i = 0; i < m; ++i) ymax = HCCI_ABS(ws->qp.lam[i]) > ymax ? HCCI_ABS(ws->qp.lam[i]) : ymax;
    if ((hcci_real)1.1 * ymax + (hcci_real)1e-6 > mu) mu = (hcci_real)1.1 * ymax + (hcci_real)1e-6;
    J_before = J;
    t = line_search(ws, soft, x0, u_prev, R, d2, margin, slope, mu, &J, &viol, &g_max);
    memcpy(ws->sqp_lam, ws->qp.lam, m * sizeof(hcci_real));
    warm = ws->sqp_lam;
    done = converged(p, ws->sqp_x, nv, t, slope, J, g_max);
#if HCCI_SINGLE /* float: a step that moved J_NL by no more than its round-off is the end (no progress is measurable) */
    done |= g_max <= (hcci_real)HCCI_SQP_VIOLATION_TOL &&
            HCCI_ABS(J - J_before) <= (hcci_real)HCCI_SQP_ROUND_OFF * (HCCI_ABS(J) > 1 ? HCCI_ABS(J) : 1);
#else
    (void)J_before;
#endif
  }
  status = done ? HCCI_SOLVED : HCCI_MAX_ITER;
  hcci_hard_and_input(ws->sqp_x, u_prev, c);
  for (i = 0, k = 1; i < nv; ++i) k &= isfinite(ws->sqp_x[i]) != 0;
  c->residual = k ? g_max : (hcci_real)INFINITY;
  c->objective = J;
  c->verified = k && (c->residual > c->hard ? c->residual : c->hard) <= (hcci_real)(HCCI_SQP_PRIMAL_TOL + HCCI_SLACK);
  return status;
}
#endif

static void hold(hcci_workspace* ws, const hcci_real* u_prev, hcci_real* u, hcci_info* info) {
  memcpy(u, u_prev, HCCI_NU * sizeof(hcci_real));
  info->fallback = HCCI_FALLBACK_HOLD;
  ws->has_warm[0] = ws->has_warm[1] = 0;
  ws->counters[HCCI_C_FALLBACK_HOLD] += 1;
}

static void applied(hcci_workspace* ws, int which, int status, const hcci_check* c, hcci_real* u, hcci_info* info) {
  const int soft = which || HCCI_SOFT_MODE;
  memcpy(u, c->u, HCCI_NU * sizeof(hcci_real));
  memcpy(info->du, c->x, sizeof info->du);
  info->clip = c->clip;
  if (c->clip > 0) ws->counters[HCCI_C_BOUND_CLIPS] += 1;
  if (status == HCCI_MAX_ITER) ws->counters[HCCI_C_INEXACT] += 1;
  hcci_qp_shift(c->lam, soft, ws->warm[which]);
#if HCCI_SQP
  { /* the moves one stage on (the last zero), the slacks as they are */
    const int nv = hcci_qp_nv(soft);
    int i;
    for (i = 0; i < nv; ++i)
      ws->warm_x[which][i] = i >= HCCI_ND ? c->x[i] : i + HCCI_NU < HCCI_ND ? c->x[i + HCCI_NU] : (hcci_real)0;
  }
#endif
  ws->has_warm[which] = 1;
}

static int step_policy(hcci_workspace* ws, const hcci_real* z, const hcci_real* u_prev, const hcci_real* R, hcci_real* u,
                       hcci_info* info);

int hcci_set_deadline(hcci_workspace* ws, hcci_clock_fn clock, unsigned long budget) {
  if (ws == NULL || ws->checksum != HCCI_CHECKSUM) return -1;
  ws->clock = clock, ws->deadline = budget;
  return 0;
}

int hcci_step(hcci_workspace* ws, const hcci_real* z, const hcci_real* u_prev, const hcci_real* R, hcci_real* u, hcci_info* info) {
  const unsigned long t0 = (ws != NULL && ws->checksum == HCCI_CHECKSUM && ws->clock != NULL) ? ws->clock() : 0UL;
  int status = step_policy(ws, z, u_prev, R, u, info);
#if HCCI_RTI
  if (status >= 0 && status != HCCI_BAD_INPUT) rti_keep_plan(ws, u_prev, info);
#endif
  if (status >= 0 && status != HCCI_BAD_INPUT && ws->clock != NULL) {
    ws->last_ticks = ws->clock() - t0;
    if (ws->last_ticks > ws->deadline) ws->counters[HCCI_C_OVERRUNS] += 1;
  }
  return status;
}

unsigned long hcci_last_step_ticks(const hcci_workspace* ws) { return ws->last_ticks; }

static int step_policy(hcci_workspace* ws, const hcci_real* z, const hcci_real* u_prev, const hcci_real* R, hcci_real* u,
                       hcci_info* info) {
  hcci_check primary, fallback;
  const hcci_real* x;
  int status, iters = 0, soft_iters = 0, verdict = HCCI_MEASURED;
  memset(info, 0, sizeof *info);
  if (ws == NULL || ws->checksum != HCCI_CHECKSUM) return -1; /* not a workspace of this configuration */
  if (!inputs_ok(z, u_prev, R)) { /* as the Python contract's refusal: nothing counted, nothing changed */
    int i, finite = 1;
    for (i = 0; i < HCCI_NU; ++i) finite &= u_prev[i] >= U_MIN[i] && u_prev[i] <= U_MAX[i];
    memcpy(u, finite ? u_prev : U_MIN, HCCI_NU * sizeof(hcci_real)); /* the previous move, if it is one */
    info->status = HCCI_BAD_INPUT, info->fallback = HCCI_FALLBACK_HOLD;
    return info->status;
  }
#if HCCI_SQP
  sqp_watch(ws, R);
#endif
  ws->counters[HCCI_C_CYCLES] += 1;
  if (!estimate(ws, z, u_prev, &verdict)) {
    info->measurement = verdict, info->status = HCCI_ERROR;
    ws->counters[HCCI_C_MEASUREMENT_REJECTED] += 1;
    hold(ws, u_prev, u, info);
    return info->status;
  }
  info->measurement = verdict;
  if (verdict != HCCI_MEASURED) ws->counters[HCCI_C_MEASUREMENT_REJECTED] += 1;
  x = build_state(ws);
#if HCCI_RTI
  rti_linearize(ws, x, u_prev);
#endif
#if !HCCI_SQP
  predict(ws, x, u_prev);
#endif
  status = attempt(ws, 0, x, u_prev, R, &primary, &iters); /* the configuration's own problem (soft in soft mode) */
  info->status = status, info->iterations = iters, info->verified = primary.verified;
  info->violation = candidate(status, &primary) ? (primary.residual > primary.hard ? primary.residual : primary.hard) : NAN;
  info->objective = primary.objective, info->primal_residual = primary.residual, info->duality_gap = primary.gap;
  if (candidate(status, &primary) && !primary.verified) ws->counters[HCCI_C_REJECTED] += 1;
  if (primary.verified) {
    applied(ws, 0, status, &primary, u, info);
    return status;
  }
  ws->has_warm[0] = 0;
  if (!HCCI_SOFT_MODE) {
    int soft_status = attempt(ws, 1, x, u_prev, R, &fallback, &soft_iters);
    info->soft_iterations = soft_iters;
    if (fallback.verified) {
      applied(ws, 1, soft_status, &fallback, u, info);
      info->fallback = HCCI_FALLBACK_SOFT;
      ws->counters[HCCI_C_FALLBACK_SOFT] += 1;
      return status;
    }
  }
  hold(ws, u_prev, u, info);
  return status;
}

#if defined(HCCI_HOST_TIMER) && !defined(HCCI_FIRMWARE)
/* The host's timing loop (the bench's C-only step time; not in firmware builds): n steps on the states given
 * (z, u_prev, R of step k at k * HCCI_NZ, k * HCCI_NU, k * HCCI_N_Y * HCCI_P), each step's nanoseconds in ns[k]. */
#include <time.h>
int hcci_time_steps(hcci_workspace* ws, int n, const hcci_real* Z, const hcci_real* UP, const hcci_real* R, hcci_real* U,
                    long long* ns) {
  hcci_info info;
  struct timespec a, b;
  int k, bad = 0;
  for (k = 0; k < n; ++k) {
    clock_gettime(CLOCK_MONOTONIC, &a);
    bad += hcci_step(ws, Z + k * HCCI_NZ, UP + k * HCCI_NU, R + k * HCCI_N_Y * HCCI_P, U + k * HCCI_NU, &info) == HCCI_BAD_INPUT;
    clock_gettime(CLOCK_MONOTONIC, &b);
    ns[k] = (long long)(b.tv_sec - a.tv_sec) * 1000000000LL + (b.tv_nsec - a.tv_nsec);
  }
  return bad;
}
#endif

