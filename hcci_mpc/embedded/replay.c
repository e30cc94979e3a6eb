/* replay.c: run the recorded trace (hcci_trace.c) through hcci_step and compare with the recorded moves.
 * Host: `./replay` prints the largest difference and exits 0 when it is within HCCI_REPLAY_TOL.
 * Firmware (-DHCCI_FIRMWARE): hcci_replay_init / hcci_replay_one(k) for an emulator to call and time one step at
 * a time; hcci_replay_entry runs the whole trace into hcci_replay_result (no I/O). */
#include <math.h>
#include "hcci_step.h"
#include "hcci_trace.h"

static hcci_workspace ws;
static hcci_info info;
hcci_real hcci_replay_u[HCCI_NU];
volatile hcci_real hcci_replay_result;

void hcci_replay_init(void) { hcci_init(&ws); }

int hcci_replay_one(int k) {
  return hcci_step(&ws, HCCI_TRACE_Z + k * HCCI_NZ, HCCI_TRACE_U_PREV + k * HCCI_NU, HCCI_TRACE_R + k * HCCI_N_Y * HCCI_P,
                   hcci_replay_u, &info);
}

/* The largest |u - recorded u| over the first n cycles (-1 if a step refused its input). */
hcci_real hcci_replay(int n) {
  hcci_real worst = 0;
  int k, i;
  hcci_replay_init();
  for (k = 0; k < n; ++k) {
    if (hcci_replay_one(k) == 4) return (hcci_real)-1;
    for (i = 0; i < HCCI_NU; ++i) {
      hcci_real e = (hcci_real)fabs((double)(hcci_replay_u[i] - HCCI_TRACE_U[k * HCCI_NU + i]));
      if (e > worst) worst = e;
    }
  }
  return worst;
}

#ifdef HCCI_FIRMWARE
void hcci_replay_entry(void) __attribute__((section(".text.hcci_replay_entry"), noreturn));
void hcci_replay_entry(void) {
  hcci_replay_result = hcci_replay(HCCI_TRACE_N);
  hcci_replay_one(0); /* keeps hcci_replay_one (the emulator's per-step entry) in the image */
  for (;;) {
  }
}
#else
#include <stdio.h>
int main(void) {
  hcci_real worst = hcci_replay(HCCI_TRACE_N);
  printf("replayed %d cycles: largest move difference %.3g (tolerance %.3g)\n", HCCI_TRACE_N, (double)worst, HCCI_REPLAY_TOL);
  return (worst >= 0 && worst <= (hcci_real)HCCI_REPLAY_TOL) ? 0 : 1;
}
#endif
