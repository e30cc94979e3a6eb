/* toy_qp_solver.c: a toy C QP solver of the C step (CONTRIBUTING, "A C step or a C QP solver"): DAQP with every
 * QP capped at 200 iterations, behind hcci_qp_solver.h. A real solver implements the three functions itself. */
#include "hcci_qp_solver.h"

static int toy_budget_ok(const hcci_qp_budget* b) { return hcci_qp_solver_daqp.budget_ok(b); }

static hcci_real toy_tolerance(const hcci_qp_budget* b) { return hcci_qp_solver_daqp.tolerance(b); }

static int toy_solve(hcci_qp* qp, hcci_qp_memory* mem, const hcci_qp_budget* b, const hcci_real* warm, int* iterations) {
  hcci_qp_budget capped = *b;
  if (capped.max_iter > 200) capped.max_iter = 200;
  return hcci_qp_solver_daqp.solve(qp, mem, &capped, warm, iterations);
}

const hcci_qp_solver hcci_qp_solver_toy = {"toy", toy_budget_ok, toy_tolerance, toy_solve};
