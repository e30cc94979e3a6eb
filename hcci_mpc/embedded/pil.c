/* pil.c: the processor-in-the-loop entry points of the exported step (hcci-mpc pil). Each engine cycle the
 * harness writes the cycle's measured outputs, the input applied last cycle and the reference window into
 * hcci_pil_z, hcci_pil_u_prev and hcci_pil_R, calls hcci_pil_step, and applies hcci_pil_u to the engine
 * (hcci_pil_info: the step's status, fallback, verification, measurement verdict and iterations). No I/O.
 * The step's clock is a memory-mapped tick counter at HCCI_PIL_CLOCK (the emulator's instruction count; on
 * silicon, the DWT cycle counter): with hcci_pil_deadline > 0 (ticks, set before hcci_pil_init) the step counts
 * its own overruns (HCCI_C_OVERRUNS). */
#include "hcci_step.h"

#define HCCI_PIL_CLOCK (*(volatile const unsigned long*)0x40000000UL)

static hcci_workspace ws;
hcci_real hcci_pil_z[HCCI_NZ], hcci_pil_u_prev[HCCI_NU], hcci_pil_R[HCCI_N_Y * HCCI_P], hcci_pil_u[HCCI_NU];
hcci_info hcci_pil_info;
unsigned long hcci_pil_deadline;

static unsigned long pil_clock(void) { return HCCI_PIL_CLOCK; }

void hcci_pil_init(void);
int hcci_pil_step(void);
long hcci_pil_counter(int i);
unsigned long hcci_pil_last_ticks(void);

void hcci_pil_init(void) {
  hcci_init(&ws);
  if (hcci_pil_deadline > 0) (void)hcci_set_deadline(&ws, pil_clock, hcci_pil_deadline);
}

int hcci_pil_step(void) { return hcci_step(&ws, hcci_pil_z, hcci_pil_u_prev, hcci_pil_R, hcci_pil_u, &hcci_pil_info); }

long hcci_pil_counter(int i) { return hcci_counter(&ws, i); }

unsigned long hcci_pil_last_ticks(void) { return hcci_last_step_ticks(&ws); }
