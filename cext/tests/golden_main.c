/*
 * golden_main.c - holds the C kernels to the NumPy reference, on any target.
 *
 * Usage: golden_main FILE.gold...  (written by tests/golden/make_golden.py, whose docstring
 * describes the format). For every file: the error paths of cmp_model_init, every forward
 * pass this CPU has (standardized and physical), the thesis kernel where it applies and the
 * streaming cases. One line per check, then "N passed, N failed"; exit status 1 on any
 * failure. Plain C99 + POSIX, no Python: it runs under qemu-aarch64 as well as natively.
 */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "cmp_rnn.h"
#include "golden_common.h"

#define TOL 1e-5 /* max abs error, standardized output units */
#define MAX_WINDOWS 4096
#define MAX_SAMPLES 100000
#define MAX_STREAMS 8
#define MAX_MOTORS 64

typedef struct {
    int motor;
    double t;
    float throttle, rpm, voltage, current, temperature;
} sample;

typedef struct {
    int input_filter, n_motors;
    double max_gap_s;
    size_t n;
    sample *s;
    double *expect; /* n x 4, physical, NaN where no prediction */
} stream_case;

typedef struct {
    golden_model model;
    size_t n_win;
    float *win, *win_std;       /* n_win x n_hist x 6 */
    double *exp_std, *exp_phys; /* n_win x 4 */
    int n_streams;
    stream_case stream[MAX_STREAMS];
} golden;

static void golden_free(golden *g) {
    golden_model_free(&g->model);
    free(g->win);
    free(g->win_std);
    free(g->exp_std);
    free(g->exp_phys);
    for (int i = 0; i < MAX_STREAMS; i++) {
        free(g->stream[i].s);
        free(g->stream[i].expect);
    }
    memset(g, 0, sizeof *g);
}

/* Parse a golden file into g; returns NULL or what is wrong with it. */
static const char *parse(golden *g, const unsigned char *data, size_t size) {
    reader r = {data, size, 0};
    const unsigned char *magic = take(&r, 8);
    if (!magic || memcmp(magic, "CMPGOLD", 8) != 0) return "bad magic";
    if (rd_u32(&r) != 1) return "unsupported version";
    const char *why = golden_read_model(&r, &g->model);
    if (why) return why;
    const size_t n_hist = (size_t)g->model.spec.n_hist;

    g->n_win = rd_u32(&r);
    if (g->n_win < 1 || g->n_win > MAX_WINDOWS) return "bad window count";
    const size_t wf = g->n_win * n_hist * CMP_N_IN;
    g->win = rd_f32s(&r, wf);
    g->win_std = rd_f32s(&r, wf);
    g->exp_std = rd_f64s(&r, g->n_win * CMP_N_OUT);
    g->exp_phys = rd_f64s(&r, g->n_win * CMP_N_OUT);
    if (r.bad) return "truncated in the windows";

    const uint32_t n_streams = rd_u32(&r);
    if (n_streams > MAX_STREAMS) return "too many streams";
    g->n_streams = (int)n_streams;
    for (uint32_t i = 0; i < n_streams; i++) {
        stream_case *c = &g->stream[i];
        const uint32_t flt = rd_u32(&r), motors = rd_u32(&r);
        c->max_gap_s = rd_f64(&r);
        const uint32_t n = rd_u32(&r);
        if (flt > GOLDEN_MAX_FILTER || motors < 1 || motors > MAX_MOTORS || n > MAX_SAMPLES ||
            !(c->max_gap_s > 0.0))
            return "bad stream header";
        c->input_filter = (int)flt;
        c->n_motors = (int)motors;
        c->n = n;
        c->s = aligned_alloc64(n * sizeof *c->s);
        if (!c->s) return "out of memory";
        for (uint32_t k = 0; k < n; k++) {
            const unsigned char *b = take(&r, 32);
            if (!b) return "truncated in a stream";
            sample *x = &c->s[k];
            x->motor = (int)get_u32_at(b);
            x->t = f64_at(b + 4);
            x->throttle = f32_at(b + 12);
            x->rpm = f32_at(b + 16);
            x->voltage = f32_at(b + 20);
            x->current = f32_at(b + 24);
            x->temperature = f32_at(b + 28);
            if (x->motor < 0 || x->motor >= c->n_motors) return "bad motor index";
        }
        c->expect = rd_f64s(&r, n * CMP_N_OUT);
        if (r.bad) return "truncated in a stream";
    }
    const unsigned char *end = take(&r, 8);
    if (!end || memcmp(end, "CMPGEND", 8) != 0) return "bad end magic";
    if (r.left != 0) return "trailing bytes";
    return NULL;
}

