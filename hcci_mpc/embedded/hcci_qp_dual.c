/* hcci_qp_dual.c: the project's improved dual gradient method (GPAD with adaptive restart and Jacobi scaling) as
 * a QP solver of the C step (hcci_qp_solver.h): hcci_mpc.solvers.dual_gradient_fast without
 * polishing and without the Farkas test, with the certified step of hcci_mpc.solvers.lipschitz (the trace bound
 * after 4 squarings), as hcci_mpc.solvers.compiled_dual runs it.
 *
 * It works on the QP's one-sided rows g_r' x <= h_r: each finite side of the two-sided rows of the QP (the simple
 * bounds of x, then A's rows) is one row, upper sides first. Its multipliers are returned as DAQP's are (signed per
 * two-sided row: > 0 upper side, < 0 lower side), so the check and the warm start are the same for both solvers.
 * Scratch lives in the solver's memory (hcci_qp_memory, sized for this solver by the build): nothing is allocated.
 * Its budget: up to max_iter iterations to its tolerance, or exactly max_iter (fixed: the real-time mode, whose
 * candidates are verified to HCCI_DUAL_CERTIFIED, what a certified count guarantees).
 */
#include <math.h>
#include <string.h>

#include "hcci_internal.h"
#include "hcci_qp_solver.h"

/* The square roots in the build's precision: the float build runs no double arithmetic (trace^(1/16) as four
 * square roots there; the double build keeps pow, as the Python method it is the twin of). */
#if HCCI_SINGLE
#define DUAL_SQRT(x) sqrtf(x)
#define DUAL_ROOT16(x) sqrtf(sqrtf(sqrtf(sqrtf(x))))
#else
#define DUAL_SQRT(x) sqrt(x)
#define DUAL_ROOT16(x) pow((x), 1.0 / 16.0)
#endif

#define NMAX HCCI_NV
#define RMAX HCCI_NR /* the one-sided rows of the soft QP (the larger one) */

typedef struct {
  hcci_real L[NMAX * NMAX], Pq[NMAX], Bs[NMAX * RMAX], D[RMAX], hs[RMAX], sg[RMAX]; /* L: then the squarings' T */
  hcci_real y[RMAX], yp[RMAX], g[RMAX], gp[RMAX], yn[RMAX], gn[RMAX], xn[NMAX], T2[NMAX * NMAX];
  int row[RMAX]; /* the two-sided row of each one-sided row */
} hcci_dual_ws;

/* The solver's scratch fits its memory (its size is written for this solver by build.py). */
typedef char hcci_dual_fits_the_arena[(sizeof(hcci_dual_ws) <= HCCI_ARENA_BYTES) ? 1 : -1];

/* One-sided row r's product with x: sg[r] times row row[r] of [I; A]. */
static hcci_real row_dot(const hcci_qp* qp, const hcci_dual_ws* d, int r, const hcci_real* x) {
  int i = d->row[r], c;
  hcci_real v = 0;
  if (i < qp->n) return d->sg[r] * x[i];
  for (c = 0; c < qp->n; ++c) v += qp->A[(i - qp->n) * qp->n + c] * x[c];
  return d->sg[r] * v;
}

/* Cholesky P = L L' (row-major lower); 0 if P is not positive definite. */
static int cholesky(const hcci_real* P, hcci_real* L, int n) {
  int i, j, k;
  for (i = 0; i < n; ++i)
    for (j = 0; j <= i; ++j) {
      hcci_real v = P[i * n + j];
      for (k = 0; k < j; ++k) v -= L[i * n + k] * L[j * n + k];
      if (i == j) {
        if (!(v > 0)) return 0;
        L[i * n + i] = DUAL_SQRT(v);
      } else {
        L[i * n + j] = v / L[j * n + j];
      }
    }
  return 1;
}

/* b := P^-1 b with P = L L'. */
static void chol_solve(const hcci_real* L, hcci_real* b, int n) {
  int i, k;
  for (i = 0; i < n; ++i) {
    for (k = 0; k < i; ++k) b[i] -= L[i * n + k] * b[k];
    b[i] /= L[i * n + i];
  }
  for (i = n - 1; i >= 0; --i) {
    for (k = i + 1; k < n; ++k) b[i] -= L[k * n + i] * b[k];
    b[i] /= L[i * n + i];
  }
}

/* (trace M^(2^4))^(1/16) of M = Bs Gs (n x n), scaled by its trace: the certified bound of the dual's Lipschitz
 * constant (lipschitz.trace_power_bound). */
