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

/*
 * CMP_BROADCAST0(v, vi_type, lanes): lane 0 of v in every lane, one broadcast instruction.
 * GCC's __builtin_shuffle takes a vector of indices (vi_type, all zeros); Clang has only
 * __builtin_shufflevector, whose indices are constants, one per lane (lanes: 4, 8 or 16,
 * a literal or a macro that expands to one). Both give the same vector.
 */
#if defined(__clang__)
#define CMP_ZEROS_4 0, 0, 0, 0
#define CMP_ZEROS_8 CMP_ZEROS_4, CMP_ZEROS_4
#define CMP_ZEROS_16 CMP_ZEROS_8, CMP_ZEROS_8
#define CMP_CAT_(a, b) a##b
#define CMP_CAT(a, b) CMP_CAT_(a, b)
#define CMP_BROADCAST0(v, vi_type, lanes) \
    __builtin_shufflevector((v), (v), CMP_CAT(CMP_ZEROS_, lanes))
#elif defined(__GNUC__)
#define CMP_BROADCAST0(v, vi_type, lanes) __builtin_shuffle((v), (vi_type){0})
#else
#error "cmp_vmath.h needs GCC or Clang (vector extensions)"
#endif

/*
 * CMP_TMPL_INLINE on the inline helpers of cmp_forward_tmpl.h: Clang checks the vector ABI
 * at every call, inlined or not, so a helper that passes a 32- or 64-byte vector carries its
 * caller's target attribute (CMP_TARGET of the instantiation, expanded where it is used).
 * GCC needs none, and without it its code is the same as before Clang was supported.
 */
#if defined(__clang__)
#define CMP_TMPL_INLINE CMP_INLINE CMP_TARGET
#else
#define CMP_TMPL_INLINE CMP_INLINE
#endif

#define CMP_SELU_ALPHA 1.6732632423543772848170429916717f
#define CMP_SELU_LAMBDA 1.0507009873554804934193349852946f

/* Scalar SELU for the thesis kernel. */
CMP_INLINE float cmp_selu_scalar(float x, float (*expf_fn)(float)) {
    return x > 0.0f ? CMP_SELU_LAMBDA * x : CMP_SELU_LAMBDA * CMP_SELU_ALPHA * (expf_fn(x) - 1.0f);
}

#endif /* CMP_VMATH_H */
