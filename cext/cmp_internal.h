/* cmp_internal.h - shared between the C files of the library, not part of its API. */
#ifndef CMP_INTERNAL_H
#define CMP_INTERNAL_H

#include "cmp_rnn.h"

cmp_status cmp_select_forward(cmp_isa *isa, cmp_forward_fn *fn);

/* Floats rounded up to a whole number of 64-byte blocks. */
static inline size_t cmp_round_block(size_t n) {
    return (n + CMP_BLOCK - 1) / CMP_BLOCK * CMP_BLOCK;
}

/* Standardize one window (or copy it when it already is), 0 if it holds NaN/inf. */
int cmp_prepare_window(const cmp_model *m, const float *window, float *x_std, unsigned flags);
/* Physical outputs from standardized ones (or a copy when flags ask for standardized). */
void cmp_finish_output(const cmp_model *m, const float *y_std, float *out, unsigned flags);

#endif /* CMP_INTERNAL_H */
