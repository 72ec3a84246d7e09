/*
 * cmp_forward_tmpl.h - the forward passes of the three architectures, written once and
 * instantiated per vector width by cmp_kernels.c. No include guard, on purpose.
 *
 * Before including, define:
 *   CMP_V, CMP_VI   float and int32 vector types of CMP_VL lanes (cmp_vmath.h)
 *   CMP_VL          lanes per vector (16, 8 or 4; it divides CMP_BLOCK)
 *   CMP_NB          output vectors per register tile (fits the register file)
 *   CMP_FN(name)    name with this instantiation's suffix
 *   CMP_TARGET      the target attribute of this instruction set (or nothing); the inline
 *                   helpers carry it too under Clang (CMP_TMPL_INLINE, cmp_vmath.h)
 *
 * Packed layout (cmp_model_init): for every layer the transposed input and recurrent
 * matrices have one row per input, each row gates * n_pad floats wide (n_pad a multiple of
 * 16), so out[j] = bias[j] + sum_k v[k] W[k][j] runs as broadcast-multiply-adds along rows.
 * A register tile holds CMP_NB output vectors in two partial sums (even and odd k): every
 * broadcast feeds CMP_NB multiply-adds, and the dependency chains are K/2 long, so the loop
 * is neither load-bound nor latency-bound. Padded lanes have zero weights and bias, so they
 * stay zero through SELU and through the LSTM cell (c = 0.5 c + 0.5 tanh(0) from c = 0).
 *
 * The recurrence runs layer by layer over the window: the input projections of all steps
 * are independent and the out-of-order core overlaps them with the recurrent chain.
 */

CMP_TMPL_INLINE CMP_V CMP_FN(splat)(float x) {
    /* lane 0 then a broadcast of it: one instruction (an initializer list of CMP_VL
     * copies is built through the stack by GCC 12) */
    CMP_V r = {0};
    r[0] = x;
    return CMP_BROADCAST0(r, CMP_VI, CMP_VL);
}

CMP_TMPL_INLINE CMP_V CMP_FN(load)(const float *p) { return *(const CMP_V *)p; }
CMP_TMPL_INLINE void CMP_FN(store)(float *p, CMP_V v) { *(CMP_V *)p = v; }

/* mask ? a : b, lane by lane (mask lanes are all ones or all zeros) */
CMP_TMPL_INLINE CMP_V CMP_FN(select)(CMP_VI mask, CMP_V a, CMP_V b) {
    return (CMP_V)(((CMP_VI)a & mask) | ((CMP_VI)b & ~mask));
}

/*
 * exp(x): Cephes' expf (reduction by ln 2 in two parts, a degree-6 polynomial, 2^n built
 * in the exponent bits), about 1 ulp over [-87, 88]. The clamps are comparisons that are
 * false for NaN, and 2^n comes from the bits of a rounded float rather than from a
 * float-to-int conversion: NaN in gives NaN out, with no undefined behaviour.
 */
CMP_TMPL_INLINE CMP_V CMP_FN(exp)(CMP_V x) {
    const CMP_V hi = CMP_FN(splat)(88.3762626647949f), lo = CMP_FN(splat)(-87.3365478515625f);
    x = CMP_FN(select)(x > hi, hi, x);
    x = CMP_FN(select)(x < lo, lo, x);
    /* n = round(x / ln 2) by the 1.5 * 2^23 trick: the low mantissa bits of t hold n */
    const CMP_V magic = CMP_FN(splat)(12582912.0f);
    const CMP_V t = x * 1.44269504088896341f + magic;
    const CMP_V n = t - magic;
    CMP_V r = x - n * 0.693359375f;
    r = r - n * -2.12194440e-4f;
    CMP_V p = CMP_FN(splat)(1.9875691500e-4f);
    p = p * r + 1.3981999507e-3f;
    p = p * r + 8.3334519073e-3f;
    p = p * r + 4.1665795894e-2f;
    p = p * r + 1.6666665459e-1f;
    p = p * r + 5.0000001201e-1f;
    p = p * (r * r) + r + 1.0f;
    const CMP_VI ni = (CMP_VI)t - (CMP_VI)magic; /* n in [-126, 128) after the clamp */
    /* the mask keeps the shift defined for the garbage n of a NaN (p is NaN then anyway);
     * for finite x it changes nothing: n + 127 is in [1, 255) */
    const CMP_V scale = (CMP_V)(((ni + 127) & 0xff) << 23);
    return p * scale;
}

