/*
 * cmp_vmath.h - vector types and constants shared by the kernels.
 *
 * Native vector widths: 16 lanes (one zmm register, AVX-512), 8 (one ymm, AVX2) and 4 (one
 * xmm under SSE2, one q register under NEON). Each forward pass is written once, in
 * cmp_forward_tmpl.h, and instantiated for the width of its instruction set; a width wider
 * than the hardware's would be split by the compiler through the stack.
 * No -ffast-math anywhere: NaN must survive every function so that a bad input shows up
 * as NaN rather than as a plausible number.
 */
#ifndef CMP_VMATH_H
#define CMP_VMATH_H

#include <stdint.h>
#include <string.h>

#include "cmp_rnn.h"

#define CMP_INLINE static inline __attribute__((always_inline))

typedef float cmp_v16 __attribute__((vector_size(64), aligned(64)));
typedef int32_t cmp_v16i __attribute__((vector_size(64), aligned(64)));
typedef float cmp_v8 __attribute__((vector_size(32), aligned(32)));
typedef int32_t cmp_v8i __attribute__((vector_size(32), aligned(32)));
typedef float cmp_v4 __attribute__((vector_size(16), aligned(16)));
typedef int32_t cmp_v4i __attribute__((vector_size(16), aligned(16)));

#define CMP_SELU_ALPHA 1.6732632423543772848170429916717f
#define CMP_SELU_LAMBDA 1.0507009873554804934193349852946f

/* Scalar SELU for the thesis kernel. */
CMP_INLINE float cmp_selu_scalar(float x, float (*expf_fn)(float)) {
    return x > 0.0f ? CMP_SELU_LAMBDA * x : CMP_SELU_LAMBDA * CMP_SELU_ALPHA * (expf_fn(x) - 1.0f);
}

#endif /* CMP_VMATH_H */
