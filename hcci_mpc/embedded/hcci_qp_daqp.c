/* hcci_qp_daqp.c: DAQP (from the sources of its pinned release) as the C step's QP solver (hcci_qp_solver.h).
 *
 * DAQP allocates its working memory per solve; here every allocation is drawn from an arena in the solver's
 * memory (hcci_qp_memory), reset at each solve: DAQP's malloc, calloc, free and realloc are compiled as the
 * hcci_daqp_* functions below (DAQP's objects are built with -Dmalloc=hcci_daqp_malloc ...), nothing reaches
 * the C library's heap. The arena is reached through the file's statics while a solve runs: one solve at a time.
 * DAQP's exit flags are mapped to the step's statuses by name (DAQP_EXIT_*, its constants.h).
 */
#include <string.h>

#include "api.h"
#include "hcci_qp_solver.h"

/* DAQP's objects carry the marker of the precision they were built in (hcci_daqp_build.h): the step's must match */
#if HCCI_SINGLE
#ifndef DAQP_SINGLE_PRECISION
#error "hcci: a single-precision step (HCCI_SINGLE) needs -DDAQP_SINGLE_PRECISION (the Makefile's DEFS)"
#endif
extern const int hcci_daqp_built_in_single_precision_with_the_makefiles_flags;
#define HCCI_DAQP_MARKER hcci_daqp_built_in_single_precision_with_the_makefiles_flags
#else
extern const int hcci_daqp_built_in_double_precision_with_the_makefiles_flags;
#define HCCI_DAQP_MARKER hcci_daqp_built_in_double_precision_with_the_makefiles_flags
#endif

static unsigned char* hcci_arena_base;
static size_t hcci_arena_size, hcci_arena_used, hcci_arena_peak;
static int hcci_arena_failed;

void* hcci_daqp_malloc(size_t n);
void* hcci_daqp_calloc(size_t count, size_t n);
void hcci_daqp_free(void* p);
void* hcci_daqp_realloc(void* p, size_t n);

void* hcci_daqp_malloc(size_t n) {
  size_t at = (hcci_arena_used + 15u) & ~(size_t)15u;
  if (hcci_arena_base == NULL || at + n > hcci_arena_size) {
    hcci_arena_failed = 1;
    return NULL;
  }
  hcci_arena_used = at + n;
  if (hcci_arena_used > hcci_arena_peak) hcci_arena_peak = hcci_arena_used;
  return hcci_arena_base + at;
}
void* hcci_daqp_calloc(size_t count, size_t n) {
  void* p = hcci_daqp_malloc(count * n);
  if (p != NULL) memset(p, 0, count * n);
  return p;
}
void hcci_daqp_free(void* p) { (void)p; } /* the arena is reset as a whole at each solve */
void* hcci_daqp_realloc(void* p, size_t n) {
  (void)p;
  (void)n;
  hcci_arena_failed = 1;
  return NULL;
}

/* DAQP's exit flags (constants.h) and the step status each one is; any other flag is HCCI_ERROR. */
static const struct {
  int exitflag, status;
} HCCI_DAQP_STATUS[] = {
    {DAQP_EXIT_OPTIMAL, HCCI_SOLVED},      {DAQP_EXIT_SOFT_OPTIMAL, HCCI_SOLVED}, {DAQP_EXIT_INFEASIBLE, HCCI_INFEASIBLE},
    {DAQP_EXIT_ITERLIMIT, HCCI_MAX_ITER}, {DAQP_EXIT_TIMELIMIT, HCCI_MAX_ITER},
};

static int hcci_daqp_status(int exitflag) {
  size_t i;
  for (i = 0; i < sizeof HCCI_DAQP_STATUS / sizeof HCCI_DAQP_STATUS[0]; ++i)
    if (HCCI_DAQP_STATUS[i].exitflag == exitflag) return HCCI_DAQP_STATUS[i].status;
  return HCCI_ERROR;
}

static int hcci_daqp_budget_ok(const hcci_qp_budget* b) { return b->max_iter >= 1 && !b->fixed; }

static hcci_real hcci_daqp_tolerance(const hcci_qp_budget* b) {
  (void)b;
  return (hcci_real)(HCCI_PRIMAL_TOL + HCCI_SLACK);
}

/* DAQP on the QP (the variables' bounds simple), each warm multiplier's sign its row's active side. */
static int hcci_daqp_solve(hcci_qp* qp, hcci_qp_memory* mem, const hcci_qp_budget* b, const hcci_real* warm, int* iterations) {
  int i;
  DAQPProblem prob;
  DAQPSettings settings;
  DAQPResult res;
  for (i = 0; i < qp->m; ++i) qp->sense[i] = !warm ? 0 : warm[i] > 0 ? DAQP_ACTIVE : warm[i] < 0 ? DAQP_ACTIVE | DAQP_LOWER : 0;
  prob.n = qp->n, prob.m = qp->m, prob.ms = qp->n, prob.H = qp->P, prob.f = qp->q, prob.A = qp->A, prob.bupper = qp->bu;
  prob.blower = qp->bl, prob.sense = qp->sense, prob.break_points = NULL, prob.nh = 0, prob.problem_type = 0;
  daqp_default_settings(&settings);
  settings.primal_tol = (c_float)HCCI_PRIMAL_TOL;
  settings.iter_limit = b->max_iter;
  memset(&res, 0, sizeof res);
  res.x = qp->x, res.lam = qp->lam;
  hcci_arena_base = mem->arena, hcci_arena_size = sizeof mem->arena, hcci_arena_used = 0, hcci_arena_failed = !HCCI_DAQP_MARKER;
  hcci_arena_peak = mem->peak;
  daqp_quadprog(&res, &prob, &settings);
  mem->peak = hcci_arena_peak;
  hcci_arena_base = NULL;
  *iterations = res.iter;
  return hcci_arena_failed ? HCCI_ERROR : hcci_daqp_status(res.exitflag);
}

const hcci_qp_solver hcci_qp_solver_daqp = {"daqp", hcci_daqp_budget_ok, hcci_daqp_tolerance, hcci_daqp_solve};
