/*
 * engine_golden_main.c - holds the detector engine (cmp_engine.h) to the Python Pipeline's
 * answers, on any target.
 *
 * Usage: engine_golden_main FILE.egold...  (written by tests/golden/make_engine_golden.py,
 * whose docstring describes the format). For every file, the engine is built from the file's
 * model and config with cmp_engine_bytes / cmp_engine_init on 64-byte aligned memory of its
 * own, then:
 *   - for every forward pass this CPU has: the flight's inputs all at once through
 *     cmp_engine_step_ex, held to the expected outputs (decisions and the assessments' flags
 *     exactly, floats within the tolerances below); then the same inputs in chunks of 1
 *     (cmp_engine_step: each input's events must be the ones the Pipeline attributed to it)
 *     and of 7, and with an event buffer just big enough for one input (the engine stops
 *     early), each on a fresh engine: bit for bit the first run;
 *   - the error paths: NULL pointers, a misaligned or short buffer, out-of-range configs, a
 *     motor out of range, an unknown input kind, a reading without an output buffer, a full
 *     event buffer; after each refused input the rest of the flight decides exactly as if
 *     it had never been there.
 * One line per check, then "N passed, N failed"; exit status 1 on any failure. Plain C99 +
 * POSIX, no Python: it runs under qemu-aarch64 as well as natively.
 *
 * Tolerances. Decisions (states, reasons, the events' kinds, motors, signals, reasons and
 * times, the thresholds, the counters, the reading periods) are exact: they are made from
 * the inputs and from statistics that make_engine_golden.py keeps at least
 * 2 STAT_TOL (1 + |threshold|) from every threshold (checked here too), so that a statistic
 * within its tolerance is on the same side of its threshold as the expected one.
 * The predictions are the compiled streams' float32 forward passes, which differ by
 * instruction set (summation order, FMA): PRED_TOL is the kernels' golden test's tolerance
 * (golden_main.c TOL), 1e-5 in the model's standardized units (|got - want| / y_std).
 * Everything computed from the predictions inherits that error through its own formula:
 *   - the per-sample errors (DESIGN.md's E_rpm, E_P, E_T with the floors 300 rpm, 2 W):
 *     to first order |dE| <= dp (1 + |E|) / denominator, with dp = PRED_TOL y_std (for the
 *     power, |V| dI + |I| dV); allowed twice that (the first-order term only);
 *   - the channels' statistics and deviations (the same errors over the detector's floors,
 *     1,000 rpm and 50 W, averaged, less a median of other motors' values): the bound
 *     above is at most 1.8e-5 (1 + |s|) for the golden models' y_std and those floors,
 *     doubled by the common mode's subtraction: STAT_TOL = 5e-5 (1 + |s|), rounded up.
 * Measured (the default model's file): predictions 4.0e-6 std units on baseline and AVX2
 * against AVX-512 and on aarch64 NEON; statistics 1.1e-6 (x86), 9.3e-7 (aarch64). The
 * model-free channels (load, thermal) differ only where a compiler contracts their float64
 * arithmetic into FMA: 0 on x86-64, about 4e-15 on aarch64 (-ffp-contract=fast, setup.py's).
 * The signed deviations (cmp_engine_step_ex, cmp_engine_fault_detail) are the statistics
 * with their sign (STAT_TOL), and so are the values of the warning and fault events; every
 * other event value (a silence, a reading period, a clock step, a node, a throttle, an rpm)
 * is exact.
 */
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "cmp_engine.h"
#include "cmp_rnn.h"
#include "golden_common.h"

#define PRED_TOL 1e-5 /* standardized units, as golden_main.c TOL */
#define STAT_TOL 5e-5 /* times 1 + |value| */
#define E_RPM_FLOOR 300.0
#define E_POWER_FLOOR 2.0
#define KELVIN 273.15
#define MAX_INPUTS 1000000
#define MAX_NAME 64
#define ERROR_INPUTS 2000 /* the refused inputs' checks run on this much of the flight */

/* ---- the config's fields by name: engine_module.c's PARAMS (ENGINE_PARAMS), again */

typedef struct {
    const char *name;
    size_t offset;
    char type; /* 'd' double, 'i' int32 */
    int count;
} param_field;

#define D(f) {#f, offsetof(cmp_engine_config, f), 'd', 1}
#define I(f) {#f, offsetof(cmp_engine_config, f), 'i', 1}
static const param_field PARAMS[] = {
    I(n_motors),
    D(sample_period_s),
    I(input_filter),
    D(max_gap_s),
    D(idle_throttle),
    D(rpm_floor),
    D(power_floor_w),
    D(setpoint_timeout_s),
    D(telemetry_timeout_s),
    D(not_monitoring_s),
    D(clock_step_s),
    D(spool_up_s),
    D(common_cause_window_s),
    D(stall_rpm),
    D(stall_throttle),
    D(error_window_s),
    I(confirm_samples),
    I(error_jump),
    I(torque_smoothing),
    I(free_run_horizon),
    I(free_run_outputs),
    {"range_lo", offsetof(cmp_engine_config, range_lo), 'd', 4},
    {"range_hi", offsetof(cmp_engine_config, range_hi), 'd', 4},
    I(n_env),
    {"env_col", offsetof(cmp_engine_config, env_col), 'i', 2},
    {"env_lo", offsetof(cmp_engine_config, env_lo), 'd', 2},
    {"env_hi", offsetof(cmp_engine_config, env_hi), 'd', 2},
    D(envelope_throttle_hi),
    D(ld_ke),
    D(ld_resistance),
    D(ld_efficiency),
    D(ld_friction),
    D(ld_viscous),
    D(ld_inertia),
    D(ld_k_q),
    D(ld_floor_rad_s),
    D(ld_min_throttle),
    D(ld_period),
    D(th_loss_c),
    D(th_inv_rc),
    D(th_tau),
    D(th_reset),
    D(th_settle),
    I(error_history),
};
#undef D
#undef I
#define N_PARAMS (sizeof PARAMS / sizeof PARAMS[0])

/* ---- the file */

typedef struct {
    golden_model model;
    char isa[MAX_NAME + 1];
    cmp_engine_config cfg;
    size_t n_in, n_read, n_ev;
    cmp_input *in;
    cmp_assessment *want;
    double *want_stats; /* n_read x n_chan */
    double *want_devs;  /* n_read x n_chan, the signed deviations */
    cmp_event *want_ev;
    int64_t *want_ends; /* n_in: events entered up to and including each input */
    int state[CMP_ENG_MAX_MOTORS], reason[CMP_ENG_MAX_MOTORS];
    int faulted[CMP_ENG_MAX_MOTORS], signal[CMP_ENG_MAX_MOTORS], side[CMP_ENG_MAX_MOTORS];
    double period[CMP_ENG_MAX_MOTORS];
    double *devs; /* n_motors x n_chan */
    cmp_engine_counters counters;
    double margin;
} egold;

static void egold_free(egold *g) {
    golden_model_free(&g->model);
    free(g->in);
    free(g->want);
    free(g->want_stats);
    free(g->want_devs);
    free(g->want_ev);
    free(g->want_ends);
    free(g->devs);
    memset(g, 0, sizeof *g);
}