static hcci_real trace_bound(const hcci_qp* qp, hcci_dual_ws* d, int nr) {
  const int n = qp->n;
  hcci_real t = 0, tr = 0, e[NMAX], *T = d->L; /* the factor is no longer needed */
  int i, j, k, r, s;
  for (i = 0; i < n; ++i) { /* M[:, i] = sum_r Bs[:, r] Gs[r, i]: Gs's row r is D_r times one-sided row r */
    memset(e, 0, sizeof e);
    e[i] = 1;
    for (j = 0; j < n; ++j) T[j * n + i] = 0;
    for (r = 0; r < nr; ++r) {
      hcci_real gri = d->D[r] * row_dot(qp, d, r, e);
      if (gri != 0)
        for (j = 0; j < n; ++j) T[j * n + i] += d->Bs[j * nr + r] * gri;
    }
  }
  for (i = 0; i < n; ++i) t += T[i * n + i];
  if (!(t > 0)) return 0;
  for (i = 0; i < n * n; ++i) T[i] /= t;
  for (s = 0; s < 4; ++s) {
    for (i = 0; i < n; ++i)
      for (j = 0; j < n; ++j) {
        hcci_real v = 0;
        for (k = 0; k < n; ++k) v += T[i * n + k] * T[k * n + j];
        d->T2[i * n + j] = v;
      }
    memcpy(T, d->T2, (size_t)n * n * sizeof(hcci_real));
  }
  for (i = 0; i < n; ++i) tr += T[i * n + i];
  return t * DUAL_ROOT16(tr);
}

/* The setup: the one-sided rows, P^-1 q, the Jacobi scaling D_r = (g_r' P^-1 g_r)^-1/2, Bs = P^-1 Gs'. */
static int setup(const hcci_qp* qp, hcci_dual_ws* d) {
  const int n = qp->n;
  hcci_real col[NMAX];
  int i, r, c, nr = 0;
  if (!cholesky(qp->P, d->L, n)) return -1;
  for (i = 0; i < qp->m; ++i) { /* upper sides of every row, then lower sides (dual_gradient_fast's G: one-sided) */
    if (qp->bu[i] < (hcci_real)HCCI_INF && nr < RMAX) d->row[nr] = i, d->sg[nr] = 1, d->hs[nr] = qp->bu[i], ++nr;
  }
  for (i = 0; i < qp->m; ++i) {
    if (qp->bl[i] > -(hcci_real)HCCI_INF && nr < RMAX) d->row[nr] = i, d->sg[nr] = -1, d->hs[nr] = -qp->bl[i], ++nr;
  }
  memcpy(d->Pq, qp->q, (size_t)n * sizeof(hcci_real));
  chol_solve(d->L, d->Pq, n);
  for (r = 0; r < nr; ++r) {
    hcci_real v = 0;
    i = d->row[r];
    for (c = 0; c < n; ++c) col[c] = i < n ? (hcci_real)(c == i) * d->sg[r] : d->sg[r] * qp->A[(i - n) * n + c];
    {
      hcci_real g[NMAX];
      memcpy(g, col, sizeof g);
      chol_solve(d->L, col, n);
      for (c = 0; c < n; ++c) v += g[c] * col[c];
    }
    d->D[r] = (hcci_real)1 / DUAL_SQRT(v > (hcci_real)1e-300 ? v : (hcci_real)1e-300);
    for (c = 0; c < n; ++c) d->Bs[c * nr + r] = col[c] * d->D[r];
    d->hs[r] *= d->D[r];
  }
  return nr;
}

/* x(y) = -P^-1 q - Bs y and its scaled residual g = Gs x - hs. */
static void primal(const hcci_qp* qp, const hcci_dual_ws* d, int nr, const hcci_real* y, hcci_real* x, hcci_real* g) {
  int r, c;
  for (c = 0; c < qp->n; ++c) {
    hcci_real v = -d->Pq[c];
    for (r = 0; r < nr; ++r) v -= d->Bs[c * nr + r] * y[r];
    x[c] = v;
  }
  for (r = 0; r < nr; ++r) g[r] = d->D[r] * row_dot(qp, d, r, x) - d->hs[r];
}

/* dual_gradient_fast's stopping rule: primal infeasibility and the relative duality gap. */
static int converged(const hcci_qp* qp, const hcci_dual_ws* d, int nr, const hcci_real* x, const hcci_real* y, const hcci_real* g) {
  hcci_real worst = -(hcci_real)HCCI_INF, yg = 0, qx = 0, yh = 0, J;
  int r, c;
  for (r = 0; r < nr; ++r) {
    if (g[r] / d->D[r] > worst) worst = g[r] / d->D[r];
    yg += y[r] * g[r];
    yh += y[r] * (g[r] + d->hs[r]);
  }
  for (c = 0; c < qp->n; ++c) qx += qp->q[c] * x[c];
  J = (hcci_real)0.5 * qx - (hcci_real)0.5 * yh;
  return worst <= (hcci_real)HCCI_DUAL_EPS && HCCI_ABS(yg) <= (hcci_real)HCCI_DUAL_EPS * (HCCI_ABS(J) > 1 ? HCCI_ABS(J) : 1);
}

