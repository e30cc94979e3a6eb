/* hcci_qp.c: the condensed QP of one engine cycle as compact loops (the library part of the C step).
 *
 * The loops are written once for every horizon; what they read is the problem's description, written per
 * configuration into hcci_step_config.h by hcci_mpc.embedded.build from the builder of the Python package
 * (hcci_mpc.problem.condense.QPBuilder): the predicted signals, the weights, the bounds, the bound rows per stage
 * and their slacks. The only generated code they call is the model's: `elm_lin` (one ELM step and its Jacobians,
 * CasADi) once per stage. So the code size does not grow with the horizon; only the arrays do.
 *
 * The arithmetic is that of hcci_mpc.problem.assembly (the twin tests compare the two executions):
 *   prediction  the paper's (one linearization at the state, Gamma_j sums) or along a trajectory (the RTI's);
 *   matrices    P = 2 (Uc' Q1 Uc + Q2) (+ the slacks' l2 term), the rows' sensitivities;
 *   vectors     q = -2 Uc' Q1 e, e = R - y_free (with the output offset), the rows' bounds (with the back-off).
 * The QP is handed to the solver in its two-sided form (one row per pair of bounds, the moves' and slacks' bounds as
 * simple bounds): the same QP as the Python package's one-sided rows [du_max; du_min; u_max; u_min; signal rows;
 * slack rows], in fewer rows. Matrices are row-major: P (nv x nv), A (na x nv), Su (Ny ns x nd).
 */
#include <math.h>
#include <string.h>

#include "hcci_internal.h"

HCCI_GEN(elm_lin);
HCCI_GEN(elm_f);

static const int SIG[HCCI_NS] = HCCI_SIG;                    /* the z index of each predicted signal */
static const hcci_real Q1[HCCI_P] = HCCI_Q1, Q2[HCCI_NU] = HCCI_Q2;
static const hcci_real DU_MIN[HCCI_NU] = HCCI_DU_MIN, DU_MAX[HCCI_NU] = HCCI_DU_MAX;
static const hcci_real UB_MIN[HCCI_NU] = HCCI_U_MIN, UB_MAX[HCCI_NU] = HCCI_U_MAX;
#if HCCI_K > 0
static const int SET_SIZE[HCCI_N_SETS] = HCCI_SET_SIZE;      /* bound rows per stage of each row set */
static const int ROW_SIG[HCCI_K] = HCCI_ROW_SIG;             /* per row of a stage: its signal, */
static const hcci_real ROW_SIGN[HCCI_K] = HCCI_ROW_SIGN;     /* +1 upper / -1 lower bound, */
static const hcci_real ROW_BOUND[HCCI_K] = HCCI_ROW_BOUND;   /* the bound, */
static const int ROW_SLACK[HCCI_K] = HCCI_ROW_SLACK;         /* its slack within the stage's slacks */
#endif

int hcci_qp_nv(int soft) { return HCCI_ND + (soft ? HCCI_N_Y * HCCI_NSL : 0); }
int hcci_qp_rows(int soft) { return hcci_qp_nv(soft) + HCCI_NA; }

void hcci_elm_lin(hcci_workspace* ws, const hcci_real* x, const hcci_real* u, hcci_real* f, hcci_real* A, hcci_real* B) {
  const casadi_real* arg[HCCI_SZ_ARG] = {x, u};
  casadi_real* res[HCCI_SZ_RES] = {f, A, B}; /* A (n x n) and B (n x m) column-major */
  elm_lin(arg, res, ws->iw, ws->w, 0);
}

/* The paper's prediction at (x, u(k-1)): z_(j+1) = A z_j + f0 - A x, Gamma_(j+1) = (I + A + ... + A^j) B in
 * block (j + i, i) of Su. Fills ws->free and ws->Su. */