/* ---- comparing */

typedef struct {
    double max_err;  /* over the finite expected values, in standardized units */
    size_t mismatch; /* values where NaN-ness differs, or the output is not finite */
    size_t nan_rows; /* rows expected NaN */
} cmp_result;

/* got (rows x 4) against want; scale (4) divides the differences (NULL: 1). */
static cmp_result compare(const float *got, const double *want, size_t rows,
                          const float *scale) {
    cmp_result res = {0.0, 0, 0};
    for (size_t i = 0; i < rows; i++) {
        int row_nan = 0;
        for (int o = 0; o < CMP_N_OUT; o++) {
            const double g = got[i * CMP_N_OUT + o], w = want[i * CMP_N_OUT + o];
            if (isnan(w)) {
                row_nan = 1;
                if (!isnan(g)) res.mismatch++;
                continue;
            }
            if (!isfinite(g)) {
                res.mismatch++;
                continue;
            }
            const double e = fabs(g - w) / (scale ? scale[o] : 1.0);
            if (e > res.max_err) res.max_err = e;
        }
        res.nan_rows += (size_t)row_nan;
    }
    return res;
}

static int result_ok(cmp_result r) { return r.mismatch == 0 && r.max_err <= TOL; }

/* ---- the checks */

static float *model_arena(const cmp_spec *s, size_t *floats) {
    cmp_status st;
    *floats = cmp_model_arena_floats(s, &st);
    return st == CMP_OK ? aligned_alloc64(*floats * sizeof(float)) : NULL;
}

static cmp_status init_copy(const cmp_spec *s, cmp_isa isa) {
    cmp_model m;
    cmp_status st;
    const size_t need = cmp_model_arena_floats(s, &st);
    if (st != CMP_OK) return st;
    float *arena = aligned_alloc64(need * sizeof(float));
    if (!arena) return CMP_E_NULL;
    st = cmp_model_init(&m, s, arena, need, isa);
    free(arena);
    return st;
}

