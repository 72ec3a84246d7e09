/*
 * cmp_model.c - validating and packing a model, and batch prediction.
 */
#include <math.h>
#include <string.h>

#include "cmp_internal.h"

const char *cmp_status_str(cmp_status s) {
    static const char *const text[CMP_STATUS_COUNT] = {
        [CMP_OK] = "ok",
        [CMP_E_NULL] = "a required pointer is NULL",
        [CMP_E_ARCH] = "unknown architecture, or one this kernel does not run",
        [CMP_E_SHAPE] = "n_hist, the layer count or a layer width is out of range",
        [CMP_E_ACTIVATION] = "unknown activation",
        [CMP_E_NONFINITE] = "a weight or standardization value is NaN or infinite",
        [CMP_E_STD] = "a standardization std is not positive",
        [CMP_E_BUFFER] = "a buffer is too small or not 64-byte aligned",
        [CMP_E_MOTOR] = "motor index out of range",
        [CMP_E_ISA] = "that instruction set is not available on this CPU or build",
        [CMP_E_OPTION] = "a stream option is out of range (closed_loop mask 0..15, finite anchor_throttle)",
    };
    return (unsigned)s < CMP_STATUS_COUNT && text[s] ? text[s] : "unknown status";
}

static int gates_of(cmp_arch arch) { return arch == CMP_ARCH_LSTM ? 4 : 1; }

static int layer_inputs(const cmp_spec *s, int l) {
    if (l > 0) return s->hidden[l - 1];
    return s->arch == CMP_ARCH_NN ? 1 + CMP_N_X * s->n_hist : CMP_N_IN;
}

static int keeps_raw(const cmp_spec *s) { return s->arch == CMP_ARCH_RNN && s->n_layers == 1; }

static cmp_status check_spec(const cmp_spec *s) {
    if (!s) return CMP_E_NULL;
    if (s->arch != CMP_ARCH_RNN && s->arch != CMP_ARCH_LSTM && s->arch != CMP_ARCH_NN)
        return CMP_E_ARCH;
    if (s->n_hist < 1 || s->n_hist > CMP_MAX_HIST) return CMP_E_SHAPE;
    if (s->n_layers < 1 || s->n_layers > CMP_MAX_LAYERS) return CMP_E_SHAPE;
    for (int l = 0; l < s->n_layers; l++)
        if (s->hidden[l] < 1 || s->hidden[l] > CMP_MAX_WIDTH) return CMP_E_SHAPE;
    if ((s->activation != CMP_ACT_LINEAR && s->activation != CMP_ACT_SELU) ||
        (s->output_activation != CMP_ACT_LINEAR && s->output_activation != CMP_ACT_SELU))
        return CMP_E_ACTIVATION;
    if (!s->out_W || !s->out_b || !s->x_mean || !s->x_std || !s->y_mean || !s->y_std)
        return CMP_E_NULL;
    for (int l = 0; l < s->n_layers; l++) {
        if (!s->W_in[l] || !s->b[l]) return CMP_E_NULL;
        if (s->arch != CMP_ARCH_NN && !s->W_rec[l]) return CMP_E_NULL;
    }
    return CMP_OK;
}

static int all_finite(const float *p, size_t n) {
    for (size_t i = 0; i < n; i++)
        if (!isfinite(p[i])) return 0;
    return 1;
}

size_t cmp_model_arena_floats(const cmp_spec *s, cmp_status *err) {
    cmp_status st = check_spec(s);
    if (err) *err = st;
    if (st != CMP_OK) return 0;
    const int G = gates_of(s->arch);
    size_t total = 0;
    for (int l = 0; l < s->n_layers; l++) {
        const size_t width = (size_t)G * cmp_round_block((size_t)s->hidden[l]);
        total += (size_t)layer_inputs(s, l) * width + width;      /* Wi, bias */
        if (s->arch != CMP_ARCH_NN) total += (size_t)s->hidden[l] * width; /* Wr */
    }
    const size_t n_last = (size_t)s->hidden[s->n_layers - 1];
    total += CMP_N_OUT * cmp_round_block(n_last);
    if (keeps_raw(s)) {
        const size_t n = (size_t)s->hidden[0];
        total += cmp_round_block(n * CMP_N_IN) + cmp_round_block(n * n) + cmp_round_block(n) +
                 cmp_round_block(CMP_N_OUT * n);
    }
    return total;
}

/* Transpose a file-layout matrix (rows x cols, row r = output r) into packed
 * (cols x width) with output r of gate g at column g * n_pad + r % n. */
