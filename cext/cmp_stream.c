/*
 * cmp_stream.c - per-motor history for one-reading-at-a-time prediction.
 *
 * Order for one motor at sample t (shared/DESIGN.md): the window of
 * (u[t-n_hist+1+k], X[t-n_hist+k]) predicts Y[t]; then X[t] enters the history.
 * The first sample after a restart has no dt: it fills u but gives no X.
 * So a motor predicts from its (n_hist + 2)-th valid sample on, which is what
 * makes a recording of N samples give N - n_hist - 1 windows.
 * companion/model/reference.py:build_windows is the same logic over a whole
 * recording; the tests hold the two together.
 *
 * Closed loop (free run): for the channels in s->closed_loop, X[t] enters the
 * history with the prediction made at this push instead of the measurement,
 * while the filtered throttle is >= s->anchor_throttle;
 * reference.py:free_run is the same logic in float64, one sample at a time.
 */
#include <math.h>
#include <string.h>

#include "cmp_internal.h"

static size_t filter_len(int input_filter) { return input_filter > 0 ? (size_t)input_filter : 1; }

size_t cmp_stream_bytes(const cmp_model *m, int n_motors, int input_filter) {
    if (!m || n_motors < 1 || input_filter < 0) return 0;
    const size_t T = (size_t)m->spec.n_hist, M = (size_t)n_motors, F = filter_len(input_filter);
    size_t floats = cmp_round_block(M * T) + cmp_round_block(M * T * CMP_N_X) +
                    cmp_round_block(M * F) + cmp_round_block(M * F * CMP_N_X) +
                    cmp_round_block(T * CMP_N_IN) + m->work_floats;
    size_t state = (M * sizeof(cmp_motor_state) + CMP_ALIGN_BYTES - 1) / CMP_ALIGN_BYTES *
                   CMP_ALIGN_BYTES;
    return floats * sizeof(float) + state;
}

cmp_status cmp_stream_init(cmp_stream *s, const cmp_model *m, int n_motors, int input_filter,
                           double max_gap_s, void *mem, size_t bytes) {
    if (!s || !m || !mem) return CMP_E_NULL;
    if (n_motors < 1 || input_filter < 0 || !(max_gap_s > 0.0)) return CMP_E_SHAPE;
    if (bytes < cmp_stream_bytes(m, n_motors, input_filter) ||
        ((uintptr_t)mem % CMP_ALIGN_BYTES) != 0)
        return CMP_E_BUFFER;
    const size_t T = (size_t)m->spec.n_hist, M = (size_t)n_motors, F = filter_len(input_filter);
    memset(mem, 0, bytes);
    float *p = mem;
    s->m = m;
    s->n_motors = n_motors;
    s->filter = input_filter;
    s->max_gap_s = max_gap_s;
    s->work = p; /* first: it must stay 64-byte aligned */
    p += m->work_floats;
    s->u_hist = p;
    p += cmp_round_block(M * T);
    s->x_hist = p;
    p += cmp_round_block(M * T * CMP_N_X);
    s->raw_u = p;
    p += cmp_round_block(M * F);
    s->raw_x = p;
    p += cmp_round_block(M * F * CMP_N_X);
    s->window = p;
    p += cmp_round_block(T * CMP_N_IN);
    s->motor = (cmp_motor_state *)(void *)p;
    s->closed_loop = 0;
    s->anchor_throttle = CMP_ANCHOR_THROTTLE_DEFAULT;
    s->anchor_period = 0;
    return CMP_OK;
}

static void reset_motor(cmp_stream *s, int motor) {
    memset(&s->motor[motor], 0, sizeof s->motor[motor]);
}

cmp_status cmp_stream_reset(cmp_stream *s, int motor) {
    if (!s) return CMP_E_NULL;
    if (motor >= s->n_motors) return CMP_E_MOTOR;
    if (motor < 0) {
        for (int i = 0; i < s->n_motors; i++) reset_motor(s, i);
    } else {
        reset_motor(s, motor);
    }
    return CMP_OK;
}

cmp_status cmp_stream_set_anchor_period(cmp_stream *s, int anchor_period) {
    if (!s) return CMP_E_NULL;
    if (anchor_period < 0 || (anchor_period > 0 && anchor_period <= s->m->spec.n_hist))
        return CMP_E_OPTION;
    s->anchor_period = anchor_period;
    return CMP_OK;
}

cmp_status cmp_stream_set_closed_loop(cmp_stream *s, unsigned closed_loop, float anchor_throttle) {
    if (!s) return CMP_E_NULL;
    if (closed_loop > CMP_CL_ALL || !isfinite(anchor_throttle)) return CMP_E_OPTION;
    s->closed_loop = closed_loop;
    s->anchor_throttle = anchor_throttle;
    return CMP_OK;
}

int cmp_stream_ready(const cmp_stream *s, int motor) {
    if (!s || motor < 0 || motor >= s->n_motors) return 0;
    return s->motor[motor].have_prev && s->motor[motor].n_x >= s->m->spec.n_hist;
}

