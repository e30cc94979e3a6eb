/* hcci_workspace.h: the layout of the C step's workspace (included by hcci_step.h for static allocation; its
 * fields are internal: only hcci_step.c, hcci_qp.c and the QP solvers read them). */
#ifndef HCCI_WORKSPACE_H
#define HCCI_WORKSPACE_H
#ifndef casadi_int
#define casadi_int long long int
#endif
#define HCCI_NM (HCCI_NV + HCCI_NA) /* the QP's two-sided rows: the simple bounds, then A's */
#define HCCI_LTV (HCCI_RTI || HCCI_SQP) /* linearized along a trajectory (the RTI's and the SQP's QP) */

/* One QP in two-sided form: min 1/2 x'Px + q'x, bl <= [x; A x] <= bu (the variables' bounds first). */
typedef struct {
  hcci_real P[HCCI_NV * HCCI_NV], A[HCCI_NA * HCCI_NV], q[HCCI_NV], cst; /* P row-major, A (na x nv) row-major */
  hcci_real bl[HCCI_NM], bu[HCCI_NM];                                    /* [simple bounds of x; A's rows] */
  hcci_real x[HCCI_NV], lam[HCCI_NM]; /* the solution and its multipliers (> 0: upper side active, < 0: lower) */
  int sense[HCCI_NM];
  int n, m; /* this problem's sizes (the hard or the soft QP) */
} hcci_qp;

/* The QP solver's budget: its iteration cap per QP (the step's worst case is bounded by it) and, for a solver
 * with such a mode, exactly that many iterations. */
typedef struct {
  int max_iter, fixed;
} hcci_qp_budget;

/* The QP solver's memory: its scratch (DAQP's allocations, the dual method's arrays) and the peak used. */
typedef struct {
  unsigned char arena[HCCI_ARENA_BYTES];
  size_t peak;
} hcci_qp_memory;

typedef struct {
  unsigned long checksum; /* HCCI_CHECKSUM: a workspace of another configuration is refused */
  hcci_qp qp;             /* the QP of this attempt (the hard one, or the soft one after it) */
  hcci_real warm[2][HCCI_NM];  /* the shifted multipliers of the last applied solution, per problem */
  int has_warm[2];
  hcci_real free[HCCI_NFREE], Su[HCCI_NFREE * HCCI_ND]; /* predicted signals at dU = 0, their sensitivity to dU */
  hcci_real x_hat[HCCI_NZ], d_hat[HCCI_NZ], var[HCCI_NZ], margin[HCCI_NZ], x_last[HCCI_NZ];
  int started, in_row, n_taken;
  long counters[HCCI_N_COUNTERS];
#if HCCI_LTV
  hcci_real free0[HCCI_NFREE], PhiS[HCCI_NFREE * HCCI_NZ], M[HCCI_NZ * HCCI_ND], x_bar0[HCCI_NZ];
  hcci_real U_bar[HCCI_N_Y * HCCI_NU], last_u_prev[HCCI_NU], last_du[HCCI_ND], lin_u[HCCI_NU];
  int plan_valid, lin_u_valid;
#endif
#if HCCI_SQP
  hcci_real warm_x[2][HCCI_NV];                  /* the shifted moves (and slacks) of the last applied solution */
  hcci_real sqp_x[HCCI_NV], sqp_xt[HCCI_NV], sqp_lam[HCCI_NM], last_R[HCCI_N_Y * HCCI_P];
  int max_iter, change_max_iter, cycle_max_iter, has_last_R; /* the SQP's budget (hcci_set_budget) */
#endif
  hcci_qp_budget qp_budget; /* the QP solver's (hcci_set_qp_budget) */
  hcci_clock_fn clock;      /* the firmware's clock and the step's budget in its ticks (hcci_set_deadline) */
  unsigned long deadline, last_ticks; /* the budget; the last step's duration in ticks (0 without a clock) */
  hcci_real verify_tol;     /* the tolerance a candidate is verified to (the solver's, with HCCI_SLACK) */
  hcci_real w[HCCI_SZ_W];
  casadi_int iw[HCCI_SZ_IW];
  hcci_qp_memory qp_mem;
} hcci_workspace;
#endif
