/* hcci_libm.c: the few C-library functions the single-precision firmware calls, for a freestanding build (a
 * toolchain without a C library, such as the ARM compiler wheel of the package index; `make m7 LIBC=none`), as much
 * firmware brings its own: expf, sqrtf, fabsf, fmaxf, fminf, and memcpy, memmove, memset, memcmp.
 *
 * expf: x = k ln2 + r with |r| <= ln2 / 2 (ln2 split in two, so the reduction is exact to float), e^r by its Taylor
 * polynomial of degree 7 (truncation below 2^-26 relative), scaled by 2^k through the exponent bits; within 2 ulp
 * of the correctly rounded value over the range where the result is normal (checked against the host's expf on
 * every float in [-87, 88.72] that is a multiple of 2^-10, and the last floats below the overflow:
 * tests/test_export_c.py). Outside: +inf above 88.72,
 * subnormals by a second scaling, 0 below -103.97, NaN for NaN. sqrtf is the FPU's square root (VSQRT.F32).
 */
#include <stddef.h>
#include <stdint.h>

/* the loops below must stay loops: GCC would otherwise turn them into calls of memcpy and memset themselves */
#pragma GCC optimize("no-tree-loop-distribute-patterns")

float expf(float x);
float sqrtf(float x);
float fabsf(float x);
float fmaxf(float a, float b);
float fminf(float a, float b);
void* memcpy(void* dst, const void* src, size_t n);
void* memmove(void* dst, const void* src, size_t n);
void* memset(void* dst, int c, size_t n);
int memcmp(const void* a, const void* b, size_t n);

typedef union {
  uint32_t u;
  float f;
} hcci_bits; /* a float's bits (type punning through a union: defined in C99) */

static float from_bits(uint32_t u) {
  hcci_bits v;
  v.u = u;
  return v.f;
}

static uint32_t to_bits(float f) {
  hcci_bits v;
  v.f = f;
  return v.u;
}

float expf(float x) {
  const float inv_ln2 = 1.44269502163f, ln2_hi = 0.693145751953125f, ln2_lo = 1.42860682030941723e-06f;
  float r, p;
  int k;
  if (x != x) return x;
  if (x > 88.72283935546875f) return from_bits(0x7F800000u);
  if (x < -103.972084045410f) return 0.0f;
  k = (int)(x * inv_ln2 + (x < 0.0f ? -0.5f : 0.5f));
  r = (x - (float)k * ln2_hi) - (float)k * ln2_lo;
  p = 1.0f + r * (1.0f + r * (0.5f + r * (1.0f / 6 + r * (1.0f / 24 + r * (1.0f / 120 + r * (1.0f / 720 + r * (1.0f / 5040)))))));
  if (k > 127) return p * from_bits(0x7F000000u) * 2.0f; /* 2^128 is not a float: 2^127 2 (x up to 88.72) */
  if (k >= -126) return p * from_bits((uint32_t)(k + 127) << 23);
  return p * from_bits((uint32_t)(k + 126 + 127) << 23) * from_bits(1u << 23); /* 2^(k+126) 2^-126: subnormal */
}

float sqrtf(float x) {
#if defined(__ARM_FP)
  float r;
  __asm__("vsqrt.f32 %0, %1" : "=t"(r) : "t"(x));
  return r;
#else /* a host build of this file (its test) */
  return __builtin_sqrtf(x);
#endif
}

float fabsf(float x) { return from_bits(to_bits(x) & 0x7FFFFFFFu); }

float fmaxf(float a, float b) { return a != a ? b : b != b ? a : a > b ? a : b; }

float fminf(float a, float b) { return a != a ? b : b != b ? a : a < b ? a : b; }

void* memcpy(void* dst, const void* src, size_t n) {
  unsigned char* d = (unsigned char*)dst;
  const unsigned char* s = (const unsigned char*)src;
  if ((((uintptr_t)d | (uintptr_t)s) & 3u) == 0u) { /* aligned: a word at a time */
    for (; n >= 4u; n -= 4u, d += 4, s += 4) *(uint32_t*)(void*)d = *(const uint32_t*)(const void*)s;
  }
  for (; n > 0u; --n) *d++ = *s++;
  return dst;
}

void* memmove(void* dst, const void* src, size_t n) {
  unsigned char* d = (unsigned char*)dst;
  const unsigned char* s = (const unsigned char*)src;
  if (d == s || n == 0u) return dst;
  if (d < s || d >= s + n) return memcpy(dst, src, n);
  while (n-- > 0u) d[n] = s[n]; /* overlapping, destination after the source: backwards */
  return dst;
}

void* memset(void* dst, int c, size_t n) {
  unsigned char* d = (unsigned char*)dst;
  const unsigned char b = (unsigned char)c;
  if ((((uintptr_t)d) & 3u) == 0u) {
    const uint32_t w = 0x01010101u * b;
    for (; n >= 4u; n -= 4u, d += 4) *(uint32_t*)(void*)d = w;
  }
  for (; n > 0u; --n) *d++ = b;
  return dst;
}

int memcmp(const void* a, const void* b, size_t n) {
  const unsigned char *p = (const unsigned char*)a, *q = (const unsigned char*)b;
  for (; n > 0u; --n, ++p, ++q)
    if (*p != *q) return *p < *q ? -1 : 1;
  return 0;
}