void hcci_predict_lti(hcci_workspace* ws, const hcci_real* x, const hcci_real* u_prev) {
  hcci_real f[HCCI_NZ], A[HCCI_NZ * HCCI_NZ], B[HCCI_NZ * HCCI_NU], Bu[HCCI_NZ], zj[HCCI_NZ], t[HCCI_NZ];
  hcci_real SB[HCCI_NZ * HCCI_NU], AB[HCCI_NZ * HCCI_NU], T[HCCI_NZ * HCCI_NU];
  int i, j, r, c, s, a;
  hcci_elm_lin(ws, x, u_prev, f, A, B);
  for (r = 0; r < HCCI_NZ; ++r) {
    hcci_real v = 0;
    for (c = 0; c < HCCI_NZ; ++c) v += A[r + c * HCCI_NZ] * x[c];
    Bu[r] = f[r] - v;
  }
  memcpy(zj, x, sizeof zj);
  memcpy(SB, B, sizeof SB);
  memcpy(AB, B, sizeof AB);
  memset(ws->Su, 0, sizeof ws->Su);
  for (j = 0; j < HCCI_N_Y; ++j) {
    for (r = 0; r < HCCI_NZ; ++r) {
      hcci_real v = Bu[r];
      for (c = 0; c < HCCI_NZ; ++c) v += A[r + c * HCCI_NZ] * zj[c];
      t[r] = v;
    }
    memcpy(zj, t, sizeof zj);
    for (s = 0; s < HCCI_NS; ++s) ws->free[j * HCCI_NS + s] = zj[SIG[s]];
    for (i = 0; i < HCCI_N_U && i < HCCI_N_Y - j; ++i)
      for (s = 0; s < HCCI_NS; ++s)
        for (a = 0; a < HCCI_NU; ++a) ws->Su[((j + i) * HCCI_NS + s) * HCCI_ND + i * HCCI_NU + a] = SB[SIG[s] + a * HCCI_NZ];
    for (a = 0; a < HCCI_NU; ++a)
      for (r = 0; r < HCCI_NZ; ++r) {
        hcci_real v = 0;
        for (c = 0; c < HCCI_NZ; ++c) v += A[r + c * HCCI_NZ] * AB[c + a * HCCI_NZ];
        T[r + a * HCCI_NZ] = v;
      }
    memcpy(AB, T, sizeof AB);
    for (i = 0; i < HCCI_NZ * HCCI_NU; ++i) SB[i] += AB[i];
  }
}

#if HCCI_LTV
/* The prediction along the trajectory simulated from x_bar0 with the inputs U_bar (Ny x m, stage by stage):
 * x_j = x_bar_j + c_j, c_(j+1) = A_j c_j + B_j (u_j - u_bar_j); fills ws->free0, ws->PhiS, ws->Su. */