static void check_errors(const char *name, const golden *g) {
    cmp_spec s = g->model.spec;
    cmp_status st;

    /* a NaN weight in the last layer's input matrix */
    {
        const int L = s.n_layers - 1;
        const size_t G = s.arch == CMP_ARCH_LSTM ? 4 : 1;
        const size_t n_in = L ? (size_t)s.hidden[L - 1]
                              : (s.arch == CMP_ARCH_NN ? 1 + (size_t)CMP_N_X * s.n_hist : 6);
        const size_t count = G * (size_t)s.hidden[L] * n_in;
        float *w = aligned_alloc64(count * sizeof *w);
        if (w) {
            memcpy(w, g->model.W_in[L], count * sizeof *w);
            w[count / 2] = NAN;
            s.W_in[L] = w;
            st = init_copy(&s, CMP_ISA_BASELINE);
            check(st == CMP_E_NONFINITE, "%s error: NaN weight -> %s", name, cmp_status_str(st));
            s.W_in[L] = g->model.W_in[L];
            free(w);
        } else {
            check(0, "%s error: out of memory", name);
        }
    }
    /* a non-positive y_std */
    {
        float y_std[CMP_N_OUT];
        memcpy(y_std, g->model.y_std, sizeof y_std);
        y_std[2] = 0.0f;
        s.y_std = y_std;
        st = init_copy(&s, CMP_ISA_BASELINE);
        check(st == CMP_E_STD, "%s error: y_std 0 -> %s", name, cmp_status_str(st));
        s.y_std = g->model.y_std;
    }
    /* n_hist out of range, both ends */
    {
        const int bad[2] = {0, CMP_MAX_HIST + 1};
        for (int i = 0; i < 2; i++) {
            s.n_hist = bad[i];
            st = init_copy(&s, CMP_ISA_BASELINE);
            check(st == CMP_E_SHAPE, "%s error: n_hist %d -> %s", name, bad[i],
                  cmp_status_str(st));
        }
        s.n_hist = g->model.spec.n_hist;
    }
    /* arena misaligned by one float, then one float too small */
    {
        const size_t need = cmp_model_arena_floats(&s, &st);
        float *arena = aligned_alloc64((need + CMP_BLOCK) * sizeof(float));
        if (arena) {
            cmp_model m;
            st = cmp_model_init(&m, &s, arena + 1, need + CMP_BLOCK - 1, CMP_ISA_BASELINE);
            check(st == CMP_E_BUFFER, "%s error: misaligned arena -> %s", name,
                  cmp_status_str(st));
            st = cmp_model_init(&m, &s, arena, need - 1, CMP_ISA_BASELINE);
            check(st == CMP_E_BUFFER, "%s error: arena one float short -> %s", name,
                  cmp_status_str(st));
            /* a misaligned work buffer in cmp_predict */
            st = cmp_model_init(&m, &s, arena, need, CMP_ISA_BASELINE);
            float *work = aligned_alloc64((cmp_work_floats(&m) + CMP_BLOCK) * sizeof(float));
            float out[CMP_N_OUT];
            cmp_status pst = CMP_E_NULL;
            if (st == CMP_OK && work) pst = cmp_predict(&m, g->win, 1, out, work + 1, 0);
            check(st == CMP_OK && pst == CMP_E_BUFFER, "%s error: misaligned work -> %s", name,
                  cmp_status_str(pst));
            free(work);
            free(arena);
        } else {
            check(0, "%s error: out of memory", name);
        }
    }
    /* every ISA this CPU lacks, and a value that names none */
    {
        const cmp_isa isas[3] = {CMP_ISA_BASELINE, CMP_ISA_AVX2, CMP_ISA_AVX512};
        for (int i = 0; i < 3; i++) {
            if (cmp_isa_available(isas[i])) continue;
            st = init_copy(&s, isas[i]);
            check(st == CMP_E_ISA, "%s error: unavailable isa %s -> %s", name,
                  cmp_isa_name(isas[i]), cmp_status_str(st));
        }
        st = init_copy(&s, (cmp_isa)99);
        check(st == CMP_E_ISA, "%s error: isa 99 -> %s", name, cmp_status_str(st));
    }
}

/* Push the whole case through a fresh stream with the given free-run options: one push at a
 * time, or all at once with cmp_stream_push_many. 0 on success. */