/* SELU (thesis eq. 1). exp sees only x <= 0; x > 0 is false for NaN and exp(NaN) is NaN. */
CMP_TMPL_INLINE CMP_V CMP_FN(selu)(CMP_V x) {
    const CMP_V zero = CMP_FN(splat)(0.0f);
    const CMP_V e = CMP_FN(exp)(CMP_FN(select)(x < zero, x, zero)) - 1.0f;
    return CMP_FN(select)(x > zero, x * CMP_SELU_LAMBDA, e * (CMP_SELU_LAMBDA * CMP_SELU_ALPHA));
}

CMP_TMPL_INLINE CMP_V CMP_FN(sigmoid)(CMP_V x) {
    return CMP_FN(splat)(1.0f) / (CMP_FN(exp)(-x) + 1.0f);
}

/* tanh(x) = 2 sigmoid(2x) - 1: absolute error about 1e-7, which is what the cell needs
 * (its values are bounded by 1) */
CMP_TMPL_INLINE CMP_V CMP_FN(tanh)(CMP_V x) {
    return CMP_FN(splat)(2.0f) / (CMP_FN(exp)(x * -2.0f) + 1.0f) - 1.0f;
}

CMP_TMPL_INLINE float CMP_FN(hsum)(CMP_V v) {
    float lane[CMP_VL];
    memcpy(lane, &v, sizeof lane);
    float s = 0.0f;
    for (int i = 0; i < CMP_VL; i++) s += lane[i];
    return s;
}

/* One register tile: nb (a constant after inlining) output vectors from column jb on. */
CMP_TMPL_INLINE void CMP_FN(tile)(float *restrict out, const float *restrict bias,
                                  const float *restrict Wi, const float *restrict in, int K_in,
                                  const float *restrict Wr, const float *restrict hprev, int K_rec,
                                  size_t width, int jb, const int nb) {
    CMP_V even[CMP_NB], odd[CMP_NB];
#pragma GCC unroll 16
    for (int b = 0; b < nb; b++) {
        even[b] = CMP_FN(load)(bias + jb + b * CMP_VL);
        odd[b] = CMP_FN(splat)(0.0f);
    }
    for (int pass = 0; pass < 2; pass++) {
        const float *restrict W = pass ? Wr : Wi;
        const float *restrict v = pass ? hprev : in;
        const int K = pass ? K_rec : K_in;
        if (!W) break;
        const float *w = W + jb;
        int k = 0;
        for (; k + 1 < K; k += 2, w += 2 * width) {
            const CMP_V x0 = CMP_FN(splat)(v[k]), x1 = CMP_FN(splat)(v[k + 1]);
#pragma GCC unroll 16
            for (int b = 0; b < nb; b++) {
                even[b] += x0 * CMP_FN(load)(w + b * CMP_VL);
                odd[b] += x1 * CMP_FN(load)(w + width + b * CMP_VL);
            }
        }
        if (k < K) {
            const CMP_V x0 = CMP_FN(splat)(v[k]);
#pragma GCC unroll 16
            for (int b = 0; b < nb; b++) even[b] += x0 * CMP_FN(load)(w + b * CMP_VL);
        }
    }
#pragma GCC unroll 16
    for (int b = 0; b < nb; b++) CMP_FN(store)(out + jb + b * CMP_VL, even[b] + odd[b]);
}

