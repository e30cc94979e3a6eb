/* hcci_trace.h: a recorded closed loop of the host's double step (hcci_trace.c), row k = cycle k. */
#ifndef HCCI_TRACE_H
#define HCCI_TRACE_H
#include "hcci_step.h"
extern const int HCCI_TRACE_N;
extern const hcci_real HCCI_TRACE_Z[];      /* [N * HCCI_NZ] measurements */
extern const hcci_real HCCI_TRACE_U_PREV[]; /* [N * HCCI_NU] previous inputs */
extern const hcci_real HCCI_TRACE_R[];      /* [N * HCCI_N_Y * HCCI_P] reference windows */
extern const hcci_real HCCI_TRACE_U[];      /* [N * HCCI_NU] the moves the host's double step applied */
#endif