static void pack_transposed(float *dst, const float *src, int rows, int cols, int n, int n_pad,
                            int width) {
    memset(dst, 0, sizeof(float) * (size_t)cols * width);
    for (int r = 0; r < rows; r++) {
        const int col = (r / n) * n_pad + r % n;
        for (int k = 0; k < cols; k++) dst[(size_t)k * width + col] = src[(size_t)r * cols + k];
    }
}

cmp_status cmp_model_init(cmp_model *m, const cmp_spec *s, float *arena, size_t arena_floats,
                          cmp_isa isa) {
    if (!m || !arena) return CMP_E_NULL;
    cmp_status st;
    const size_t need = cmp_model_arena_floats(s, &st);
    if (st != CMP_OK) return st;
    if (arena_floats < need || ((uintptr_t)arena % CMP_ALIGN_BYTES) != 0) return CMP_E_BUFFER;

    const int G = gates_of(s->arch);
    for (int l = 0; l < s->n_layers; l++) {
        const size_t rows = (size_t)G * s->hidden[l];
        if (!all_finite(s->W_in[l], rows * layer_inputs(s, l)) || !all_finite(s->b[l], rows))
            return CMP_E_NONFINITE;
        if (s->arch != CMP_ARCH_NN && !all_finite(s->W_rec[l], rows * s->hidden[l]))
            return CMP_E_NONFINITE;
    }
    const int n_last = s->hidden[s->n_layers - 1];
    if (!all_finite(s->out_W, (size_t)CMP_N_OUT * n_last) || !all_finite(s->out_b, CMP_N_OUT) ||
        !all_finite(s->x_mean, CMP_N_IN) || !all_finite(s->x_std, CMP_N_IN) ||
        !all_finite(s->y_mean, CMP_N_OUT) || !all_finite(s->y_std, CMP_N_OUT))
        return CMP_E_NONFINITE;
    for (int i = 0; i < CMP_N_IN; i++)
        if (!(s->x_std[i] > 0.0f)) return CMP_E_STD;
    for (int i = 0; i < CMP_N_OUT; i++)
        if (!(s->y_std[i] > 0.0f)) return CMP_E_STD;

    cmp_forward_fn fn = 0;
    st = cmp_select_forward(&isa, &fn);
    if (st != CMP_OK) return st;

    memset(m, 0, sizeof *m);
    m->spec = *s;
    m->isa = isa;
    m->forward = fn;
    float *p = arena;
    int max_pad = 0;
    for (int l = 0; l < s->n_layers; l++) {
        const int n = s->hidden[l], np = (int)cmp_round_block((size_t)n), width = G * np;
        const int K = layer_inputs(s, l);
        m->n_in[l] = K;
        m->n_pad[l] = np;
        if (np > max_pad) max_pad = np;
        m->Wi[l] = p;
        pack_transposed(p, s->W_in[l], G * n, K, n, np, width);
        p += (size_t)K * width;
        if (s->arch != CMP_ARCH_NN) {
            m->Wr[l] = p;
            pack_transposed(p, s->W_rec[l], G * n, n, n, np, width);
            p += (size_t)n * width;
        }
        m->bias[l] = p;
        memset(p, 0, sizeof(float) * width);
        for (int r = 0; r < G * n; r++) p[(r / n) * np + r % n] = s->b[l][r];
        p += width;
    }
    m->max_pad = max_pad;
    const int np_last = m->n_pad[s->n_layers - 1];
    m->Wo = p;
    memset(p, 0, sizeof(float) * CMP_N_OUT * np_last);
    for (int o = 0; o < CMP_N_OUT; o++)
        memcpy(p + (size_t)o * np_last, s->out_W + (size_t)o * n_last, sizeof(float) * n_last);
    p += (size_t)CMP_N_OUT * np_last;
    if (keeps_raw(s)) {
        const size_t n = (size_t)s->hidden[0];
        m->raw_W_in = p;
        memcpy(p, s->W_in[0], sizeof(float) * n * CMP_N_IN);
        p += cmp_round_block(n * CMP_N_IN);
        m->raw_W_rec = p;
        memcpy(p, s->W_rec[0], sizeof(float) * n * n);
        p += cmp_round_block(n * n);
        m->raw_b = p;
        memcpy(p, s->b[0], sizeof(float) * n);
        p += cmp_round_block(n);
        m->raw_out_W = p;
        memcpy(p, s->out_W, sizeof(float) * CMP_N_OUT * n);
        p += cmp_round_block(CMP_N_OUT * n);
    }
    memcpy(m->bo, s->out_b, sizeof m->bo);
    memcpy(m->x_mean, s->x_mean, sizeof m->x_mean);
    memcpy(m->x_std, s->x_std, sizeof m->x_std);
    memcpy(m->y_mean, s->y_mean, sizeof m->y_mean);
    memcpy(m->y_std, s->y_std, sizeof m->y_std);
    /* the caller's pointers are not kept: the packed copy is all we use */
    for (int l = 0; l < CMP_MAX_LAYERS; l++) m->spec.W_in[l] = m->spec.W_rec[l] = m->spec.b[l] = 0;
    m->spec.out_W = m->spec.out_b = 0;
    m->spec.x_mean = m->x_mean;
    m->spec.x_std = m->x_std;
    m->spec.y_mean = m->y_mean;
    m->spec.y_std = m->y_std;

    /* scratch: the forward pass's own needs, then x_std and y_std of one window */
    const size_t T = (size_t)s->n_hist, mp = (size_t)max_pad;
    size_t fwd = 2 * T * mp; /* RNN */
    if (s->arch == CMP_ARCH_LSTM) fwd = 2 * T * mp + 5 * mp;
    if (s->arch == CMP_ARCH_NN) fwd = 2 * mp + cmp_round_block(1 + CMP_N_X * T);
    /* the thesis kernel wants the FIFO, two state vectors and the outputs */
    const size_t thesis = cmp_round_block(T * CMP_N_IN) + 2 * cmp_round_block(mp) + CMP_BLOCK;
    if (thesis > fwd) fwd = thesis;
    m->work_floats = cmp_round_block(fwd) + cmp_round_block(T * CMP_N_IN) + CMP_BLOCK;
    return CMP_OK;
}