static int32_t i32_at(const unsigned char *b) {
    const uint32_t u = get_u32_at(b);
    int32_t v;
    memcpy(&v, &u, sizeof v);
    return v;
}

static int64_t i64_at(const unsigned char *b) {
    const uint64_t u = get_u64_at(b);
    int64_t v;
    memcpy(&v, &u, sizeof v);
    return v;
}

static int rd_text(reader *r, char *out) {
    const uint32_t n = rd_u32(r);
    const unsigned char *b = n <= MAX_NAME ? take(r, n) : NULL;
    if (!b) return -1;
    memcpy(out, b, n);
    out[n] = '\0';
    return 0;
}

static const char *read_params(reader *r, cmp_engine_config *cfg) {
    const uint32_t n = rd_u32(r);
    if (n != N_PARAMS) return "the params are not the engine's (count)";
    int seen[N_PARAMS] = {0};
    for (uint32_t k = 0; k < n; k++) {
        char name[MAX_NAME + 1];
        if (rd_text(r, name) < 0) return "truncated in the params";
        const param_field *f = NULL;
        for (size_t j = 0; j < N_PARAMS; j++) {
            if (strcmp(PARAMS[j].name, name) == 0) {
                f = &PARAMS[j];
                if (seen[j]++) return "a param given twice";
            }
        }
        if (!f) return "a param the engine's config does not have";
        if (rd_u32(r) != (uint32_t)f->count) return "a param of the wrong length";
        char *dst = (char *)cfg + f->offset;
        for (int j = 0; j < f->count; j++) {
            const double v = rd_f64(r);
            if (f->type == 'd') {
                memcpy(dst + (size_t)j * sizeof(double), &v, sizeof v);
            } else {
                if (!(v == floor(v) && v >= INT32_MIN && v <= INT32_MAX))
                    return "an integer param that is not an int32";
                const int32_t x = (int32_t)v;
                memcpy(dst + (size_t)j * sizeof(int32_t), &x, sizeof x);
            }
        }
    }
    return r->bad ? "truncated in the params" : NULL;
}

static const char *parse(egold *g, const unsigned char *data, size_t size) {
    reader r = {data, size, 0};
    const unsigned char *magic = take(&r, 8);
    if (!magic || memcmp(magic, "CMPENGD", 8) != 0) return "bad magic";
    if (rd_u32(&r) != 1) return "unsupported version";
    const char *why = golden_read_model(&r, &g->model);
    if (why) return why;
    if (rd_text(&r, g->isa) < 0) return "bad isa name";
    const uint32_t n_motors = rd_u32(&r);
    if (n_motors < 1 || n_motors > CMP_ENG_MAX_MOTORS) return "bad motor count";
    if ((why = read_params(&r, &g->cfg))) return why;
    if (g->cfg.n_motors != (int32_t)n_motors) return "n_motors differs from the params'";
    const uint32_t n_chan = rd_u32(&r);
    if (n_chan > CMP_ENG_MAX_CHAN) return "too many channels";
    g->cfg.n_chan = (int32_t)n_chan;
    for (uint32_t c = 0; c < n_chan; c++) {
        const unsigned char *b = take(&r, 5 * 4 + 2 * 8);
        if (!b) return "truncated in the channels";
        cmp_channel *ch = &g->cfg.chan[c];
        ch->source = i32_at(b);
        ch->signal = i32_at(b + 4);
        ch->n_filt = i32_at(b + 8);
        ch->is_signed = i32_at(b + 12);
        ch->common_mode = i32_at(b + 16);
        ch->bias = f64_at(b + 20);
        ch->tau = f64_at(b + 28);
    }
    const size_t C = n_chan, M = n_motors;

    g->n_in = rd_u32(&r);
    if (g->n_in < 1 || g->n_in > MAX_INPUTS) return "bad input count";
    g->in = aligned_alloc64(g->n_in * sizeof *g->in);
    if (!g->in) return "out of memory";
    for (size_t k = 0; k < g->n_in; k++) {
        const unsigned char *b = take(&r, 80);
        if (!b) return "truncated in the inputs";
        cmp_input *x = &g->in[k];
        memset(x, 0, sizeof *x);
        x->t = f64_at(b);
        x->throttle = f64_at(b + 8);
        x->age = f64_at(b + 16);
        x->rpm = f64_at(b + 24);
        x->voltage = f64_at(b + 32);
        x->current = f64_at(b + 40);
        x->temperature = f64_at(b + 48);
        x->error_count = i64_at(b + 56);
        x->kind = i32_at(b + 64);
        x->motor = i32_at(b + 68);
        x->flags = get_u32_at(b + 72);
        x->node = i32_at(b + 76);
    }

    g->n_read = rd_u32(&r);
    if (g->n_read > g->n_in) return "more readings than inputs";
    g->want = aligned_alloc64(g->n_read * sizeof *g->want);
    if (!g->want) return "out of memory";
    for (size_t k = 0; k < g->n_read; k++) {
        const unsigned char *b = take(&r, 132);
        if (!b) return "truncated in the assessments";
        cmp_assessment *a = &g->want[k];
        memset(a, 0, sizeof *a);
        a->t = f64_at(b);
        a->throttle = f64_at(b + 8);
        a->age = f64_at(b + 16);
        for (int j = 0; j < CMP_N_OUT; j++) {
            a->predicted[j] = f64_at(b + 24 + 8 * j);
            a->free_run[j] = f64_at(b + 56 + 8 * j);
        }
        for (int j = 0; j < 3; j++) a->errors[j] = f64_at(b + 88 + 8 * j);
        a->motor = i32_at(b + 112);
        a->state = i32_at(b + 116);
        a->reason = i32_at(b + 120);
        a->n_events = i32_at(b + 124);
        a->flags = get_u32_at(b + 128);
    }
    g->want_stats = rd_f64s(&r, g->n_read * C);
    g->want_devs = rd_f64s(&r, g->n_read * C);
    if (r.bad) return "truncated in the statistics";

    g->n_ev = rd_u32(&r);
    if (g->n_ev > g->n_in * (M + 6)) return "too many events";
    g->want_ev = aligned_alloc64(g->n_ev * sizeof *g->want_ev);
    if (!g->want_ev) return "out of memory";
    for (size_t k = 0; k < g->n_ev; k++) {
        const unsigned char *b = take(&r, 48);
        if (!b) return "truncated in the events";
        cmp_event *e = &g->want_ev[k];
        memset(e, 0, sizeof *e);
        e->t = f64_at(b);
        e->value = f64_at(b + 8);
        e->threshold = f64_at(b + 16);
        e->motors = get_u64_at(b + 24);
        e->motor = i32_at(b + 32);
        e->kind = i32_at(b + 36);
        e->signal = i32_at(b + 40);
        e->reason = i32_at(b + 44);
    }
    g->want_ends = aligned_alloc64(g->n_in * sizeof *g->want_ends);
    if (!g->want_ends) return "out of memory";
    for (size_t k = 0; k < g->n_in; k++) {
        const unsigned char *b = take(&r, 8);
        if (!b) return "truncated in the event ends";
        g->want_ends[k] = i64_at(b);
    }

    g->devs = aligned_alloc64(M * C * sizeof *g->devs);
    if (!g->devs) return "out of memory";
    for (size_t i = 0; i < M; i++) {
        const unsigned char *b = take(&r, 2 * 4 + 8 + 3 * 4);
        if (!b) return "truncated in the motors' ends";
        g->state[i] = i32_at(b);
        g->reason[i] = i32_at(b + 4);
        g->period[i] = f64_at(b + 8);
        g->faulted[i] = i32_at(b + 16);
        g->signal[i] = i32_at(b + 20);
        g->side[i] = i32_at(b + 24);
        for (size_t c = 0; c < C; c++) g->devs[i * C + c] = rd_f64(&r);
    }
    const unsigned char *b = take(&r, 32);
    if (!b) return "truncated in the counters";
    g->counters.common_mode_abstained = get_u64_at(b);
    g->counters.time_steps = get_u64_at(b + 8);
    g->counters.late_setpoints = get_u64_at(b + 16);
    g->counters.error_history_full = get_u64_at(b + 24);
    g->margin = rd_f64(&r);
    const unsigned char *end = take(&r, 8);
    if (!end || memcmp(end, "CMPEEND", 8) != 0) return "bad end magic";
    if (r.left != 0) return "trailing bytes";
    return NULL;
}