void hcci_predict_ltv(hcci_workspace* ws, const hcci_real* x_bar0, const hcci_real* U_bar, const hcci_real* u_prev) {
  hcci_real x[HCCI_NZ], f[HCCI_NZ], A[HCCI_NZ * HCCI_NZ], B[HCCI_NZ * HCCI_NU], ct[HCCI_NZ], du[HCCI_NU], t[HCCI_NZ];
  hcci_real Phi[HCCI_NZ * HCCI_NZ], T[HCCI_NZ * HCCI_NZ];
  hcci_real* M = ws->M; /* n x nd, column-major: the state's sensitivity to the moves */
  int i, j, r, c, s, a, col;
  memcpy(x, x_bar0, sizeof x);
  memset(ct, 0, sizeof ct);
  memset(M, 0, sizeof ws->M);
  memset(Phi, 0, sizeof Phi);
  for (r = 0; r < HCCI_NZ; ++r) Phi[r + r * HCCI_NZ] = 1;
  for (j = 0; j < HCCI_N_Y; ++j) {
    const hcci_real* ub = U_bar + j * HCCI_NU;
    hcci_elm_lin(ws, x, ub, f, A, B);
    for (a = 0; a < HCCI_NU; ++a) du[a] = u_prev[a] - ub[a];
    for (r = 0; r < HCCI_NZ; ++r) { /* ct = A ct + B (u_prev - u_bar), Phi = A Phi */
      hcci_real v = 0;
      for (c = 0; c < HCCI_NZ; ++c) v += A[r + c * HCCI_NZ] * ct[c];
      for (a = 0; a < HCCI_NU; ++a) v += B[r + a * HCCI_NZ] * du[a];
      t[r] = v;
      for (c = 0; c < HCCI_NZ; ++c) {
        hcci_real p = 0;
        for (i = 0; i < HCCI_NZ; ++i) p += A[r + i * HCCI_NZ] * Phi[i + c * HCCI_NZ];
        T[r + c * HCCI_NZ] = p;
      }
    }
    memcpy(ct, t, sizeof ct);
    memcpy(Phi, T, sizeof Phi);
    for (col = 0; col < HCCI_ND; ++col) { /* M = A M + B cum_j: the moves of stages <= min(j, Nu - 1) act */
      hcci_real* mc = M + col * HCCI_NZ;
      for (r = 0; r < HCCI_NZ; ++r) {
        hcci_real v = 0;
        for (c = 0; c < HCCI_NZ; ++c) v += A[r + c * HCCI_NZ] * mc[c];
        t[r] = v;
      }
      if (col / HCCI_NU <= j)
        for (r = 0; r < HCCI_NZ; ++r) t[r] += B[r + (col % HCCI_NU) * HCCI_NZ];
      memcpy(mc, t, sizeof t);
    }
    for (s = 0; s < HCCI_NS; ++s) {
      int row = j * HCCI_NS + s, z = SIG[s];
      ws->free0[row] = f[z] + ct[z];
      for (c = 0; c < HCCI_NZ; ++c) ws->PhiS[row * HCCI_NZ + c] = Phi[z + c * HCCI_NZ];
      for (col = 0; col < HCCI_ND; ++col) ws->Su[row * HCCI_ND + col] = M[z + col * HCCI_NZ];
    }
    memcpy(x, f, sizeof x);
  }
}
#endif

/* P and A of the QP from the sensitivities ws->Su (the hard QP, or the soft one with its slacks). */
void hcci_qp_matrices(hcci_workspace* ws, int soft) {
  hcci_qp* qp = &ws->qp;
  const int nv = hcci_qp_nv(soft);
  int r, c, j, k, set, row;
  memset(qp->P, 0, (size_t)nv * nv * sizeof(hcci_real));
  for (r = 0; r < HCCI_ND; ++r)
    for (c = r; c < HCCI_ND; ++c) { /* 2 Uc' Q1 Uc, symmetric */
      hcci_real v = 0;
      for (j = 0; j < HCCI_N_Y; ++j)
        for (k = 0; k < HCCI_P; ++k) {
          const hcci_real* su = ws->Su + (j * HCCI_NS + k) * HCCI_ND;
          v += su[r] * Q1[k] * su[c];
        }
      qp->P[r * nv + c] = qp->P[c * nv + r] = 2 * v;
    }
  for (r = 0; r < HCCI_ND; ++r) qp->P[r * nv + r] += 2 * Q2[r % HCCI_NU];
  for (r = HCCI_ND; r < nv; ++r) qp->P[r * nv + r] = (hcci_real)HCCI_SOFT_L2;
  memset(qp->A, 0, (size_t)HCCI_NA * nv * sizeof(hcci_real));
  for (r = 0; r < HCCI_ND; ++r) /* the inputs' rows: u(k+i) - u(k-1) = the moves up to stage i */
    for (c = r % HCCI_NU; c <= r; c += HCCI_NU) qp->A[r * nv + c] = 1;
  row = HCCI_ND;
#if HCCI_K > 0
  for (set = 0, k = 0; set < HCCI_N_SETS; k += SET_SIZE[set], ++set)
    for (j = 0; j < HCCI_N_Y; ++j)
      for (r = k; r < k + SET_SIZE[set]; ++r, ++row) {
        const hcci_real* su = ws->Su + (j * HCCI_NS + ROW_SIG[r]) * HCCI_ND;
        for (c = 0; c < HCCI_ND; ++c) qp->A[row * nv + c] = ROW_SIGN[r] * su[c];
        if (soft) qp->A[row * nv + HCCI_ND + j * HCCI_NSL + ROW_SLACK[r]] = -1;
      }
#else
  (void)set, (void)j, (void)k, (void)row;
#endif
  qp->n = nv, qp->m = hcci_qp_rows(soft);
}

