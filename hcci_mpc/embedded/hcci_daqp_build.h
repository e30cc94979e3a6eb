/* hcci_daqp_build.h: included first into each of DAQP's sources by the build (-include hcci_daqp_build.h), so that
 * a build with the wrong flags is refused, not silently slower or allocating:
 *   - without the allocator redirection (-Dmalloc=hcci_daqp_malloc ..., the Makefile's DEFS) DAQP would call the C
 *     library's heap (and the firmware link would need _sbrk): a compile-time error;
 *   - single precision (-DDAQP_SINGLE_PRECISION) without -fsingle-precision-constant would compute DAQP's double
 *     constants in software double on a single-precision FPU (measured +19 % median, +67 % p99 instructions): an
 *     error; its math is mapped to the float functions (daqp_single_math.h);
 *   - DAQP's objects define the marker of their precision, which hcci_qp_daqp.c references: DAQP compiled without
 *     this header, or in the other precision than the step, does not link (the missing symbol names the fault). */
#ifndef HCCI_DAQP_BUILD_H
#define HCCI_DAQP_BUILD_H
#ifndef malloc
#error "hcci: compile DAQP's sources with the Makefile's DEFS (-Dmalloc=hcci_daqp_malloc -Dcalloc=... -Dfree=... -Drealloc=...): the step allocates nothing"
#endif
#ifdef DAQP_SINGLE_PRECISION
typedef char hcci_daqp_single_needs_fsingle_precision_constant[(sizeof(1.0) == sizeof(float)) ? 1 : -1];
#include "daqp_single_math.h"
const int hcci_daqp_built_in_single_precision_with_the_makefiles_flags __attribute__((weak)) = 1;
#else
const int hcci_daqp_built_in_double_precision_with_the_makefiles_flags __attribute__((weak)) = 1;
#endif
#endif