/* ---- running the engine */

static int is_reading(const cmp_input *x) {
    return x->kind == CMP_IN_READING || x->kind == CMP_IN_SAMPLE;
}

/* One run on a fresh engine: its memory, its outputs, what the engine says at the end. */
typedef enum {
    API_STEP,       /* cmp_engine_step */
    API_EX,         /* cmp_engine_step_ex with a deviations buffer */
    API_EX_NO_DEVS  /* cmp_engine_step_ex without */
} api;

typedef struct {
    void *mem;
    cmp_engine *e;
    cmp_assessment *a;
    double *stats, *devs; /* devs: API_EX only */
    cmp_event *ev;
    int64_t *ends;        /* per input, events entered up to and including it (chunks of 1) */
    size_t n_read, n_ev, calls, early; /* early: calls that stopped before their last input */
    cmp_status st;
    const char *why; /* NULL: ran to the end */
} run;

static void run_free(run *r) {
    free(r->mem);
    free(r->a);
    free(r->stats);
    free(r->devs);
    free(r->ev);
    free(r->ends);
    memset(r, 0, sizeof *r);
}

static cmp_engine *new_engine(const cmp_model *m, const cmp_engine_config *cfg, void **mem) {
    const size_t bytes = cmp_engine_bytes(m, cfg);
    *mem = bytes ? aligned_alloc64(bytes) : NULL;
    if (!*mem) return NULL;
    memset(*mem, 0xA5, bytes); /* init must not need zeroed memory */
    cmp_engine *e = NULL;
    if (cmp_engine_init(&e, m, cfg, *mem, bytes) != CMP_OK) return NULL;
    return e;
}

/* Inputs in calls of at most chunk each, with at most ev_cap free event records per call,
 * through the given entry point; a call that stops early is resumed where it stopped. */
static void run_inputs(run *r, const cmp_model *m, const cmp_engine_config *cfg,
                       const cmp_input *in, size_t n, size_t chunk, size_t ev_cap, api how) {
    memset(r, 0, sizeof *r);
    const size_t C = (size_t)cfg->n_chan, M = (size_t)cfg->n_motors;
    size_t readings = 0;
    for (size_t k = 0; k < n; k++) readings += (size_t)is_reading(&in[k]);
    const size_t ev_total = n * (M + 6) + 1, n_stats = readings * C + 1;
    r->a = aligned_alloc64((readings + 1) * sizeof *r->a);
    r->stats = aligned_alloc64(n_stats * sizeof *r->stats);
    r->devs = how == API_EX ? aligned_alloc64(n_stats * sizeof *r->devs) : NULL;
    r->ev = aligned_alloc64(ev_total * sizeof *r->ev);
    r->ends = chunk == 1 ? aligned_alloc64((n + 1) * sizeof *r->ends) : NULL;
    r->e = new_engine(m, cfg, &r->mem);
    if (!r->a || !r->stats || (how == API_EX && !r->devs) || !r->ev ||
        (chunk == 1 && !r->ends) || !r->e) {
        r->why = "no engine (out of memory or init failed)";
        return;
    }
    memset(r->a, 0, (readings + 1) * sizeof *r->a);
    memset(r->stats, 0, n_stats * sizeof *r->stats);
    if (r->devs) memset(r->devs, 0, n_stats * sizeof *r->devs);
    memset(r->ev, 0, ev_total * sizeof *r->ev);
    size_t pos = 0;
    while (pos < n) {
        const size_t len = n - pos < chunk ? n - pos : chunk;
        size_t cap = ev_total - r->n_ev;
        if (cap > ev_cap) cap = ev_cap;
        size_t got = 99, done = 99;
        cmp_assessment *a = r->a + r->n_read;
        double *stats = r->stats + r->n_read * C;
        if (how == API_STEP)
            r->st = cmp_engine_step(r->e, in + pos, len, a, stats, r->ev + r->n_ev, cap, &got,
                                    &done);
        else
            r->st = cmp_engine_step_ex(r->e, in + pos, len, a, stats,
                                       r->devs ? r->devs + r->n_read * C : NULL,
                                       r->ev + r->n_ev, cap, &got, &done);
        r->calls++;
        if (r->st != CMP_OK) {
            r->why = cmp_status_str(r->st);
            return;
        }
        if (done == 0 || done > len || got > cap) {
            r->why = "no progress, or more taken than given";
            return;
        }
        r->early += done < len;
        for (size_t k = pos; k < pos + done; k++) r->n_read += (size_t)is_reading(&in[k]);
        r->n_ev += got;
        if (r->ends) r->ends[pos] = (int64_t)r->n_ev;
        pos += done;
    }
}

/* ---- comparing */

static int same(double a, double b) { return (isnan(a) && isnan(b)) || a == b; }

static int bits_equal(double a, double b) { return memcmp(&a, &b, sizeof a) == 0; }

/* |got - want| / allowed, with NaN-ness exact (a mismatch counts as infinity) */
static double ratio(double got, double want, double allowed) {
    if (isnan(want) || isnan(got)) return isnan(want) && isnan(got) ? 0.0 : INFINITY;
    if (isinf(want) || isinf(got)) return got == want ? 0.0 : INFINITY;
    return fabs(got - want) / allowed;
}

static double stat_ratio(double got, double want) {
    return ratio(got, want, STAT_TOL * (1.0 + fabs(want)));
}

