/* hcci_step.h: the HCCI engine's MPC as one C99 function per engine cycle (see hcci_step.c): the public API.
 *
 * Entry points (one workspace per controller, allocated by the caller, e.g. `static hcci_workspace ws;`):
 *   void   hcci_init(hcci_workspace* ws);       zero it: counters, warm starts, observer (a new closed loop)
 *   int    hcci_step(hcci_workspace* ws, const hcci_real* z, const hcci_real* u_prev, const hcci_real* R,
 *                    hcci_real* u, hcci_info* info);   one cycle; returns info->status, -1 for a foreign workspace
 *   int    hcci_set_qp_budget(hcci_workspace* ws, int max_iter, int fixed);   the QP solver's iteration cap per QP
 *                    (fixed: exactly max_iter, where the solver has such a mode); 0, or -1 if refused
 *   size_t hcci_workspace_size(void), hcci_info_size(void); unsigned long hcci_checksum(void);
 *   long   hcci_counter(const hcci_workspace* ws, int i);   counter i (HCCI_C_* in hcci_step_config.h)
 *   const char* hcci_qp_solver_name(void);     the QP solver this build links (hcci_qp_solver.h)
 *   int    hcci_set_deadline(hcci_workspace* ws, hcci_clock_fn clock, unsigned long budget);   the firmware's clock
 *                    (e.g. a read of the DWT cycle counter) and the step's budget in its ticks: a step that takes
 *                    longer counts an overrun (counter HCCI_C_OVERRUNS); clock NULL: none (the default)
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
 *
 * The workspace's layout (hcci_workspace.h) is included so that the caller can allocate it statically; its
 * fields are not part of the API.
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

/* ------------------------------------------------------------------ statuses (as the Python contract) */
enum { HCCI_SOLVED = 0, HCCI_MAX_ITER = 1, HCCI_INFEASIBLE = 2, HCCI_ERROR = 3, HCCI_BAD_INPUT = 4 };
enum { HCCI_APPLIED = 0, HCCI_FALLBACK_SOFT = 1, HCCI_FALLBACK_HOLD = 2 };
enum { HCCI_MEASURED = 0, HCCI_IMPLAUSIBLE = 1, HCCI_INNOVATION = 2 };

typedef unsigned long (*hcci_clock_fn)(void); /* a free-running tick counter the firmware provides */

#include "hcci_workspace.h"

typedef struct {
  int status, fallback, verified, measurement, iterations; /* iterations: the first attempt's (QP or SQP) */
  int soft_iterations; /* the soft re-solve's, when there was one (0 otherwise) */
  hcci_real violation, objective, primal_residual, duality_gap, clip;
  hcci_real du[HCCI_ND]; /* the applied solution's moves over the control horizon (0 on a hold) */
} hcci_info;

size_t hcci_workspace_size(void);
size_t hcci_info_size(void);
unsigned long hcci_checksum(void);
void hcci_init(hcci_workspace* ws);
int hcci_step(hcci_workspace* ws, const hcci_real* z, const hcci_real* u_prev, const hcci_real* R, hcci_real* u, hcci_info* info);
int hcci_set_qp_budget(hcci_workspace* ws, int max_iter, int fixed);
int hcci_set_deadline(hcci_workspace* ws, hcci_clock_fn clock, unsigned long budget);
unsigned long hcci_last_step_ticks(const hcci_workspace* ws); /* the last step's duration on that clock */
const char* hcci_qp_solver_name(void);
long hcci_counter(const hcci_workspace* ws, int i);
size_t hcci_arena_peak_bytes(const hcci_workspace* ws);
size_t hcci_arena_bytes(void);
#if HCCI_SQP
/* The SQP's QPs per cycle: max_iter, and change_max_iter on a cycle whose reference window differs from the last
 * (0: max_iter always); hcci_init sets HCCI_SQP_MAX_ITER and HCCI_SQP_CHANGE_MAX_ITER. 0, or -1 for a value below
 * 0 or 1. */
int hcci_set_budget(hcci_workspace* ws, int max_iter, int change_max_iter);
#endif
#endif