static int push_case(const cmp_model *m, const stream_case *c, void *mem, size_t bytes,
                     unsigned closed_loop, float anchor, int many, float *out) {
    cmp_stream s;
    if (cmp_stream_init(&s, m, c->n_motors, c->input_filter, c->max_gap_s, mem, bytes) != CMP_OK ||
        cmp_stream_set_closed_loop(&s, closed_loop, anchor) != CMP_OK)
        return -1;
    if (!many) {
        for (size_t k = 0; k < c->n; k++) {
            const sample *x = &c->s[k];
            if (cmp_stream_push(&s, x->motor, x->t, x->throttle, x->rpm, x->voltage, x->current,
                                x->temperature, out + k * CMP_N_OUT) != CMP_OK)
                return -1;
        }
        return 0;
    }
    int32_t *motor = aligned_alloc64((c->n + 1) * sizeof *motor);
    double *t = aligned_alloc64((c->n + 1) * sizeof *t);
    float *v = aligned_alloc64((c->n + 1) * 5 * sizeof *v);
    int rc = motor && t && v ? 0 : -1;
    for (size_t k = 0; rc == 0 && k < c->n; k++) {
        const sample *x = &c->s[k];
        motor[k] = x->motor;
        t[k] = x->t;
        const float row[5] = {x->throttle, x->rpm, x->voltage, x->current, x->temperature};
        memcpy(v + k * 5, row, sizeof row);
    }
    if (rc == 0 && cmp_stream_push_many(&s, c->n, motor, t, v, out) != CMP_OK) rc = -1;
    free(motor);
    free(t);
    free(v);
    return rc;
}

/* The free-run options on a golden case: push_many is the push sequence bit for bit (one-step
 * and closed loop), an anchor never reached is the one-step stream, bad options are refused. */
static void run_closed_loop(const char *name, const cmp_model *m, const stream_case *c,
                            const float *one_step, void *mem, size_t bytes) {
    const size_t nf = c->n * CMP_N_OUT;
    float *a = aligned_alloc64((nf + 1) * sizeof *a), *b = aligned_alloc64((nf + 1) * sizeof *b);
    int ok = a && b;
    ok = ok && push_case(m, c, mem, bytes, 0, 0.1f, 1, a) == 0 &&
         memcmp(a, one_step, nf * sizeof *a) == 0;
    ok = ok && push_case(m, c, mem, bytes, CMP_CL_ALL, 2.0f, 1, a) == 0 &&
         memcmp(a, one_step, nf * sizeof *a) == 0;
    size_t differ = 0;
    ok = ok && push_case(m, c, mem, bytes, CMP_CL_RPM | CMP_CL_CURRENT, 0.1f, 0, a) == 0 &&
         push_case(m, c, mem, bytes, CMP_CL_RPM | CMP_CL_CURRENT, 0.1f, 1, b) == 0 &&
         memcmp(a, b, nf * sizeof *a) == 0;
    for (size_t k = 0; ok && k < nf; k++) {
        ok = isnan(a[k]) == isnan(one_step[k]); /* feedback never changes when it predicts */
        differ += a[k] != one_step[k] && !isnan(a[k]);
    }
    cmp_stream s;
    cmp_status e1 = CMP_E_NULL, e2 = CMP_E_NULL;
    if (cmp_stream_init(&s, m, c->n_motors, c->input_filter, c->max_gap_s, mem, bytes) == CMP_OK) {
        e1 = cmp_stream_set_closed_loop(&s, 16u, 0.1f);
        e2 = cmp_stream_set_closed_loop(&s, 1u, NAN);
        ok = ok && s.closed_loop == 0 && s.anchor_throttle == CMP_ANCHOR_THROTTLE_DEFAULT;
    }
    ok = ok && e1 == CMP_E_OPTION && e2 == CMP_E_OPTION;
    check(ok,
          "%s stream filter=%d %s closed loop: push_many == push, anchor 2 == one-step, "
          "%zu of %zu outputs fed back differ, mask 16 / NaN anchor -> %d / %d",
          name, c->input_filter, cmp_isa_name(m->isa), differ, nf, (int)e1, (int)e2);
    free(a);
    free(b);
}