/* The first-order bound of the per-sample errors (the header's comment), doubled. */
static void error_allowed(const cmp_assessment *w, const float *y_std, double allowed[3]) {
    const double *p = w->predicted;
    const double dp[4] = {PRED_TOL * y_std[0], PRED_TOL * y_std[1], PRED_TOL * y_std[2],
                          PRED_TOL * y_std[3]};
    const double dpower = fabs(p[1]) * dp[2] + fabs(p[2]) * dp[1];
    const double den[3] = {fmax(p[0], E_RPM_FLOOR), fmax(fabs(p[1] * p[2]), E_POWER_FLOOR),
                           p[3] + KELVIN};
    const double d[3] = {dp[0], dpower, dp[3]};
    for (int j = 0; j < 3; j++) {
        const double v = 2.0 * d[j] * (1.0 + fabs(w->errors[j])) / fabs(den[j]);
        allowed[j] = isfinite(v) && v > 0.0 ? v : 1e-12;
    }
}

typedef struct {
    size_t decisions;  /* assessments whose motor, state, reason, t, throttle, age or n_events
                          differ, and events differing in anything but a statistic's value */
    size_t final;      /* the motors' ends and the counters */
    double pred, errs; /* worst ratio to the allowed, predictions and per-sample errors */
    double stats;      /* worst ratio, statistics, statistic event values, deviations */
    double pred_abs;   /* worst |got - want| / y_std */
    double stat_abs;   /* worst |got - want| of a statistic */
    double free_abs;   /* the same, of the model-free channels (load, thermal) */
    const char *why;   /* the first difference in decisions */
} diff;

static void compare(const egold *g, const run *r, diff *d) {
    memset(d, 0, sizeof *d);
    const size_t C = (size_t)g->cfg.n_chan, M = (size_t)g->cfg.n_motors;
    const float *ys = g->model.y_std;
    if (r->why || r->n_read != g->n_read || r->n_ev != g->n_ev) {
        d->decisions = 1;
        d->why = r->why ? r->why : "reading or event count";
        return;
    }
    for (size_t k = 0; k < g->n_read; k++) {
        const cmp_assessment *a = &r->a[k], *w = &g->want[k];
        if (a->motor != w->motor || a->state != w->state || a->reason != w->reason ||
            a->n_events != w->n_events || a->flags != w->flags || !same(a->t, w->t) ||
            !same(a->throttle, w->throttle) || !same(a->age, w->age)) {
            if (!d->decisions++) d->why = "an assessment's decision";
        }
        for (int j = 0; j < CMP_N_OUT; j++) {
            const double r1 = ratio(a->predicted[j], w->predicted[j], PRED_TOL * ys[j]);
            const double r2 = ratio(a->free_run[j], w->free_run[j], PRED_TOL * ys[j]);
            d->pred = fmax(d->pred, fmax(r1, r2));
            d->pred_abs = fmax(d->pred_abs, fmax(r1, r2) * PRED_TOL);
        }
        double allowed[3];
        error_allowed(w, ys, allowed);
        for (int j = 0; j < 3; j++)
            d->errs = fmax(d->errs, ratio(a->errors[j], w->errors[j], allowed[j]));
        for (size_t c = 0; c < C; c++) {
            const double got = r->stats[k * C + c], want = g->want_stats[k * C + c];
            d->stats = fmax(d->stats, stat_ratio(got, want));
            if (r->devs)
                d->stats = fmax(d->stats, stat_ratio(r->devs[k * C + c], g->want_devs[k * C + c]));
            if (isfinite(got) && isfinite(want)) {
                d->stat_abs = fmax(d->stat_abs, fabs(got - want));
                if (g->cfg.chan[c].source >= CMP_SRC_LOAD)
                    d->free_abs = fmax(d->free_abs, fabs(got - want));
            }
        }
    }
    for (size_t k = 0; k < g->n_ev; k++) {
        const cmp_event *e = &r->ev[k], *w = &g->want_ev[k];
        const int statistic =
            (w->kind == CMP_ST_WARNING || w->kind == CMP_ST_FAULT) && w->signal >= 0;
        if (e->motor != w->motor || e->kind != w->kind || e->signal != w->signal ||
            e->reason != w->reason || e->motors != w->motors || !same(e->t, w->t) ||
            !same(e->threshold, w->threshold) || (!statistic && !same(e->value, w->value))) {
            if (!d->decisions++) d->why = "an event";
        }
        if (statistic) d->stats = fmax(d->stats, stat_ratio(e->value, w->value));
    }
    const cmp_engine_counters c = cmp_engine_counters_of(r->e);
    if (memcmp(&c, &g->counters, sizeof c) != 0) d->final++;
    double devs[CMP_ENG_MAX_CHAN];
    for (size_t i = 0; i < M; i++) {
        int reason = -9, signal = -9, side = -9;
        const int state = cmp_engine_state(r->e, (int)i, &reason);
        const int faulted = cmp_engine_fault_detail(r->e, (int)i, &signal, &side, devs);
        const double period = cmp_engine_reading_period(r->e, (int)i);
        if (state != g->state[i] || reason != g->reason[i] || faulted != g->faulted[i] ||
            !same(period, g->period[i]))
            d->final++;
        if (faulted && (signal != g->signal[i] || side != g->side[i])) d->final++;
        for (size_t k = 0; faulted && k < C; k++)
            d->stats = fmax(d->stats, stat_ratio(devs[k], g->devs[i * C + k]));
    }
}

/* Field for field, bit for bit (not the struct's padding). */
static int same_assessment(const cmp_assessment *x, const cmp_assessment *y) {
#define FIELD(f) (memcmp(&x->f, &y->f, sizeof x->f) == 0)
    return FIELD(t) && FIELD(throttle) && FIELD(age) && FIELD(predicted) && FIELD(free_run) &&
           FIELD(errors) && FIELD(motor) && FIELD(state) && FIELD(reason) && FIELD(n_events) &&
           FIELD(flags);
#undef FIELD
}

/* Bit for bit the same outputs and ends (two runs of one forward pass); the deviations
 * where both have them. */
static int identical(const run *a, const run *b, size_t C, int M) {
    if (a->why || b->why || a->n_read != b->n_read || a->n_ev != b->n_ev) return 0;
    for (size_t k = 0; k < a->n_read; k++)
        if (!same_assessment(&a->a[k], &b->a[k])) return 0;
    if (memcmp(a->stats, b->stats, a->n_read * C * sizeof *a->stats) != 0) return 0;
    if (a->devs && b->devs && memcmp(a->devs, b->devs, a->n_read * C * sizeof *a->devs) != 0)
        return 0;
    if (memcmp(a->ev, b->ev, a->n_ev * sizeof *a->ev) != 0) return 0;
    const cmp_engine_counters ca = cmp_engine_counters_of(a->e), cb = cmp_engine_counters_of(b->e);
    if (memcmp(&ca, &cb, sizeof ca) != 0) return 0;
    for (int i = 0; i < M; i++) {
        int ra = 0, rb = 0, sa = 0, sb = 0, da = 0, db = 0;
        double va[CMP_ENG_MAX_CHAN], vb[CMP_ENG_MAX_CHAN];
        if (cmp_engine_state(a->e, i, &ra) != cmp_engine_state(b->e, i, &rb) || ra != rb)
            return 0;
        const int fa = cmp_engine_fault_detail(a->e, i, &sa, &da, va);
        if (fa != cmp_engine_fault_detail(b->e, i, &sb, &db, vb)) return 0;
        if (fa && (sa != sb || da != db || memcmp(va, vb, C * sizeof *va) != 0)) return 0;
        if (!bits_equal(cmp_engine_reading_period(a->e, i), cmp_engine_reading_period(b->e, i)))
            return 0;
    }
    return 1;
}

