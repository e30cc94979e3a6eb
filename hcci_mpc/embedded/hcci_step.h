/* hcci_step.h: the HCCI engine's MPC as one C99 function per engine cycle (see hcci_step.c).
 *
 * Entry points (one workspace per controller, allocated by the caller, e.g. `static hcci_workspace ws;`):
 *   void   hcci_init(hcci_workspace* ws);       zero it: counters, warm starts, observer (a new closed loop)
 *   int    hcci_step(hcci_workspace* ws, const hcci_real* z, const hcci_real* u_prev, const hcci_real* R,
 *                    hcci_real* u, hcci_info* info);   one cycle; returns info->status, -1 for a foreign workspace
 *   size_t hcci_workspace_size(void), hcci_info_size(void); unsigned long hcci_checksum(void);
 *   long   hcci_counter(const hcci_workspace* ws, int i);   counter i (HCCI_C_* below)
 *
 * Arrays (hcci_real: float with HCCI_SINGLE, else double):
 *   z[HCCI_NZ]      the measured outputs of cycle k: IMEP [bar], CA50 [deg aTDC], Pmax [bar], Rmax [bar/deg],
 *                   torque [N m], lambda [-]
 *   u_prev[HCCI_NU] the input applied at cycle k-1: FM [mg/cycle], EVC [deg aTDC], SOI [deg aTDC]
 *   R[HCCI_N_Y * HCCI_P]  the reference r(k+1..k+Ny) of the tracked outputs (IMEP, CA50), stage after stage
 *   u[HCCI_NU]      out: the input to apply at cycle k (inside the actuator box and the increment bounds)
 * Statuses: 0 solved, 1 max_iterations, 2 infeasible, 3 error, 4 bad input (held: nothing counted or changed).
 * Fallbacks: 0 none, 1 the soft-constrained re-solve was applied, 2 the previous input is held.
 * Measurement verdicts: 0 taken in, 1 implausible (outside the plausible range), 2 innovation too large.
 */
#ifndef HCCI_STEP_H
#define HCCI_STEP_H
#include <stddef.h>
#include "hcci_step_config.h"

#if HCCI_SINGLE
typedef float hcci_real;
#else
typedef double hcci_real;
#endif
#ifndef casadi_real
#define casadi_real hcci_real
#endif
#if HCCI_SINGLE
#define HCCI_ABS fabsf
#else
#define HCCI_ABS fabs
#endif
#ifndef casadi_int
#define casadi_int long long int
#endif
#define HCCI_NM (HCCI_NV + HCCI_NA) /* DAQP's rows: the simple bounds, then A's */
#define HCCI_LTV (HCCI_RTI || HCCI_SQP) /* linearized along a trajectory (the RTI's and the SQP's QP) */

/* ------------------------------------------------------------------ statuses (as the Python contract) */
enum { HCCI_SOLVED = 0, HCCI_MAX_ITER = 1, HCCI_INFEASIBLE = 2, HCCI_ERROR = 3, HCCI_BAD_INPUT = 4 };
enum { HCCI_APPLIED = 0, HCCI_FALLBACK_SOFT = 1, HCCI_FALLBACK_HOLD = 2 };
enum { HCCI_MEASURED = 0, HCCI_IMPLAUSIBLE = 1, HCCI_INNOVATION = 2 };

typedef struct {
  hcci_real P[HCCI_NV * HCCI_NV], A[HCCI_NA * HCCI_NV], q[HCCI_NV], cst; /* P row-major, A (na x nv) row-major */
  hcci_real bl[HCCI_NM], bu[HCCI_NM];                                    /* [simple bounds of x; A's rows] */
  hcci_real x[HCCI_NV], lam[HCCI_NM];                                    /* DAQP's solution and multipliers */
  int sense[HCCI_NM];
  int n, m; /* this problem's sizes (the hard or the soft QP) */
} hcci_qp;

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
#if HCCI_DUAL
  int dual_max_iter, dual_fixed; /* the dual method's budget (hcci_set_dual) */
