/* hcci_internal.h: what the C step's own files share (not the API): the check of a candidate, the QP's loops
 * (hcci_qp.c) and the generated model functions' signature. */
#ifndef HCCI_INTERNAL_H
#define HCCI_INTERNAL_H
#include "hcci_step.h"

#ifndef casadi_real
#define casadi_real hcci_real
#endif
#if HCCI_SINGLE
#define HCCI_ABS fabsf
#else
#define HCCI_ABS fabs
#endif
/* A generated function (CasADi): its arg / res arrays have CasADi's sizes (sz_arg, sz_res). */
#define HCCI_GEN(f) int f(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem)

/* The check of a solution (hcci_qp.c): the largest violation of the QP's rows and of the hard bounds, the
 * objective, the duality gap, the applied (clipped) input and the size of the clip. */
typedef struct {
  hcci_real residual, hard, objective, gap, u[HCCI_NU], clip;
  int verified;
  const hcci_real *x, *lam; /* the candidate and its multipliers (the QP's two-sided rows) */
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
#endif
void hcci_qp_shift(const hcci_real* lam, int soft, hcci_real* warm);
#endif