/* Mean of the newest min(count, F) values of a ring whose next write position is pos. */
static float ring_mean(const float *ring, int F, int pos, int count, int width, int channel) {
    double sum = 0.0;
    const int k = count < F ? count : F;
    for (int i = 0; i < k; i++) {
        const int idx = ((pos - 1 - i) % F + F) % F;
        sum += ring[(size_t)idx * width + channel];
    }
    return (float)(sum / k);
}

cmp_status cmp_stream_push(cmp_stream *s, int motor, double t, float throttle, float rpm,
                           float voltage, float current, float temperature, float out[CMP_N_OUT]) {
    if (!s || !out) return CMP_E_NULL;
    if (motor < 0 || motor >= s->n_motors) return CMP_E_MOTOR;
    for (int i = 0; i < CMP_N_OUT; i++) out[i] = NAN;
    cmp_motor_state *st = &s->motor[motor];
    if (!isfinite(t) || !isfinite(throttle) || !isfinite(rpm) || !isfinite(voltage) ||
        !isfinite(current) || !isfinite(temperature)) {
        reset_motor(s, motor);
        return CMP_OK;
    }
    double dt = 0.0;
    if (st->have_prev) {
        dt = t - st->t_prev;
        if (!(dt > 0.0) || dt > s->max_gap_s) reset_motor(s, motor);
    }
    const int T = s->m->spec.n_hist, F = (int)filter_len(s->filter);
    float *uh = s->u_hist + (size_t)motor * T;
    float *xh = s->x_hist + (size_t)motor * T * CMP_N_X;
    float *ru = s->raw_u + (size_t)motor * F;
    float *rx = s->raw_x + (size_t)motor * F * CMP_N_X;

    /* filtered throttle at t */
    ru[st->raw_pos_u] = throttle;
    st->raw_pos_u = (st->raw_pos_u + 1) % F;
    const int n_u = st->n_u + 1;
    const float uf = F > 1 ? ring_mean(ru, F, st->raw_pos_u, n_u, 1, 0) : throttle;

    /* predict Y[t] from X[t-T..t-1] and u[t-T+1..t] */
    const int predicted = st->have_prev && st->n_x >= T;
    if (predicted) {
        float *w = s->window;
        for (int k = 0; k < T; k++) {
            w[k * CMP_N_IN] = k + 1 < T ? uh[k + 1] : uf;
            memcpy(w + k * CMP_N_IN + 1, xh + (size_t)k * CMP_N_X, CMP_N_X * sizeof(float));
        }
        cmp_predict(s->m, w, 1, out, s->work, 0);
    }

    /* X[t] into the history */
    if (st->have_prev) {
        float x[CMP_N_X] = {(float)dt, rpm, voltage, current, temperature};
        /* free run: the model's own prediction in place of the measurement */
        const int anchored = s->anchor_period > 0 && st->n_x % s->anchor_period < T;
        if (s->closed_loop && predicted && uf >= s->anchor_throttle && !anchored) {
            for (int c = 0; c < CMP_N_OUT; c++)
                if ((s->closed_loop >> c & 1u) && isfinite(out[c])) x[c + 1] = out[c];
        }
        memcpy(rx + (size_t)st->raw_pos_x * CMP_N_X, x, sizeof x);
        st->raw_pos_x = (st->raw_pos_x + 1) % F;
        const int n_x = st->n_x + 1;
        memmove(xh, xh + CMP_N_X, sizeof(float) * (size_t)(T - 1) * CMP_N_X);
        float *dst = xh + (size_t)(T - 1) * CMP_N_X;
        for (int c = 0; c < CMP_N_X; c++)
            dst[c] = F > 1 ? ring_mean(rx, F, st->raw_pos_x, n_x, CMP_N_X, c) : x[c];
        st->n_x = n_x < (1 << 30) ? n_x : (1 << 30);
    }
    memmove(uh, uh + 1, sizeof(float) * (size_t)(T - 1));
    uh[T - 1] = uf;
    st->n_u = n_u < (1 << 30) ? n_u : (1 << 30);
    st->t_prev = t;
    st->have_prev = 1;
    return CMP_OK;
}

cmp_status cmp_stream_push_many(cmp_stream *s, size_t n, const int32_t *motor, const double *t,
                                const float *values, float *out) {
    if (!s) return CMP_E_NULL;
    if (n == 0) return CMP_OK;
    if (!motor || !t || !values || !out) return CMP_E_NULL;
    for (size_t i = 0; i < n; i++)
        if (motor[i] < 0 || motor[i] >= s->n_motors) return CMP_E_MOTOR;
    for (size_t i = 0; i < n; i++) {
        const float *v = values + i * 5;
        /* cannot fail: pointers and motors were checked above */
        (void)cmp_stream_push(s, motor[i], t[i], v[0], v[1], v[2], v[3], v[4],
                              out + i * CMP_N_OUT);
    }
    return CMP_OK;
}