/* out[0..width) = bias + Wi^T in + (Wr ? Wr^T hprev : 0) */
static CMP_TARGET void CMP_FN(dense)(float *restrict out, const float *restrict bias,
                                     const float *restrict Wi, const float *restrict in, int K_in,
                                     const float *restrict Wr, const float *restrict hprev,
                                     int K_rec, int width) {
    const size_t w = (size_t)width;
    int jb = 0;
    for (; jb + CMP_NB * CMP_VL <= width; jb += CMP_NB * CMP_VL)
        CMP_FN(tile)(out, bias, Wi, in, K_in, Wr, hprev, K_rec, w, jb, CMP_NB);
    switch ((width - jb) / CMP_VL) {
#if CMP_NB > 7
    case 7: CMP_FN(tile)(out, bias, Wi, in, K_in, Wr, hprev, K_rec, w, jb, 7); break;
    case 6: CMP_FN(tile)(out, bias, Wi, in, K_in, Wr, hprev, K_rec, w, jb, 6); break;
#endif
#if CMP_NB > 5
    case 5: CMP_FN(tile)(out, bias, Wi, in, K_in, Wr, hprev, K_rec, w, jb, 5); break;
    case 4: CMP_FN(tile)(out, bias, Wi, in, K_in, Wr, hprev, K_rec, w, jb, 4); break;
#endif
    case 3: CMP_FN(tile)(out, bias, Wi, in, K_in, Wr, hprev, K_rec, w, jb, 3); break;
    case 2: CMP_FN(tile)(out, bias, Wi, in, K_in, Wr, hprev, K_rec, w, jb, 2); break;
    case 1: CMP_FN(tile)(out, bias, Wi, in, K_in, Wr, hprev, K_rec, w, jb, 1); break;
    default: break;
    }
}

CMP_TMPL_INLINE void CMP_FN(activate)(float *p, int width, cmp_act act) {
    if (act != CMP_ACT_SELU) return;
    for (int j = 0; j < width; j += CMP_VL) CMP_FN(store)(p + j, CMP_FN(selu)(CMP_FN(load)(p + j)));
}

/* y = out_act(Wo h + bo): four dot products over the padded width */
CMP_TMPL_INLINE void CMP_FN(output)(const cmp_model *m, const float *restrict h, int n_pad,
                                    float *y) {
    for (int o = 0; o < CMP_N_OUT; o++) {
        const float *w = m->Wo + (size_t)o * n_pad;
        CMP_V acc = CMP_FN(splat)(0.0f);
        for (int j = 0; j < n_pad; j += CMP_VL) acc += CMP_FN(load)(w + j) * CMP_FN(load)(h + j);
        y[o] = CMP_FN(hsum)(acc) + m->bo[o];
    }
    if (m->spec.output_activation == CMP_ACT_SELU) {
        for (int base = 0; base < CMP_N_OUT; base += CMP_VL) {
            float tmp[CMP_VL] __attribute__((aligned(64))) = {0};
            const int k = CMP_N_OUT - base < CMP_VL ? CMP_N_OUT - base : CMP_VL;
            memcpy(tmp, y + base, (size_t)k * sizeof(float));
            CMP_FN(store)(tmp, CMP_FN(selu)(CMP_FN(load)(tmp)));
            memcpy(y + base, tmp, (size_t)k * sizeof(float));
        }
    }
}

/* Elman RNN: h_s = act(W_in x_s + W_rec h_{s-1} + b), h_{-1} = 0 (its product skipped) */
static CMP_TARGET void CMP_FN(forward_rnn)(const cmp_model *m, const float *x, float *y,
                                           float *work) {
    const int T = m->spec.n_hist, L = m->spec.n_layers;
    float *buf[2] = {work, work + (size_t)T * m->max_pad};
    const float *in = x;
    int in_stride = CMP_N_IN;
    float *H = buf[0];
    for (int l = 0; l < L; l++) {
        const int n = m->spec.hidden[l], np = m->n_pad[l];
        H = buf[l & 1];
        for (int s = 0; s < T; s++) {
            float *h = H + (size_t)s * np;
            CMP_FN(dense)(h, m->bias[l], m->Wi[l], in + (size_t)s * in_stride, m->n_in[l],
                          s ? m->Wr[l] : 0, s ? h - np : 0, n, np);
            CMP_FN(activate)(h, np, m->spec.activation);
        }
        in = H;
        in_stride = np;
    }
    const int np = m->n_pad[L - 1];
    CMP_FN(output)(m, H + (size_t)(T - 1) * np, np, y);
}