/* q, the bounds and the constant from the free response ws->free, the reference window R (Ny x p) and the
 * output offset d2 and back-off margin (n, each; NULL without the output-disturbance model). */
void hcci_qp_vectors(hcci_workspace* ws, int soft, const hcci_real* u_prev, const hcci_real* R, const hcci_real* d2,
                     const hcci_real* margin) {
  hcci_qp* qp = &ws->qp;
  const int nv = hcci_qp_nv(soft);
  hcci_real e[HCCI_N_Y * HCCI_P], cst = 0;
  int i, j, k, r, set, row;
  for (j = 0; j < HCCI_N_Y; ++j)
    for (k = 0; k < HCCI_P; ++k) {
      hcci_real y = ws->free[j * HCCI_NS + k] + (d2 ? d2[SIG[k]] : 0);
      e[j * HCCI_P + k] = R[j * HCCI_P + k] - y;
      cst += e[j * HCCI_P + k] * Q1[k] * e[j * HCCI_P + k];
    }
  qp->cst = cst;
  for (r = 0; r < HCCI_ND; ++r) {
    hcci_real v = 0;
    for (j = 0; j < HCCI_N_Y; ++j)
      for (k = 0; k < HCCI_P; ++k) v += ws->Su[(j * HCCI_NS + k) * HCCI_ND + r] * Q1[k] * e[j * HCCI_P + k];
    qp->q[r] = -2 * v;
    qp->bl[r] = DU_MIN[r % HCCI_NU], qp->bu[r] = DU_MAX[r % HCCI_NU]; /* simple bounds of the moves */
    qp->bl[nv + r] = UB_MIN[r % HCCI_NU] - u_prev[r % HCCI_NU];      /* the inputs' rows */
    qp->bu[nv + r] = UB_MAX[r % HCCI_NU] - u_prev[r % HCCI_NU];
  }
  for (i = HCCI_ND; i < nv; ++i) qp->q[i] = (hcci_real)HCCI_SOFT_L1, qp->bl[i] = 0, qp->bu[i] = (hcci_real)HCCI_INF;
  row = nv + HCCI_ND;
#if HCCI_K > 0
  for (set = 0, k = 0; set < HCCI_N_SETS; k += SET_SIZE[set], ++set)
    for (j = 0; j < HCCI_N_Y; ++j)
      for (r = k; r < k + SET_SIZE[set]; ++r, ++row) {
        int z = SIG[ROW_SIG[r]];
        hcci_real y = ws->free[j * HCCI_NS + ROW_SIG[r]] + (d2 ? d2[z] : 0);
        qp->bu[row] = ROW_SIGN[r] * (ROW_BOUND[r] - y) - (margin ? margin[z] : 0);
        qp->bl[row] = -(hcci_real)HCCI_INF;
      }
#else
  (void)set, (void)row;
#endif
}

/* The hard increment and input bounds' largest violation by the moves x over the control horizon, the input
 * applied (the first move clipped to its bounds, then to the box) and the size of that clip. */
