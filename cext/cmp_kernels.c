/*
 * cmp_kernels.c - the forward pass compiled once per instruction set, and the
 * dispatch between them.
 *
 * On x86-64 (GCC or Clang) the same source is compiled three times with
 * target attributes: AVX-512 (x86-64-v4), AVX2 + FMA (x86-64-v3) and the
 * build's baseline. cmp_model_init picks the best one the CPU has (or the one
 * asked for, so the tests can check every path on one machine). Elsewhere, on
 * aarch64 in particular, only the baseline exists and the compiler maps the
 * vector blocks onto NEON; a native build (-mcpu=native) tunes it further.
 * We dispatch by hand rather than with target_clones: GCC 12 has no
 * target_clones on aarch64, and a hand dispatch can be forced and tested.
 */
#include "cmp_internal.h"
#include "cmp_vmath.h"

/* baseline: 4 lanes (SSE2 on x86-64, NEON on aarch64) */
#define CMP_V cmp_v4
#define CMP_VI cmp_v4i
#define CMP_VL 4
#define CMP_NB 6
#define CMP_FN(name) cmp_##name##_base
#define CMP_TARGET
#include "cmp_forward_tmpl.h"
#undef CMP_V
#undef CMP_VI
#undef CMP_VL
#undef CMP_NB
#undef CMP_FN
#undef CMP_TARGET

#if defined(__x86_64__) && (defined(__GNUC__) || defined(__clang__))
#define CMP_HAVE_X86_CLONES 1
/* AVX2 + FMA: 8 lanes, 16 ymm registers: tiles of 6 vectors in two partial sums */
#define CMP_V cmp_v8
#define CMP_VI cmp_v8i
#define CMP_VL 8
#define CMP_NB 6
#define CMP_FN(name) cmp_##name##_avx2
#define CMP_TARGET __attribute__((target("avx2,fma")))
#include "cmp_forward_tmpl.h"
#undef CMP_V
#undef CMP_VI
#undef CMP_VL
#undef CMP_NB
#undef CMP_FN
#undef CMP_TARGET

/* AVX-512: 16 lanes, 32 zmm registers: tiles of up to 8 vectors */
#define CMP_V cmp_v16
#define CMP_VI cmp_v16i
#define CMP_VL 16
#define CMP_NB 8
#define CMP_FN(name) cmp_##name##_avx512
#define CMP_TARGET __attribute__((target("avx512f,avx512bw,avx512dq,avx512vl,avx2,fma")))
#include "cmp_forward_tmpl.h"
#undef CMP_V
#undef CMP_VI
#undef CMP_VL
#undef CMP_NB
#undef CMP_FN
#undef CMP_TARGET
#endif

int cmp_isa_available(cmp_isa isa) {
    switch (isa) {
    case CMP_ISA_AUTO:
    case CMP_ISA_BASELINE: return 1;
#ifdef CMP_HAVE_X86_CLONES
    case CMP_ISA_AVX2:
        __builtin_cpu_init();
        return __builtin_cpu_supports("avx2") && __builtin_cpu_supports("fma");
    case CMP_ISA_AVX512:
        __builtin_cpu_init();
        return __builtin_cpu_supports("avx512f") && __builtin_cpu_supports("avx512bw") &&
               __builtin_cpu_supports("avx512dq") && __builtin_cpu_supports("avx512vl");
#else
    case CMP_ISA_AVX2:
    case CMP_ISA_AVX512: return 0;
#endif
    }
    return 0;
}

const char *cmp_isa_name(cmp_isa isa) {
    static const char *const names[] = {
        [CMP_ISA_AUTO] = "auto",
        [CMP_ISA_BASELINE] = "baseline",
        [CMP_ISA_AVX2] = "avx2",
        [CMP_ISA_AVX512] = "avx512",
    };
    return (unsigned)isa < sizeof names / sizeof names[0] ? names[isa] : "unknown";
}

/* Resolve isa (AUTO to the best available) and return its forward pass. */
cmp_status cmp_select_forward(cmp_isa *isa, cmp_forward_fn *fn) {
    if (*isa == CMP_ISA_AUTO) {
        *isa = cmp_isa_available(CMP_ISA_AVX512) ? CMP_ISA_AVX512
               : cmp_isa_available(CMP_ISA_AVX2) ? CMP_ISA_AVX2
                                                 : CMP_ISA_BASELINE;
    }
    if (!cmp_isa_available(*isa)) return CMP_E_ISA;
    switch (*isa) {
#ifdef CMP_HAVE_X86_CLONES
    case CMP_ISA_AVX512: *fn = cmp_forward_avx512; return CMP_OK;
    case CMP_ISA_AVX2: *fn = cmp_forward_avx2; return CMP_OK;
#endif
    case CMP_ISA_BASELINE: *fn = cmp_forward_base; return CMP_OK;
    default: return CMP_E_ISA;
    }
}