static void run_stream(const char *name, const cmp_model *m, const stream_case *c) {
    const size_t bytes = cmp_stream_bytes(m, c->n_motors, c->input_filter);
    void *mem = bytes ? aligned_alloc64(bytes) : NULL;
    float *got = aligned_alloc64(c->n * CMP_N_OUT * sizeof *got);
    cmp_stream s;
    cmp_status st = mem && got ? cmp_stream_init(&s, m, c->n_motors, c->input_filter,
                                                 c->max_gap_s, mem, bytes)
                               : CMP_E_NULL;
    size_t bad_status = 0, bad_ready = 0, predictions = 0;
    if (st == CMP_OK) {
        for (size_t k = 0; k < c->n; k++) {
            const sample *x = &c->s[k];
            const int ready = cmp_stream_ready(&s, x->motor);
            const cmp_status ps =
                cmp_stream_push(&s, x->motor, x->t, x->throttle, x->rpm, x->voltage,
                                x->current, x->temperature, got + k * CMP_N_OUT);
            const int want = !isnan(c->expect[k * CMP_N_OUT]);
            bad_status += ps != CMP_OK;
            /* ready announces every push that predicts; a ready motor's push predicts
             * nothing only when the reading restarted its history (NaN, gap, time) */
            bad_ready += (want && !ready) || (ready && !want && cmp_stream_ready(&s, x->motor));
            predictions += (size_t)want;
        }
    }
    const cmp_result r = st == CMP_OK ? compare(got, c->expect, c->n, m->y_std)
                                      : (cmp_result){INFINITY, 1, 0};
    check(st == CMP_OK && bad_status == 0 && bad_ready == 0 && result_ok(r),
          "%s stream filter=%d %s: max_err %.2e, %zu pushes, %zu predictions, %zu NaN "
          "mismatches, %zu ready mismatches",
          name, c->input_filter, cmp_isa_name(m->isa), r.max_err, c->n, predictions,
          r.mismatch, bad_ready);

    if (st == CMP_OK) {
        /* the rest of the stream API: reset all, a motor out of range */
        float out[CMP_N_OUT];
        const cmp_status rs = cmp_stream_reset(&s, -1);
        int any_ready = 0;
        for (int k = 0; k < c->n_motors; k++) any_ready |= cmp_stream_ready(&s, k);
        const cmp_status bad = cmp_stream_push(&s, c->n_motors, 1.0, 0.5f, 1.0f, 1.0f, 1.0f,
                                               1.0f, out);
        check(rs == CMP_OK && !any_ready && bad == CMP_E_MOTOR,
              "%s stream filter=%d %s: reset(-1) leaves no motor ready, motor %d -> %s", name,
              c->input_filter, cmp_isa_name(m->isa), c->n_motors, cmp_status_str(bad));
        run_closed_loop(name, m, c, got, mem, bytes);
    }
    free(got);
    free(mem);
}