#endif
  hcci_real verify_tol; /* the tolerance a candidate is verified to (the solver's, with HCCI_SLACK) */
  hcci_real w[HCCI_SZ_W];
  casadi_int iw[HCCI_SZ_IW];
  unsigned char arena[HCCI_ARENA_BYTES];
  size_t arena_peak;
} hcci_workspace;

typedef struct {
  int status, fallback, verified, measurement, iterations;
  hcci_real violation, objective, primal_residual, duality_gap, clip;
  hcci_real du[HCCI_ND]; /* the applied solution's moves over the control horizon (0 on a hold) */
} hcci_info;

/* The check of a solution (hcci_qp.c): the largest violation of the QP's rows and of the hard bounds, the
 * objective, the duality gap, the applied (clipped) input and the size of the clip. */
typedef struct {
  hcci_real residual, hard, objective, gap, u[HCCI_NU], clip;
  int verified;
  const hcci_real *x, *lam; /* the candidate and its multipliers (DAQP's rows) */
} hcci_check;

/* The QP's loops (hcci_qp.c), called by hcci_step.c. */
int hcci_qp_nv(int soft);
int hcci_qp_rows(int soft);
void hcci_elm_lin(hcci_workspace* ws, const hcci_real* x, const hcci_real* u, hcci_real* f, hcci_real* A, hcci_real* B);
void hcci_predict_lti(hcci_workspace* ws, const hcci_real* x, const hcci_real* u_prev);
#if HCCI_LTV
void hcci_predict_ltv(hcci_workspace* ws, const hcci_real* x_bar0, const hcci_real* U_bar, const hcci_real* u_prev);
#endif
void hcci_qp_matrices(hcci_workspace* ws, int soft);
void hcci_qp_vectors(hcci_workspace* ws, int soft, const hcci_real* u_prev, const hcci_real* R, const hcci_real* d2,
                     const hcci_real* margin);
void hcci_qp_check(const hcci_workspace* ws, const hcci_real* u_prev, hcci_check* out);
void hcci_hard_and_input(const hcci_real* x, const hcci_real* u_prev, hcci_check* out);
#if HCCI_SQP
void hcci_inputs(const hcci_real* u_prev, const hcci_real* x, hcci_real* U);
void hcci_nl_eval(hcci_workspace* ws, int soft, const hcci_real* x0, const hcci_real* u_prev, const hcci_real* R,
                  const hcci_real* d2, const hcci_real* margin, const hcci_real* x, hcci_real* J, hcci_real* viol, hcci_real* g_max);
/* The SQP's QPs per cycle: max_iter, and change_max_iter on a cycle whose reference window differs from the last
 * (0: max_iter always); hcci_init sets HCCI_SQP_MAX_ITER and 0. Returns 0, or -1 for a value below 0 or 1. */
int hcci_set_budget(hcci_workspace* ws, int max_iter, int change_max_iter);
#endif
void hcci_qp_shift(const hcci_real* lam, int soft, hcci_real* warm);
#if HCCI_DUAL
int hcci_dual_solve(hcci_workspace* ws, const hcci_real* warm, int max_iter, int fixed, int* iterations);
size_t hcci_dual_bytes(void);
/* The dual method's iterations per QP: up to max_iter to its tolerance, or exactly fixed_iterations (> 0: the
 * real-time mode; its candidates are verified to 1e-5, what a certified count guarantees). 0, or -1 if refused. */
int hcci_set_dual(hcci_workspace* ws, int max_iter, int fixed_iterations);
#endif

size_t hcci_workspace_size(void);
size_t hcci_info_size(void);
unsigned long hcci_checksum(void);
void hcci_init(hcci_workspace* ws);
int hcci_step(hcci_workspace* ws, const hcci_real* z, const hcci_real* u_prev, const hcci_real* R, hcci_real* u, hcci_info* info);
long hcci_counter(const hcci_workspace* ws, int i);
size_t hcci_arena_peak_bytes(const hcci_workspace* ws);
size_t hcci_arena_bytes(void);
#endif