void hcci_hard_and_input(const hcci_real* x, const hcci_real* u_prev, hcci_check* out) {
  hcci_real hard = 0, cum[HCCI_NU];
  int i;
  memset(cum, 0, sizeof cum);
  for (i = 0; i < HCCI_ND; ++i) {
    int a = i % HCCI_NU;
    hcci_real du = x[i], u;
    cum[a] += du;
    u = u_prev[a] + cum[a];
    if (du - DU_MAX[a] > hard) hard = du - DU_MAX[a];
    if (DU_MIN[a] - du > hard) hard = DU_MIN[a] - du;
    if (u - UB_MAX[a] > hard) hard = u - UB_MAX[a];
    if (UB_MIN[a] - u > hard) hard = UB_MIN[a] - u;
  }
  out->hard = hard;
  out->clip = 0;
  for (i = 0; i < HCCI_NU; ++i) {
    hcci_real du = x[i], u;
    du = du < DU_MIN[i] ? DU_MIN[i] : du > DU_MAX[i] ? DU_MAX[i] : du;
    u = u_prev[i] + du;
    u = u < UB_MIN[i] ? UB_MIN[i] : u > UB_MAX[i] ? UB_MAX[i] : u;
    out->u[i] = u;
    if (HCCI_ABS(u - (u_prev[i] + x[i])) > out->clip) out->clip = HCCI_ABS(u - (u_prev[i] + x[i]));
  }
}

/* The check of a solution (x, lam) on the QP held in ws->qp and the hard bounds (see hcci_check). */
void hcci_qp_check(const hcci_workspace* ws, const hcci_real* u_prev, hcci_check* out) {
  const hcci_qp* qp = &ws->qp;
  const int n = qp->n, m = qp->m;
  hcci_real res = 0, xPx = 0, qx = 0, hy = 0;
  int i, c, finite = 1;
  for (i = 0; i < n; ++i) finite &= isfinite(qp->x[i]) != 0;
  for (i = 0; i < m; ++i) {
    hcci_real v = 0;
    if (i < n) {
      v = qp->x[i];
    } else {
      const hcci_real* a = qp->A + (i - n) * n;
      for (c = 0; c < n; ++c) v += a[c] * qp->x[c];
    }
    if (qp->bu[i] < (hcci_real)HCCI_INF && v - qp->bu[i] > res) res = v - qp->bu[i];
    if (qp->bl[i] > -(hcci_real)HCCI_INF && qp->bl[i] - v > res) res = qp->bl[i] - v;
    hy += qp->lam[i] * (qp->lam[i] > 0 ? qp->bu[i] : qp->lam[i] < 0 ? qp->bl[i] : 0);
  }
  out->residual = finite ? res : (hcci_real)INFINITY;
  hcci_hard_and_input(qp->x, u_prev, out);
  if (!finite) out->hard = (hcci_real)INFINITY;
  for (i = 0; i < n; ++i) {
    hcci_real v = 0;
    for (c = 0; c < n; ++c) v += qp->P[i * n + c] * qp->x[c];
    xPx += qp->x[i] * v;
    qx += qp->q[i] * qp->x[i];
  }
  out->objective = (hcci_real)0.5 * xPx + qx + qp->cst;
  out->gap = HCCI_ABS(xPx + qx + hy);
  out->verified = finite && (out->residual > out->hard ? out->residual : out->hard) <= ws->verify_tol;
}

/* The warm start of the next cycle: each row's multiplier taken from the same row one stage on (the last stage
 * keeps its own), block by block in the order of the rows (moves, slacks, inputs, each bound row set). */
void hcci_qp_shift(const hcci_real* lam, int soft, hcci_real* warm) {
  int blocks[3 + HCCI_N_SETS][3], nb = 0, b, j, r, at = 0, set; /* (stages, rows per stage) */
  blocks[nb][0] = HCCI_N_U, blocks[nb++][1] = HCCI_NU;
  if (soft) blocks[nb][0] = HCCI_N_Y, blocks[nb++][1] = HCCI_NSL;
  blocks[nb][0] = HCCI_N_U, blocks[nb++][1] = HCCI_NU;
#if HCCI_K > 0
  for (set = 0; set < HCCI_N_SETS; ++set) blocks[nb][0] = HCCI_N_Y, blocks[nb++][1] = SET_SIZE[set];
#else
  (void)set;
#endif
  for (b = 0; b < nb; at += blocks[b][0] * blocks[b][1], ++b)
    for (j = 0; j < blocks[b][0]; ++j)
      for (r = 0; r < blocks[b][1]; ++r) {
        int from = (j + 1 < blocks[b][0] ? j + 1 : j) * blocks[b][1] + r;
        warm[at + j * blocks[b][1] + r] = lam[at + from];
      }
}