/* LSTM (PyTorch's cell, gates i, f, g, o): c = f c + i g, h = o tanh(c) */
static CMP_TARGET void CMP_FN(forward_lstm)(const cmp_model *m, const float *x, float *y,
                                            float *work) {
    const int T = m->spec.n_hist, L = m->spec.n_layers;
    float *buf[2] = {work, work + (size_t)T * m->max_pad};
    float *z = work + (size_t)2 * T * m->max_pad; /* 4 * max_pad */
    float *c = z + (size_t)4 * m->max_pad;         /* max_pad */
    const float *in = x;
    int in_stride = CMP_N_IN;
    float *H = buf[0];
    for (int l = 0; l < L; l++) {
        const int n = m->spec.hidden[l], np = m->n_pad[l];
        H = buf[l & 1];
        for (int s = 0; s < T; s++) {
            float *h = H + (size_t)s * np;
            CMP_FN(dense)(z, m->bias[l], m->Wi[l], in + (size_t)s * in_stride, m->n_in[l],
                          s ? m->Wr[l] : 0, s ? h - np : 0, n, 4 * np);
            for (int j = 0; j < np; j += CMP_VL) {
                const CMP_V ig = CMP_FN(sigmoid)(CMP_FN(load)(z + j));
                const CMP_V fg = CMP_FN(sigmoid)(CMP_FN(load)(z + np + j));
                const CMP_V gg = CMP_FN(tanh)(CMP_FN(load)(z + 2 * np + j));
                const CMP_V og = CMP_FN(sigmoid)(CMP_FN(load)(z + 3 * np + j));
                const CMP_V cprev = s ? CMP_FN(load)(c + j) : CMP_FN(splat)(0.0f);
                const CMP_V cn = fg * cprev + ig * gg;
                CMP_FN(store)(c + j, cn);
                CMP_FN(store)(h + j, og * CMP_FN(tanh)(cn));
            }
        }
        in = H;
        in_stride = np;
    }
    const int np = m->n_pad[L - 1];
    CMP_FN(output)(m, H + (size_t)(T - 1) * np, np, y);
}

/* Feed-forward NN over (u[t], X[t-1], ..., X[t-n_hist]) (thesis eq. 11) */
static CMP_TARGET void CMP_FN(forward_nn)(const cmp_model *m, const float *x, float *y,
                                          float *work) {
    const int T = m->spec.n_hist, L = m->spec.n_layers;
    float *buf[2] = {work, work + m->max_pad};
    float *v = work + (size_t)2 * m->max_pad; /* 1 + 5 n_hist inputs */
    v[0] = x[(size_t)(T - 1) * CMP_N_IN];
    for (int back = 0; back < T; back++)
        memcpy(v + 1 + back * CMP_N_X, x + (size_t)(T - 1 - back) * CMP_N_IN + 1,
               CMP_N_X * sizeof(float));
    const float *in = v;
    float *h = buf[0];
    for (int l = 0; l < L; l++) {
        h = buf[l & 1];
        CMP_FN(dense)(h, m->bias[l], m->Wi[l], in, m->n_in[l], 0, 0, 0, m->n_pad[l]);
        CMP_FN(activate)(h, m->n_pad[l], m->spec.activation);
        in = h;
    }
    CMP_FN(output)(m, h, m->n_pad[L - 1], y);
}

static CMP_TARGET cmp_status CMP_FN(forward)(const cmp_model *m, const float *x_std,
                                             float *y_std, float *work) {
    switch (m->spec.arch) {
    case CMP_ARCH_RNN: CMP_FN(forward_rnn)(m, x_std, y_std, work); return CMP_OK;
    case CMP_ARCH_LSTM: CMP_FN(forward_lstm)(m, x_std, y_std, work); return CMP_OK;
    case CMP_ARCH_NN: CMP_FN(forward_nn)(m, x_std, y_std, work); return CMP_OK;
    }
    return CMP_E_ARCH;
}
