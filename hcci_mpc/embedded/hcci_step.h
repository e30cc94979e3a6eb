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

/* ------------------------------------------------------------------ statuses (as the Python contract) */
enum { HCCI_SOLVED = 0, HCCI_MAX_ITER = 1, HCCI_INFEASIBLE = 2, HCCI_ERROR = 3, HCCI_BAD_INPUT = 4 };
enum { HCCI_APPLIED = 0, HCCI_FALLBACK_SOFT = 1, HCCI_FALLBACK_HOLD = 2 };
enum { HCCI_MEASURED = 0, HCCI_IMPLAUSIBLE = 1, HCCI_INNOVATION = 2 };

typedef struct {
  hcci_real P[HCCI_NV * HCCI_NV], Gt[HCCI_NV * HCCI_NC], q[HCCI_NV], h[HCCI_NC], cst;
  hcci_real x[HCCI_NV], y[HCCI_NC], lower[HCCI_NC];
  int sense[HCCI_NC];
  hcci_real warm[HCCI_NC];
  int has_warm;
} hcci_qp;

typedef struct {
  unsigned long checksum; /* HCCI_CHECKSUM: a workspace of another configuration is refused */
  hcci_qp qp[2];          /* [0] hard (or the soft problem in soft mode), [1] soft */
  hcci_real x_hat[HCCI_NZ], d_hat[HCCI_NZ], var[HCCI_NZ], margin[HCCI_NZ], x_last[HCCI_NZ];
  int started, in_row, n_taken;
  long counters[HCCI_N_COUNTERS];
#if HCCI_RTI
  hcci_real free0[HCCI_NFREE], Phi[HCCI_NFREE * HCCI_NZ], Su[HCCI_NFREE * HCCI_NU * HCCI_N_U], x_bar0[HCCI_NZ];
  hcci_real U_bar[HCCI_N_Y * HCCI_NU], last_u_prev[HCCI_NU], last_du[HCCI_NU * HCCI_N_U], lin_u[HCCI_NU];
  int plan_valid, lin_u_valid, mat_soft_ready;
#endif
  hcci_real w[HCCI_SZ_W];
  casadi_int iw[HCCI_SZ_IW];
  unsigned char arena[HCCI_ARENA_BYTES];
  size_t arena_peak;
} hcci_workspace;

typedef struct {
  int status, fallback, verified, measurement, iterations;
  hcci_real violation, objective, primal_residual, duality_gap, clip;
  hcci_real du[HCCI_NU * HCCI_N_U]; /* the applied solution's moves over the control horizon (0 on a hold) */
} hcci_info;


size_t hcci_workspace_size(void);
size_t hcci_info_size(void);
unsigned long hcci_checksum(void);
void hcci_init(hcci_workspace* ws);
int hcci_step(hcci_workspace* ws, const hcci_real* z, const hcci_real* u_prev, const hcci_real* R, hcci_real* u, hcci_info* info);
long hcci_counter(const hcci_workspace* ws, int i);
size_t hcci_arena_peak_bytes(const hcci_workspace* ws);
size_t hcci_arena_bytes(void);
#endif