/* GPAD from the warm multipliers `warm` (signed per two-sided row; NULL: cold, a soft QP's slack rows at their l1
 * weight), at most b->max_iter iterations (b->fixed: exactly that many). Solution in qp->x and qp->lam. */
static int dual_solve(hcci_qp* qp, hcci_qp_memory* mem, const hcci_qp_budget* b, const hcci_real* warm, int* iterations) {
  hcci_dual_ws* d = (hcci_dual_ws*)(void*)mem->arena;
  const int max_iter = b->max_iter, fixed = b->fixed;
  hcci_real theta = 1, theta_prev = 1, invL;
  int nr = setup(qp, d), r, it, done = 0, c;
  *iterations = 0;
  if (mem->peak < sizeof *d) mem->peak = sizeof *d;
  if (nr < 0) return HCCI_ERROR;
  for (r = 0; r < nr; ++r) {
    int i = d->row[r];
    hcci_real lam = warm ? warm[i] : 0, y = d->sg[r] > 0 ? (lam > 0 ? lam : 0) : (lam < 0 ? -lam : 0);
    if (!warm && i >= HCCI_ND && i < qp->n && d->sg[r] < 0) y = qp->q[i] > 0 ? qp->q[i] : 0; /* a slack's own row */
    d->y[r] = y / d->D[r];
  }
  invL = trace_bound(qp, d, nr);
  if (!(invL > 0)) return HCCI_ERROR;
  invL = 1 / invL;
  primal(qp, d, nr, d->y, qp->x, d->g);
  memcpy(d->yp, d->y, (size_t)nr * sizeof(hcci_real));
  memcpy(d->gp, d->g, (size_t)nr * sizeof(hcci_real));
  if (!fixed) done = converged(qp, d, nr, qp->x, d->y, d->g);
  for (it = 1; it <= max_iter && !done; ++it) {
    hcci_real beta = theta * (1 / theta_prev - 1), up = 0;
    for (r = 0; r < nr; ++r) {
      hcci_real w = d->y[r] + beta * (d->y[r] - d->yp[r]), gw = d->g[r] + beta * (d->g[r] - d->gp[r]), yn = w + invL * gw;
      d->yn[r] = yn > 0 ? yn : 0;
      up += (d->yn[r] - w) * (d->yn[r] - d->y[r]);
    }
    primal(qp, d, nr, d->yn, d->xn, d->gn);
    if (up < 0) { /* adaptive restart: the momentum pointed uphill */
      theta = theta_prev = 1;
    } else {
      theta_prev = theta;
      theta = (hcci_real)0.5 * (DUAL_SQRT(theta * theta * theta * theta + 4 * theta * theta) - theta * theta);
    }
    memcpy(d->yp, d->y, (size_t)nr * sizeof(hcci_real));
    memcpy(d->gp, d->g, (size_t)nr * sizeof(hcci_real));
    memcpy(d->y, d->yn, (size_t)nr * sizeof(hcci_real));
    memcpy(d->g, d->gn, (size_t)nr * sizeof(hcci_real));
    memcpy(qp->x, d->xn, (size_t)qp->n * sizeof(hcci_real));
    *iterations = it;
    if (!fixed) done = converged(qp, d, nr, qp->x, d->y, d->g);
  }
  if (fixed) done = converged(qp, d, nr, qp->x, d->y, d->g);
  for (c = 0; c < qp->m; ++c) qp->lam[c] = 0;
  for (r = 0; r < nr; ++r) qp->lam[d->row[r]] += d->sg[r] * d->y[r] * d->D[r];
  return done ? HCCI_SOLVED : HCCI_MAX_ITER;
}

static int dual_budget_ok(const hcci_qp_budget* b) { return b->max_iter >= 1; }

static hcci_real dual_tolerance(const hcci_qp_budget* b) {
  return (b->fixed && HCCI_PRIMAL_TOL < HCCI_DUAL_CERTIFIED) ? (hcci_real)(HCCI_DUAL_CERTIFIED + HCCI_SLACK)
                                                              : (hcci_real)(HCCI_PRIMAL_TOL + HCCI_SLACK);
}

const hcci_qp_solver hcci_qp_solver_dual = {"dual", dual_budget_ok, dual_tolerance, dual_solve};