#if HCCI_SQP
/* The inputs over the horizon (Ny x m, stage by stage) of the moves x from u(k-1). */
void hcci_inputs(const hcci_real* u_prev, const hcci_real* x, hcci_real* U) {
  int j, a;
  for (a = 0; a < HCCI_NU; ++a) {
    hcci_real u = u_prev[a];
    for (j = 0; j < HCCI_N_Y; ++j) {
      if (j < HCCI_N_U) u += x[j * HCCI_NU + a];
      U[j * HCCI_NU + a] = u;
    }
  }
}

/* The NLP at the variables x (moves, then slacks): J_NL, and of its bound rows g(x) <= 0 the sum of the
 * violations max(g, 0) and max(0, max g), by simulating the ELM from x0 (hcci_mpc.problem.assembly's
 * nonlinear_cost_rows). */
void hcci_nl_eval(hcci_workspace* ws, int soft, const hcci_real* x0, const hcci_real* u_prev, const hcci_real* R,
                  const hcci_real* d2, const hcci_real* margin, const hcci_real* x, hcci_real* J, hcci_real* viol, hcci_real* g_max) {
  hcci_real z[HCCI_NZ], zn[HCCI_NZ], U[HCCI_N_Y * HCCI_NU], cost = 0, sum = 0, worst = 0;
  const casadi_real* arg[HCCI_SZ_ARG];
  casadi_real* res[HCCI_SZ_RES];
  int i, j, k, r, set, nv = hcci_qp_nv(soft);
  hcci_inputs(u_prev, x, U);
  memcpy(z, x0, sizeof z);
  for (j = 0; j < HCCI_N_Y; ++j) {
    arg[0] = z, arg[1] = U + j * HCCI_NU, res[0] = zn;
    elm_f(arg, res, ws->iw, ws->w, 0);
    memcpy(z, zn, sizeof z);
    for (k = 0; k < HCCI_NS; ++k) ws->free[j * HCCI_NS + k] = z[SIG[k]] + (d2 ? d2[SIG[k]] : 0); /* the signals Y */
  }
  for (j = 0; j < HCCI_N_Y; ++j)
    for (k = 0; k < HCCI_P; ++k) {
      hcci_real e = R[j * HCCI_P + k] - ws->free[j * HCCI_NS + k];
      cost += e * Q1[k] * e;
    }
  for (i = 0; i < HCCI_ND; ++i) cost += x[i] * Q2[i % HCCI_NU] * x[i];
  if (soft) {
    hcci_real l1 = 0, l2 = 0;
    for (i = HCCI_ND; i < nv; ++i) l1 += x[i], l2 += (hcci_real)(0.5 * HCCI_SOFT_L2) * x[i] * x[i];
    cost += (hcci_real)HCCI_SOFT_L1 * l1 + l2;
  }
#if HCCI_K > 0
  for (set = 0, k = 0; set < HCCI_N_SETS; k += SET_SIZE[set], ++set)
    for (j = 0; j < HCCI_N_Y; ++j)
      for (r = k; r < k + SET_SIZE[set]; ++r) {
        hcci_real g = ROW_SIGN[r] * (ws->free[j * HCCI_NS + ROW_SIG[r]] - ROW_BOUND[r]) + (margin ? margin[SIG[ROW_SIG[r]]] : 0);
        if (soft) g -= x[HCCI_ND + j * HCCI_NSL + ROW_SLACK[r]];
        if (g > 0) sum += g;
        if (g > worst) worst = g;
      }
#else
  (void)set, (void)r;
#endif
  *J = cost, *viol = sum, *g_max = worst;
}
#endif