size_t cmp_work_floats(const cmp_model *m) { return m ? m->work_floats : 0; }

int cmp_prepare_window(const cmp_model *m, const float *window, float *x_std, unsigned flags) {
    const int n = m->spec.n_hist * CMP_N_IN;
    int finite = 1;
    if (flags & CMP_STANDARDIZED) {
        for (int i = 0; i < n; i++) {
            x_std[i] = window[i];
            finite &= isfinite(window[i]) != 0;
        }
        return finite;
    }
    for (int i = 0; i < n; i++) {
        const int f = i % CMP_N_IN;
        x_std[i] = (window[i] - m->x_mean[f]) / m->x_std[f];
        finite &= isfinite(x_std[i]) != 0;
    }
    return finite;
}

void cmp_finish_output(const cmp_model *m, const float *y_std, float *out, unsigned flags) {
    for (int o = 0; o < CMP_N_OUT; o++)
        out[o] = (flags & CMP_STANDARDIZED) ? y_std[o] : y_std[o] * m->y_std[o] + m->y_mean[o];
}

cmp_status cmp_predict(const cmp_model *m, const float *windows, size_t batch, float *out,
                       float *work, unsigned flags) {
    if (!m || !m->forward || !windows || !out || !work) return CMP_E_NULL;
    if (((uintptr_t)work % CMP_ALIGN_BYTES) != 0) return CMP_E_BUFFER;
    const size_t T = (size_t)m->spec.n_hist;
    float *x_std = work + (m->work_floats - cmp_round_block(T * CMP_N_IN) - CMP_BLOCK);
    float *y_std = x_std + cmp_round_block(T * CMP_N_IN);
    for (size_t b = 0; b < batch; b++) {
        float *o = out + b * CMP_N_OUT;
        if (!cmp_prepare_window(m, windows + b * T * CMP_N_IN, x_std, flags)) {
            for (int i = 0; i < CMP_N_OUT; i++) o[i] = NAN;
            continue;
        }
        m->forward(m, x_std, y_std, work);
        cmp_finish_output(m, y_std, o, flags);
    }
    return CMP_OK;
}

uint64_t cmp_macs_performed(const cmp_model *m) {
    const cmp_spec *s = &m->spec;
    const uint64_t T = (uint64_t)s->n_hist, G = (uint64_t)gates_of(s->arch);
    uint64_t macs = 0;
    for (int l = 0; l < s->n_layers; l++) {
        const uint64_t n = (uint64_t)s->hidden[l], K = (uint64_t)m->n_in[l];
        if (s->arch == CMP_ARCH_NN) {
            macs += K * n;
        } else {
            macs += T * G * n * K;            /* input projections */
            macs += (T - 1) * G * n * n;      /* recurrence, h_{-1} = 0 skipped */
        }
    }
    return macs + CMP_N_OUT * (uint64_t)s->hidden[s->n_layers - 1];
}

uint64_t cmp_macs_eq20(const cmp_model *m) {
    /* n_MAI = n_n n_h (n_i + n_o + n_n (2 n_l - 1)); defined for uniform-width RNNs. */
    const cmp_spec *s = &m->spec;
    const uint64_t nn = (uint64_t)s->hidden[0], nh = (uint64_t)s->n_hist,
                   nl = (uint64_t)s->n_layers;
    return nn * nh * (CMP_N_IN + CMP_N_OUT + nn * (2 * nl - 1));
}