/* ---- the checks */

static void count_kinds(const egold *g, size_t *n_kinds, size_t *n_states) {
    int kinds[64] = {0}, states[CMP_ST_COUNT] = {0};
    *n_kinds = *n_states = 0;
    for (size_t k = 0; k < g->n_ev; k++) {
        const int kind = g->want_ev[k].kind;
        if (kind >= 0 && kind < 64 && !kinds[kind]++) (*n_kinds)++;
    }
    for (size_t k = 0; k < g->n_read; k++) {
        const int s = g->want[k].state;
        if (s >= 0 && s < CMP_ST_COUNT && !states[s]++) (*n_states)++;
    }
}

/* The smallest |statistic - threshold| / (1 + |threshold|) of the expected flight. */
static double threshold_margin(const egold *g) {
    const size_t C = (size_t)g->cfg.n_chan;
    double margin = INFINITY;
    for (size_t k = 0; k < g->n_read; k++) {
        for (size_t c = 0; c < C; c++) {
            const double s = g->want_stats[k * C + c], tau = g->cfg.chan[c].tau;
            if (!isnan(s)) margin = fmin(margin, fabs(s - tau) / (1.0 + fabs(tau)));
        }
    }
    return margin;
}

static void run_isa(const char *name, const egold *g, const cmp_model *m) {
    const char *isa = cmp_isa_name(m->isa);
    const size_t C = (size_t)g->cfg.n_chan;
    const int M = g->cfg.n_motors;
    run all;
    run_inputs(&all, m, &g->cfg, g->in, g->n_in, g->n_in, (size_t)-1, API_EX);
    diff d;
    compare(g, &all, &d);
    check(all.why == NULL && all.calls == 1, "%s %s: %zu inputs in one call of "
          "cmp_engine_step_ex (%s)", name, isa, g->n_in, all.why ? all.why : "ok");
    check(d.decisions == 0, "%s %s decisions: %zu readings, %zu events, states, reasons, flags "
          "and events exact (%zu differ%s%s)", name, isa, all.n_read, all.n_ev, d.decisions,
          d.why ? ": first " : "", d.why ? d.why : "");
    check(d.final == 0, "%s %s ends: every motor's state, reason, fault and reading period, "
          "the counters (%zu differ)", name, isa, d.final);
    check(d.pred <= 1.0, "%s %s predictions: max_err %.2e std units (one-step and free run, "
          "tol %.0e)", name, isa, d.pred_abs, PRED_TOL);
    check(d.errs <= 1.0, "%s %s per-sample errors: %.2f of their bound", name, isa, d.errs);
    check(d.stats <= 1.0, "%s %s statistics and deviations: max_err %.2e (model-free channels "
          "%.2e), %.2f of tol %.0e (1 + |s|)", name, isa, d.stat_abs, d.free_abs, d.stats,
          STAT_TOL);

    /* one input a call, through cmp_engine_step: the same, and each input's events are the
     * ones the Pipeline attributed to it */
    {
        run r;
        run_inputs(&r, m, &g->cfg, g->in, g->n_in, 1, (size_t)-1, API_STEP);
        const int ends = r.ends && !r.why &&
                         memcmp(r.ends, g->want_ends, g->n_in * sizeof *r.ends) == 0;
        check(identical(&all, &r, C, M) && ends, "%s %s chunks of 1 (cmp_engine_step): %zu "
              "calls, bit for bit the run at once, each input's events its own (%s)", name, isa,
              r.calls, r.why ? r.why : "ok");
        run_free(&r);
    }
    {
        run r;
        run_inputs(&r, m, &g->cfg, g->in, g->n_in, 7, (size_t)-1, API_EX);
        check(identical(&all, &r, C, M), "%s %s chunks of 7 (cmp_engine_step_ex): %zu calls, "
              "bit for bit the run at once, deviations too (%s)", name, isa, r.calls,
              r.why ? r.why : "ok");
        run_free(&r);
    }
    /* an event buffer with room for one input's events: the engine stops after each input
     * that leaves less, says so in n_done, and the caller goes on from there */
    {
        run r;
        const size_t need = (size_t)M + 6;
        run_inputs(&r, m, &g->cfg, g->in, g->n_in, g->n_in, need, API_EX_NO_DEVS);
        check(identical(&all, &r, C, M) && r.early > 0,
              "%s %s event buffer of %zu (cmp_engine_step_ex, no deviations): %zu calls, %zu "
              "stopped early, bit for bit the run at once (%s)", name, isa, need, r.calls,
              r.early, r.why ? r.why : "ok");
        run_free(&r);
    }
    run_free(&all);
}

/* After a refused input (n_done at it, nothing of it taken), the rest decides as if it had
 * never been there: ref is the run of the first n inputs, without it. */
static int refused_then_rest(const egold *g, const cmp_model *m, const run *ref, size_t n,
                             size_t at, cmp_input bad, cmp_status want, cmp_status *got_st,
                             size_t *got_done) {
    const size_t n1 = n + 1, C = (size_t)g->cfg.n_chan;
    cmp_input *in = aligned_alloc64(n1 * sizeof *in);
    run r;
    memset(&r, 0, sizeof r);
    int ok = 0;
    r.a = aligned_alloc64((ref->n_read + 1) * sizeof *r.a);
    r.stats = aligned_alloc64((ref->n_read * C + 1) * sizeof *r.stats);
    const size_t ev_total = n1 * ((size_t)g->cfg.n_motors + 6);
    r.ev = aligned_alloc64(ev_total * sizeof *r.ev);
    r.e = new_engine(m, &g->cfg, &r.mem);
    if (in && r.a && r.stats && r.ev && r.e && at < n) {
        memset(r.a, 0, (ref->n_read + 1) * sizeof *r.a);
        memset(r.stats, 0, (ref->n_read * C + 1) * sizeof *r.stats);
        memset(r.ev, 0, ev_total * sizeof *r.ev);
        memcpy(in, g->in, at * sizeof *in);
        in[at] = bad;
        memcpy(in + at + 1, g->in + at, (n - at) * sizeof *in);
        size_t got = 0, done = 0;
        *got_st = cmp_engine_step(r.e, in, n1, r.a, r.stats, r.ev, ev_total, &got, &done);
        *got_done = done;
        size_t read = 0;
        for (size_t k = 0; k < done && k < n1; k++) read += (size_t)is_reading(&in[k]);
        size_t got2 = 0, done2 = 0;
        const cmp_status st2 =
            done == at ? cmp_engine_step(r.e, in + at + 1, n1 - at - 1, r.a + read,
                                         r.stats + read * C, r.ev + got, ev_total - got, &got2,
                                         &done2)
                       : CMP_E_NULL;
        r.n_read = ref->n_read;
        r.n_ev = got + got2;
        ok = *got_st == want && done == at && st2 == CMP_OK && done2 == n1 - at - 1 &&
             identical(ref, &r, C, g->cfg.n_motors);
    }
    free(in);
    run_free(&r);
    return ok;
}

