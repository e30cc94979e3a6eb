/* hcci_qp_solver.h: the interface every QP solver of the C step implements, in a file of its own
 * (hcci_qp_daqp.c, hcci_qp_dual.c), after acados' QP solver configuration: one const table of functions.
 *
 * The step links exactly one solver: hcci_step_config.h names its table (HCCI_QP_SOLVER), written from the C-step
 * table of the Python package (hcci_mpc.embedded.steps). A new solver is one file defining its table and one row
 * there; hcci_step.c does not change.
 *
 * hcci_init gives every solver the cap HCCI_QP_MAX_ITER (hcci_step_config.h: the export's stated worst case).
 *
 *   budget_ok(b)      whether a budget (iteration cap, fixed count) is one this solver can run; 1 or 0
 *   tolerance(b)      what its candidates are verified to under budget b: its primal feasibility tolerance
 *                     plus the step's round-off slack HCCI_SLACK (folded at compile time: no double arithmetic)
 *   solve(qp, mem, b, warm, iterations)
 *                     solve qp (two-sided rows, hcci_workspace.h) from the warm multipliers `warm` (signed per
 *                     row as qp->lam; NULL: cold) within budget b, its scratch in mem; the solution in qp->x and
 *                     its multipliers in qp->lam; the iterations it took in *iterations. Returns a step status:
 *                     HCCI_SOLVED, HCCI_MAX_ITER (the cap reached, a candidate), HCCI_INFEASIBLE or HCCI_ERROR.
 */
#ifndef HCCI_QP_SOLVER_H
#define HCCI_QP_SOLVER_H
#include "hcci_step.h"

typedef struct {
  const char* name;
  int (*budget_ok)(const hcci_qp_budget* b);
  hcci_real (*tolerance)(const hcci_qp_budget* b);
  int (*solve)(hcci_qp* qp, hcci_qp_memory* mem, const hcci_qp_budget* b, const hcci_real* warm, int* iterations);
} hcci_qp_solver;

extern const hcci_qp_solver HCCI_QP_SOLVER; /* the one this build links (its name from hcci_step_config.h) */
extern const hcci_qp_solver hcci_qp_solver_daqp; /* the built-in ones, for a solver that builds on another */
extern const hcci_qp_solver hcci_qp_solver_dual;
#endif
