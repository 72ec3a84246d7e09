/*
 * cmp_thesis.c - the thesis' Algorithm 2, kept as the baseline.
 *
 * As the thesis describes it: weights in one-dimensional arrays in their
 * natural [output][input] layout, the FIFO filled, the recurrent values reset
 * to zero, then for every history step every node's SELU over the input and
 * recurrent sums, and the output layer computed at every step (only the last
 * one is used). Plain scalar loops; libm's expf. The index typos of the
 * printed listing are fixed: the input sum runs over X_{i,k} w_{j,k}, the
 * recurrent sum over O^r_k w^r_{j,k}, and the output sum over O^h_h w^o_{l,h}.
 * It is compiled with the same flags as the fast kernel, without dispatch.
 */
#include <math.h>
#include <string.h>

#include "cmp_internal.h"
#include "cmp_vmath.h"

static float act(float x, cmp_act a) { return a == CMP_ACT_SELU ? cmp_selu_scalar(x, expf) : x; }

cmp_status cmp_predict_thesis(const cmp_model *m, const float *windows, size_t batch, float *out,
                              float *work, unsigned flags) {
    if (!m || !windows || !out || !work) return CMP_E_NULL;
    if (m->spec.arch != CMP_ARCH_RNN || m->spec.n_layers != 1 || !m->raw_W_in) return CMP_E_ARCH;
    const int T = m->spec.n_hist, n = m->spec.hidden[0];
    const float *wi = m->raw_W_in, *wr = m->raw_W_rec, *br = m->raw_b, *wo = m->raw_out_W;
    float *fifo = work;
    float *O_r = fifo + cmp_round_block((size_t)T * CMP_N_IN);
    float *O_h = O_r + cmp_round_block((size_t)n);
    float *O_o = O_h + cmp_round_block((size_t)n);
    for (size_t b = 0; b < batch; b++) {
        float *o = out + b * CMP_N_OUT;
        /* The FIFO: windows of a batch are independent, so the whole window is
         * shifted in (the streaming use shifts one row; the work is the same). */
        if (!cmp_prepare_window(m, windows + b * (size_t)T * CMP_N_IN, fifo, flags)) {
            for (int l = 0; l < CMP_N_OUT; l++) o[l] = NAN;
            continue;
        }
        for (int j = 0; j < n; j++) O_r[j] = 0.0f;
        for (int i = 0; i < T; i++) {
            const float *X = fifo + (size_t)i * CMP_N_IN;
            for (int j = 0; j < n; j++) {
                float sum = 0.0f;
                for (int k = 0; k < CMP_N_IN; k++) sum += X[k] * wi[j * CMP_N_IN + k];
                for (int k = 0; k < n; k++) sum += O_r[k] * wr[j * n + k];
                O_h[j] = act(sum + br[j], m->spec.activation);
            }
            for (int l = 0; l < CMP_N_OUT; l++) {
                float sum = 0.0f;
                for (int h = 0; h < n; h++) sum += O_h[h] * wo[l * n + h];
                O_o[l] = act(sum + m->bo[l], m->spec.output_activation);
            }
            memcpy(O_r, O_h, sizeof(float) * (size_t)n);
        }
        cmp_finish_output(m, O_o, o, flags);
    }
    return CMP_OK;
}