static size_t first_of(const egold *g, int (*pred)(const cmp_input *), size_t from) {
    for (size_t k = from; k < g->n_in; k++)
        if (pred(&g->in[k])) return k;
    return g->n_in;
}

static int is_tick(const cmp_input *x) { return x->kind == CMP_IN_TICK; }
static int is_setpoint(const cmp_input *x) { return x->kind == CMP_IN_SETPOINT; }

static void check_errors(const char *name, const egold *g, const cmp_model *m) {
    const cmp_engine_config *cfg = &g->cfg;
    const size_t bytes = cmp_engine_bytes(m, cfg);
    const size_t C = (size_t)cfg->n_chan;
    check(bytes > 0, "%s engine bytes: %zu for %d motors, %d channels", name, bytes,
          cfg->n_motors, cfg->n_chan);
    if (!bytes) return;
    unsigned char *mem = aligned_alloc64(bytes + CMP_ALIGN_BYTES);
    if (!mem) {
        check(0, "%s error paths: out of memory", name);
        return;
    }
    cmp_engine *e = NULL;

    /* NULL pointers: bytes, init, step and the queries */
    {
        cmp_engine *sentinel = (cmp_engine *)(void *)mem;
        e = sentinel;
        const int bytes_ok = cmp_engine_bytes(NULL, cfg) == 0 && cmp_engine_bytes(m, NULL) == 0;
        const cmp_status s1 = cmp_engine_init(NULL, m, cfg, mem, bytes);
        const cmp_status s2 = cmp_engine_init(&e, NULL, cfg, mem, bytes);
        const cmp_status s3 = cmp_engine_init(&e, m, NULL, mem, bytes);
        const cmp_status s4 = cmp_engine_init(&e, m, cfg, NULL, bytes);
        const int init_ok = s1 == CMP_E_NULL && s2 == CMP_E_NULL && s3 == CMP_E_NULL &&
                            s4 == CMP_E_NULL && e == sentinel;
        check(bytes_ok && init_ok, "%s error: NULL model/config -> bytes 0, NULL out/model/"
              "config/mem -> init %s, out untouched", name, cmp_status_str(s1));
        e = NULL;
        const cmp_status st = cmp_engine_init(&e, m, cfg, mem, bytes);
        cmp_assessment a[2];
        double stats[2 * CMP_ENG_MAX_CHAN];
        cmp_event ev[CMP_ENG_MAX_MOTORS + 6];
        const size_t cap = sizeof ev / sizeof ev[0];
        size_t got = 7, done = 7;
        const size_t rd = first_of(g, is_reading, 0);
        int ok = st == CMP_OK && e != NULL && rd < g->n_in;
        ok = ok && cmp_engine_step(NULL, g->in, 1, a, stats, ev, cap, &got, &done) == CMP_E_NULL;
        ok = ok && cmp_engine_step(e, g->in, 1, a, stats, ev, cap, NULL, &done) == CMP_E_NULL;
        ok = ok && cmp_engine_step(e, g->in, 1, a, stats, ev, cap, &got, NULL) == CMP_E_NULL;
        ok = ok && cmp_engine_step(e, NULL, 1, a, stats, ev, cap, &got, &done) == CMP_E_NULL &&
             got == 0 && done == 0;
        ok = ok && cmp_engine_step(e, g->in, 1, a, stats, NULL, cap, &got, &done) == CMP_E_NULL;
        /* n = 0 needs no buffers */
        got = done = 7;
        ok = ok && cmp_engine_step(e, NULL, 0, NULL, NULL, NULL, 0, &got, &done) == CMP_OK &&
             got == 0 && done == 0;
        /* the same for cmp_engine_step_ex */
        double devs[2 * CMP_ENG_MAX_CHAN];
        ok = ok && cmp_engine_step_ex(NULL, g->in, 1, a, stats, devs, ev, cap, &got, &done) ==
                       CMP_E_NULL;
        ok = ok && cmp_engine_step_ex(e, g->in, 1, a, stats, devs, ev, cap, NULL, &done) ==
                       CMP_E_NULL;
        ok = ok && cmp_engine_step_ex(e, g->in, 1, a, stats, devs, ev, cap, &got, NULL) ==
                       CMP_E_NULL;
        ok = ok && cmp_engine_step_ex(e, NULL, 1, a, stats, devs, ev, cap, &got, &done) ==
                       CMP_E_NULL;
        ok = ok && cmp_engine_step_ex(e, g->in, 1, a, stats, devs, NULL, cap, &got, &done) ==
                       CMP_E_NULL;
        got = done = 7;
        ok = ok && cmp_engine_step_ex(e, NULL, 0, NULL, NULL, NULL, NULL, 0, &got, &done) ==
                       CMP_OK && got == 0 && done == 0;
        check(ok, "%s error: step and step_ex with a NULL engine, count, done, inputs or event "
              "buffer -> %s; n = 0 -> ok", name, cmp_status_str(CMP_E_NULL));
        /* cmp_engine_step_ex refuses what cmp_engine_step does, at the same input */
        {
            cmp_input two[2] = {g->in[0], g->in[0]};
            two[1].motor = cfg->n_motors;
            void *xm = NULL;
            cmp_engine *x = new_engine(m, cfg, &xm);
            got = done = 7;
            const cmp_status sm = x ? cmp_engine_step_ex(x, two, 2, a, stats, devs, ev, cap,
                                                         &got, &done)
                                    : CMP_E_NULL;
            const size_t done_m = done;
            two[1] = g->in[0];
            two[1].kind = CMP_IN_TICK + 1;
            const cmp_status sk = x ? cmp_engine_step_ex(x, two + 1, 1, a, stats, devs, ev, cap,
                                                         &got, &done)
                                    : CMP_E_NULL;
            check(sm == CMP_E_MOTOR && done_m == 1 && sk == CMP_E_OPTION && done == 0,
                  "%s error: step_ex with a motor out of range -> %s (n_done %zu), an unknown "
                  "kind -> %s (n_done %zu)", name, cmp_status_str(sm), done_m,
                  cmp_status_str(sk), done);
            free(xm);
        }
        /* a reading without an assessment (or statistics) buffer: the inputs before it are
         * taken, n_done points at it */
        got = done = 7;
        const cmp_status sa = cmp_engine_step(e, g->in, rd + 1, NULL, stats, ev, cap, &got,
                                              &done);
        const size_t done_a = done;
        cmp_status ss = CMP_OK;
        size_t done_s = 0;
        if (C) {
            e = NULL;
            (void)cmp_engine_init(&e, m, cfg, mem, bytes);
            ss = cmp_engine_step(e, g->in, rd + 1, a, NULL, ev, cap, &got, &done_s);
        }
        check(sa == CMP_E_NULL && done_a == rd && (!C || (ss == CMP_E_NULL && done_s == rd)),
              "%s error: reading %zu without assessments -> %s (n_done %zu), without "
              "statistics -> %s (n_done %zu)", name, rd, cmp_status_str(sa), done_a,
              cmp_status_str(ss), done_s);
        const int q_ok = cmp_engine_config_of(NULL) == NULL &&
                         cmp_engine_fault_detail(NULL, 0, NULL, NULL, NULL) == 0 &&
                         isnan(cmp_engine_reading_period(NULL, 0)) &&
                         cmp_engine_state(NULL, 0, NULL) == -1 &&
                         cmp_engine_counters_of(NULL).time_steps == 0 &&
                         cmp_engine_state(e, -1, NULL) == -1 &&
                         cmp_engine_state(e, cfg->n_motors, NULL) == -1 &&
                         isnan(cmp_engine_reading_period(e, cfg->n_motors)) &&
                         cmp_engine_fault_detail(e, cfg->n_motors, NULL, NULL, NULL) == 0 &&
                         cmp_engine_state(e, 0, NULL) == CMP_ST_STARTING;
        const cmp_engine_config *held = cmp_engine_config_of(e);
        check(q_ok && held && memcmp(held, cfg, sizeof *cfg) == 0,
              "%s queries: NULL engine or motor out of range -> none; the config held is the "
              "config given", name);
    }
    /* the buffer: misaligned, one byte short; bigger is fine */
    {
        e = NULL;
        const cmp_status s1 = cmp_engine_init(&e, m, cfg, mem + 8, bytes);
        const cmp_status s2 = cmp_engine_init(&e, m, cfg, mem, bytes - 1);
        const cmp_status s3 = cmp_engine_init(&e, m, cfg, mem, 0);
        const int untouched = e == NULL;
        const cmp_status s4 = cmp_engine_init(&e, m, cfg, mem, bytes + CMP_ALIGN_BYTES);
        check(s1 == CMP_E_BUFFER && s2 == CMP_E_BUFFER && s3 == CMP_E_BUFFER && untouched &&
                  s4 == CMP_OK && e != NULL,
              "%s error: buffer misaligned by 8 -> %s, one byte short -> %s, empty -> %s; "
              "64 bytes more -> %s", name, cmp_status_str(s1), cmp_status_str(s2),
              cmp_status_str(s3), cmp_status_str(s4));
    }
    /* configs out of range: cmp_engine_bytes says 0, cmp_engine_init CMP_E_SHAPE */
    {
        int n_ok = 0, n_all = 0;
        char first[96] = "";
        for (int k = 0;; k++) {
            cmp_engine_config c = *cfg;
            const char *what = NULL;
            switch (k) {
            case 0: c.n_motors = 0, what = "n_motors 0"; break;
            case 1: c.n_motors = CMP_ENG_MAX_MOTORS + 1, what = "n_motors 65"; break;
            case 2: c.n_chan = -1, what = "n_chan -1"; break;
            case 3: c.n_chan = CMP_ENG_MAX_CHAN + 1, what = "n_chan 33"; break;
            case 4: c.chan[0].source = 4, what = "source 4"; break;
            case 5: c.chan[0].source = -1, what = "source -1"; break;
            case 6: c.chan[0].signal = 3, what = "signal 3"; break;
            case 7: c.chan[0].n_filt = 0, what = "n_filt 0"; break;
            case 8: c.chan[0].n_filt = CMP_ENG_MAX_FILT + 1, what = "n_filt 1001"; break;
            case 9: c.torque_smoothing = 0, what = "torque_smoothing 0"; break;
            case 10: c.torque_smoothing = 11, what = "torque_smoothing 11"; break;
            case 11: c.error_history = 0, what = "error_history 0"; break;
            case 12: c.error_history = (1 << 20) + 1, what = "error_history 2^20 + 1"; break;
            case 13: c.n_env = 3, what = "n_env 3"; break;
            case 14: c.confirm_samples = 0, what = "confirm_samples 0"; break;
            case 15: c.input_filter = -1, what = "input_filter -1"; break;
            case 16: c.input_filter = CMP_ENG_MAX_FILT + 1, what = "input_filter 1001"; break;
            case 17: c.max_gap_s = 0.0, what = "max_gap_s 0"; break;
            case 18: c.max_gap_s = NAN, what = "max_gap_s NaN"; break;
            case 19: c.sample_period_s = -0.01, what = "sample_period_s < 0"; break;
            case 20: c.free_run_outputs = 16, what = "free_run_outputs 16"; break;
            case 21: c.free_run_outputs = -1, what = "free_run_outputs -1"; break;
            default: break;
            }
            if (!what) break;
            if (k >= 4 && k <= 8 && c.n_chan < 1) continue;
            n_all++;
            e = NULL;
            const size_t b = cmp_engine_bytes(m, &c);
            const cmp_status st = cmp_engine_init(&e, m, &c, mem, bytes + CMP_ALIGN_BYTES);
            if (b == 0 && st == CMP_E_SHAPE && e == NULL)
                n_ok++;
            else if (!first[0])
                snprintf(first, sizeof first, "%s: bytes %zu, %s", what, b, cmp_status_str(st));
        }
        check(n_ok == n_all && n_all > 0, "%s error: %d of %d configs out of range -> bytes 0 "
              "and %s%s%s", name, n_ok, n_all, cmp_status_str(CMP_E_SHAPE),
              first[0] ? "; not " : "", first);
        /* parameters the streams refuse: bytes given, init CMP_E_OPTION */
        cmp_engine_config c = *cfg;
        c.free_run_horizon = g->model.spec.n_hist;
        e = NULL;
        const size_t b1 = cmp_engine_bytes(m, &c);
        const cmp_status s1 = cmp_engine_init(&e, m, &c, mem, bytes + CMP_ALIGN_BYTES);
        c = *cfg;
        c.idle_throttle = NAN;
        const cmp_status s2 = cmp_engine_init(&e, m, &c, mem, bytes + CMP_ALIGN_BYTES);
        check(b1 > 0 && s1 == CMP_E_OPTION && s2 == CMP_E_OPTION && e == NULL,
              "%s error: free_run_horizon = n_hist -> %s, idle_throttle NaN -> %s", name,
              cmp_status_str(s1), cmp_status_str(s2));
    }
    free(mem);

    /* refused inputs: a motor out of range or an unknown kind; n_done points at it, and the
     * rest decides as the flight without it (the flight's first ERROR_INPUTS inputs: time
     * under qemu) */
    const size_t n = g->n_in < ERROR_INPUTS ? g->n_in : ERROR_INPUTS;
    run ref;
    run_inputs(&ref, m, cfg, g->in, n, n, (size_t)-1, API_STEP);
    if (ref.why) {
        check(0, "%s refused inputs: the reference run failed (%s)", name, ref.why);
        run_free(&ref);
        return;
    }
    const size_t mid = first_of(g, is_reading, n / 2);
    const size_t sp = first_of(g, is_setpoint, n / 3);
    {
        cmp_input bad = g->in[mid];
        cmp_status st = CMP_OK;
        size_t done = 0;
        bad.motor = cfg->n_motors;
        const int ok1 = refused_then_rest(g, m, &ref, n, mid, bad, CMP_E_MOTOR, &st, &done);
        check(ok1, "%s error: reading %zu of motor %d -> %s (n_done %zu), the rest as without "
              "it", name, mid, bad.motor, cmp_status_str(st), done);
        bad.motor = -1;
        const int ok2 = refused_then_rest(g, m, &ref, n, mid, bad, CMP_E_MOTOR, &st, &done);
        check(ok2, "%s error: reading %zu of motor -1 -> %s (n_done %zu), the rest as without "
              "it", name, mid, cmp_status_str(st), done);
        const int ok3 = sp < n;
        bad = ok3 ? g->in[sp] : g->in[0];
        bad.motor = cfg->n_motors + 7;
        const int ok4 = ok3 && refused_then_rest(g, m, &ref, n, sp, bad, CMP_E_MOTOR, &st, &done);
        check(ok4, "%s error: set-point %zu of motor %d -> %s (n_done %zu), the rest as without "
              "it", name, sp, bad.motor, cmp_status_str(st), done);
        const int kinds[2] = {CMP_IN_TICK + 1, -1};
        for (int i = 0; i < 2; i++) {
            bad = g->in[mid];
            bad.kind = kinds[i];
            const int ok = refused_then_rest(g, m, &ref, n, mid, bad, CMP_E_OPTION, &st, &done);
            check(ok, "%s error: input %zu of kind %d -> %s (n_done %zu), the rest as without "
                  "it", name, mid, kinds[i], cmp_status_str(st), done);
        }
    }
    /* a tick's motor is not read: any value goes */
    {
        const size_t tk = first_of(g, is_tick, n / 2);
        cmp_input *in = aligned_alloc64(n * sizeof *in);
        run r;
        memset(&r, 0, sizeof r);
        int ok = tk < n && in != NULL;
        if (ok) {
            memcpy(in, g->in, n * sizeof *in);
            in[tk].motor = 1000;
            run_inputs(&r, m, cfg, in, n, n, (size_t)-1, API_STEP);
            ok = identical(&ref, &r, C, cfg->n_motors);
        }
        check(ok, "%s tick %zu of motor 1000: taken, the flight decides the same", name, tk);
        run_free(&r);
        free(in);
    }
    /* a full event buffer: less room than one input may need takes nothing */
    {
        void *emem = NULL;
        cmp_engine *fresh = new_engine(m, cfg, &emem);
        cmp_event ev[CMP_ENG_MAX_MOTORS + 6];
        cmp_assessment a[1];
        double stats[CMP_ENG_MAX_CHAN];
        size_t got = 7, done = 7;
        const size_t need = (size_t)cfg->n_motors + 6;
        const cmp_status st = fresh ? cmp_engine_step(fresh, g->in, g->n_in, a, stats, ev,
                                                      need - 1, &got, &done)
                                    : CMP_E_NULL;
        size_t got2 = 7, done2 = 7;
        const cmp_status st2 = fresh ? cmp_engine_step(fresh, g->in, g->n_in, a, stats, ev, 0,
                                                       &got2, &done2)
                                     : CMP_E_NULL;
        check(st == CMP_OK && done == 0 && got == 0 && st2 == CMP_OK && done2 == 0 && got2 == 0,
              "%s event buffer of %zu (one input may need %zu): nothing taken (n_done %zu), "
              "of 0: the same", name, need - 1, need, done);
        free(emem);
    }
    run_free(&ref);
}