static void run_file(const char *path) {
    const char *slash = strrchr(path, '/');
    const char *name = slash ? slash + 1 : path;
    size_t size = 0;
    unsigned char *data = read_file(path, &size);
    golden g;
    memset(&g, 0, sizeof g);
    const char *why = data ? parse(&g, data, size) : "cannot read the file";
    free(data);
    check(why == NULL, "%s load: %s", name, why ? why : "ok");
    if (why) {
        golden_free(&g);
        return;
    }
    check_errors(name, &g);

    const cmp_spec *s = &g.model.spec;
    float *got = aligned_alloc64(g.n_win * CMP_N_OUT * sizeof *got);
    size_t floats = 0;
    float *arena = model_arena(s, &floats);
    if (!got || !arena) {
        check(0, "%s: out of memory", name);
        free(got);
        free(arena);
        golden_free(&g);
        return;
    }

    /* AUTO must resolve to the best forward pass this CPU has */
    {
        cmp_model m;
        const cmp_status st = cmp_model_init(&m, s, arena, floats, CMP_ISA_AUTO);
        const cmp_isa best = cmp_isa_available(CMP_ISA_AVX512) ? CMP_ISA_AVX512
                             : cmp_isa_available(CMP_ISA_AVX2) ? CMP_ISA_AVX2
                                                               : CMP_ISA_BASELINE;
        check(st == CMP_OK && m.isa == best, "%s init auto -> %s (%s)", name,
              st == CMP_OK ? cmp_isa_name(m.isa) : "-", cmp_status_str(st));
    }

    const cmp_isa isas[3] = {CMP_ISA_BASELINE, CMP_ISA_AVX2, CMP_ISA_AVX512};
    for (int i = 0; i < 3; i++) {
        if (!cmp_isa_available(isas[i])) {
            printf("SKIP %s %s: not available here\n", name, cmp_isa_name(isas[i]));
            continue;
        }
        cmp_model m;
        cmp_status st = cmp_model_init(&m, s, arena, floats, isas[i]);
        float *work = st == CMP_OK ? aligned_alloc64(cmp_work_floats(&m) * sizeof(float)) : NULL;
        if (st != CMP_OK || !work) {
            check(0, "%s %s init: %s", name, cmp_isa_name(isas[i]), cmp_status_str(st));
            free(work);
            continue;
        }
        for (int phys = 0; phys < 2; phys++) {
            st = cmp_predict(&m, phys ? g.win : g.win_std, g.n_win, got, work,
                             phys ? 0u : CMP_STANDARDIZED);
            const cmp_result r =
                compare(got, phys ? g.exp_phys : g.exp_std, g.n_win, phys ? g.model.y_std : NULL);
            check(st == CMP_OK && result_ok(r),
                  "%s %s %s: max_err %.2e over %zu windows (%zu NaN rows, %zu mismatches)",
                  name, cmp_isa_name(m.isa), phys ? "physical" : "standardized", r.max_err,
                  g.n_win, r.nan_rows, r.mismatch);
        }
        if (s->arch == CMP_ARCH_RNN && s->n_layers == 1) {
            for (int phys = 0; phys < 2 && isas[i] == CMP_ISA_BASELINE; phys++) {
                st = cmp_predict_thesis(&m, phys ? g.win : g.win_std, g.n_win, got, work,
                                        phys ? 0u : CMP_STANDARDIZED);
                const cmp_result r = compare(got, phys ? g.exp_phys : g.exp_std, g.n_win,
                                             phys ? g.model.y_std : NULL);
                check(st == CMP_OK && result_ok(r),
                      "%s thesis %s: max_err %.2e over %zu windows (%zu NaN rows, %zu "
                      "mismatches)",
                      name, phys ? "physical" : "standardized", r.max_err, g.n_win, r.nan_rows,
                      r.mismatch);
            }
        } else if (isas[i] == CMP_ISA_BASELINE) {
            st = cmp_predict_thesis(&m, g.win, 1, got, work, 0);
            check(st == CMP_E_ARCH, "%s thesis refuses %s with %d layers -> %s", name,
                  s->arch == CMP_ARCH_LSTM ? "lstm" : s->arch == CMP_ARCH_NN ? "nn" : "rnn",
                  s->n_layers, cmp_status_str(st));
        }
        for (int k = 0; k < g.n_streams; k++) run_stream(name, &m, &g.stream[k]);
        free(work);
    }
    free(arena);
    free(got);
    golden_free(&g);
}

int main(int argc, char **argv) {
    if (argc < 2) {
        fprintf(stderr, "usage: %s FILE.gold...\n", argv[0]);
        return 2;
    }
#if defined(__aarch64__)
    /* the Pi build: only the NEON baseline may exist */
    check(!cmp_isa_available(CMP_ISA_AVX2) && !cmp_isa_available(CMP_ISA_AVX512),
          "aarch64: avx2 and avx512 unavailable");
#endif
    printf("isa: baseline %d, avx2 %d, avx512 %d\n", cmp_isa_available(CMP_ISA_BASELINE),
           cmp_isa_available(CMP_ISA_AVX2), cmp_isa_available(CMP_ISA_AVX512));
    for (int i = 1; i < argc; i++) run_file(argv[i]);
    return golden_summary();
}