static void run_file(const char *path) {
    const char *slash = strrchr(path, '/');
    const char *name = slash ? slash + 1 : path;
    size_t size = 0;
    unsigned char *data = read_file(path, &size);
    egold g;
    memset(&g, 0, sizeof g);
    const char *why = data ? parse(&g, data, size) : "cannot read the file";
    free(data);
    check(why == NULL, "%s load: %s", name, why ? why : "ok");
    if (why) {
        egold_free(&g);
        return;
    }
    size_t n_kinds = 0, n_states = 0;
    count_kinds(&g, &n_kinds, &n_states);
    printf("%s: %zu inputs, %zu readings, %zu events of %zu kinds, %zu states, %d motors, "
           "%d channels; expected from the %s forward pass\n",
           name, g.n_in, g.n_read, g.n_ev, n_kinds, n_states, g.cfg.n_motors, g.cfg.n_chan,
           g.isa);
    check(g.n_read > 0 && g.n_ev > 0 && n_states >= 3, "%s: the flight changes states (%zu "
          "states, %zu events)", name, n_states, g.n_ev);
    /* a statistic within its tolerance of the expected one is on the same side of its
     * threshold: the states cannot depend on the forward pass */
    const double margin = threshold_margin(&g);
    check(margin >= 2.0 * STAT_TOL && fabs(margin - g.margin) <= 1e-12 * margin,
          "%s thresholds: every statistic at least %.2e (1 + |tau|) from its threshold (2 x "
          "tol: %.0e; the file says %.2e)", name, margin, 2.0 * STAT_TOL, g.margin);

    const cmp_spec *s = &g.model.spec;
    cmp_status st;
    const size_t floats = cmp_model_arena_floats(s, &st);
    float *arena = st == CMP_OK ? aligned_alloc64(floats * sizeof(float)) : NULL;
    if (!arena) {
        check(0, "%s: model arena (%s)", name, cmp_status_str(st));
        egold_free(&g);
        return;
    }
    const cmp_isa isas[3] = {CMP_ISA_BASELINE, CMP_ISA_AVX2, CMP_ISA_AVX512};
    for (int i = 0; i < 3; i++) {
        if (!cmp_isa_available(isas[i])) {
            printf("SKIP %s %s: not available here\n", name, cmp_isa_name(isas[i]));
            continue;
        }
        cmp_model m;
        st = cmp_model_init(&m, s, arena, floats, isas[i]);
        if (st != CMP_OK) {
            check(0, "%s %s model init: %s", name, cmp_isa_name(isas[i]), cmp_status_str(st));
            continue;
        }
        /* the model's own moving average is the engine's */
        if (i == 0) {
            check(g.cfg.input_filter == g.model.input_filter, "%s config: input_filter %d is "
                  "the model's", name, g.cfg.input_filter);
            check_errors(name, &g, &m);
        }
        run_isa(name, &g, &m);
    }
    free(arena);
    egold_free(&g);
}

int main(int argc, char **argv) {
    if (argc < 2) {
        fprintf(stderr, "usage: %s FILE.egold...\n", argv[0]);
        return 2;
    }
    printf("isa: baseline %d, avx2 %d, avx512 %d\n", cmp_isa_available(CMP_ISA_BASELINE),
           cmp_isa_available(CMP_ISA_AVX2), cmp_isa_available(CMP_ISA_AVX512));
    for (int i = 1; i < argc; i++) run_file(argv[i]);
    return golden_summary();
}
