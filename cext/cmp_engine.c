/*
 * cmp_engine.c - the detector, written once (cmp_engine.h says what it decides and in which
 * order; companion/detect/oracle.py is the same rules in readable Python, with the reasons).
 *
 * Arithmetic is float64 throughout and in the oracle's order, operation for operation, never
 * contracted (below), so that the two agree to the last bit (the tests compare them exactly): the windows' running totals
 * are summed afresh once per window length, oldest first, as the oracle's sum() of its deque;
 * medians sort and take the middle (the mean of the two middle values when even). The
 * predictions are the compiled streams' (float32, cmp_stream.c), as the oracle's are.
 */
#include "cmp_engine.h"

#include <math.h>

/* The oracle's arithmetic is Python's: every operation rounded on its own. A fused
 * multiply-add (the build's -ffp-contract=fast, where the target has FMA: aarch64, or x86 with
 * COMPANION_NATIVE) rounds once and the model-free channels would differ from the oracle in the
 * last bits (measured 3.6e-15 on aarch64). So nothing is contracted here: gcc (the Pi's build)
 * honours its pragma; clang's -ffp-contract=fast overrides its own (clang 14 has no
 * fast-honor-pragmas), so a clang build for an FMA target is within 1e-14, not exact. */
#if defined(__clang__)
#pragma clang fp contract(off)
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif
#include <stdlib.h>
#include <string.h>

#define KELVIN_OFFSET 273.15
#define RPM_TO_RAD_S (2.0 * 3.14159265358979323846 / 60.0)
#define COULOMB_SMOOTHING_RAD_S 5.0
#define E1_RPM_FLOOR 300.0 /* the reported E_rpm, E_P: DESIGN.md's floors (residuals.py) */
#define E1_POWER_FLOOR 2.0

typedef struct {
    double start, sum, offset, amb_c, hat, r, t;
    long n;
} thermal_state;

typedef struct {
    /* the channels' windows: rings at chan_off within ring, a running total each */
    double *ring;
    double *totals, *latest;
    int32_t *fresh, *counts, *ring_len, *ring_head; /* head: index of the oldest */
    double window_t, last_t, setpoint_t, throttle;
    double sp_t[CMP_ENG_SP_HISTORY], sp_u[CMP_ENG_SP_HISTORY];
    int sp_len, sp_head; /* head: the oldest */
    double *err_t;
    int64_t *err_c;
    int err_len, err_head;
    double defined_since, driven_since;
    long stall_count;
    double prev_t, prev_rpm;
    int load_stale;
    double torque[CMP_ENG_MAX_TORQUE_SMOOTHING];
    int torque_len, torque_head;
    thermal_state th;
    int frozen;
    double undecided_since;
    int in_envelope, asymmetry_reported;
    double intervals[CMP_ENG_RATE_READINGS];
    int n_intervals, rate_checked;
    int resumed; /* cmp_engine_resume: the next reading starts the windows again */
    int faulted;
    double fault_t;
    int fault_signal, fault_side;
    double *fault_devs;
    int state, reason;
    int conflict;
} motor_mem;

struct cmp_engine {
    cmp_engine_config cfg;
    const cmp_model *model;
    cmp_stream one_step, free_run;
    motor_mem *motor;
    size_t chan_off[CMP_ENG_MAX_CHAN]; /* each channel's ring within a motor's */
    size_t ring_floats;                /* a motor's rings, all channels */
    int has_load, has_emf, has_thermal;
    double t_first, t_newest, offset;
    int common_cause_reported;
    cmp_engine_counters counters;
    /* scratch for one reading (set up once) */
    double *stats, *devs, *votes;
};

/* ------------------------------------------------------------------ memory */

static size_t align_up(size_t n) {
    return (n + CMP_ALIGN_BYTES - 1) / CMP_ALIGN_BYTES * CMP_ALIGN_BYTES;
}

static int config_ok(const cmp_engine_config *c) {
    if (c->n_motors < 1 || c->n_motors > CMP_ENG_MAX_MOTORS) return 0;
    if (c->n_chan < 0 || c->n_chan > CMP_ENG_MAX_CHAN) return 0;
    for (int k = 0; k < c->n_chan; k++) {
        const cmp_channel *ch = &c->chan[k];
        if (ch->source < CMP_SRC_ONE_STEP || ch->source > CMP_SRC_THERMAL) return 0;
        if (ch->signal < 0 || ch->signal > 2) return 0;
        if (ch->n_filt < 1 || ch->n_filt > CMP_ENG_MAX_FILT) return 0;
    }
    if (c->torque_smoothing < 1 || c->torque_smoothing > CMP_ENG_MAX_TORQUE_SMOOTHING) return 0;
    if (c->error_history < 1 || c->error_history > (1 << 20)) return 0;
    if (c->n_env < 0 || c->n_env > 2) return 0;
    for (int k = 0; k < c->n_env; k++) /* -1: the throttle; 0..3: a reading's value */
        if (c->env_col[k] < -1 || c->env_col[k] > 3) return 0;
    if (c->confirm_samples < 1) return 0;
    if (c->input_filter < 0 || c->input_filter > CMP_ENG_MAX_FILT) return 0;
    if (!(c->max_gap_s > 0.0) || !(c->sample_period_s > 0.0)) return 0;
    if (c->free_run_outputs < 0 || c->free_run_outputs > (int32_t)CMP_CL_ALL) return 0;
    return 1;
}

typedef struct {
    size_t engine, motors, rings, per_motor_d, per_motor_i, scratch, s1, s2, total;
} layout;

static layout plan(const cmp_model *m, const cmp_engine_config *c) {
    layout L;
    const size_t M = (size_t)c->n_motors, C = (size_t)c->n_chan;
    size_t ring = 0;
    for (size_t k = 0; k < C; k++) ring += (size_t)c->chan[k].n_filt;
    L.engine = align_up(sizeof(cmp_engine));
    L.motors = align_up(M * sizeof(motor_mem));
    L.rings = align_up(M * ring * sizeof(double));
    /* totals, latest, fault_devs, err_t per motor */
    L.per_motor_d = align_up(M * (3 * C + (size_t)c->error_history) * sizeof(double));
    /* err_c (int64) + fresh, counts, ring_len, ring_head (int32) */
    L.per_motor_i = align_up(M * ((size_t)c->error_history * sizeof(int64_t) +
                                  4 * C * sizeof(int32_t)));
    L.scratch = align_up((2 * C + M + 1) * sizeof(double));
    L.s1 = align_up(cmp_stream_bytes(m, c->n_motors, c->input_filter));
    L.s2 = L.s1;
    L.total = L.engine + L.motors + L.rings + L.per_motor_d + L.per_motor_i + L.scratch + L.s1 +
              L.s2;
    return L;
}

size_t cmp_engine_bytes(const cmp_model *m, const cmp_engine_config *cfg) {
    if (!m || !cfg || !config_ok(cfg)) return 0;
    return plan(m, cfg).total;
}

static void thermal_reset(thermal_state *th) {
    th->start = NAN;
    th->sum = 0.0;
    th->n = 0;
    th->offset = NAN;
    th->amb_c = NAN;
    th->hat = NAN;
    th->r = NAN;
    th->t = NAN;
}

static void window_clear(motor_mem *mm, int c) {
    mm->ring_len[c] = 0;
    mm->ring_head[c] = 0;
    mm->totals[c] = 0.0;
    mm->fresh[c] = 0;
    mm->counts[c] = 0;
    mm->latest[c] = NAN;
}

cmp_status cmp_engine_init(cmp_engine **out, const cmp_model *m, const cmp_engine_config *cfg,
                           void *mem, size_t bytes) {
    if (!out || !m || !cfg || !mem) return CMP_E_NULL;
    if (!config_ok(cfg)) return CMP_E_SHAPE;
    const layout L = plan(m, cfg);
    if (bytes < L.total || ((uintptr_t)mem % CMP_ALIGN_BYTES) != 0) return CMP_E_BUFFER;
    memset(mem, 0, L.total);
    char *p = mem;
    cmp_engine *e = (cmp_engine *)(void *)p;
    p += L.engine;
    e->cfg = *cfg;
    e->model = m;
    e->motor = (motor_mem *)(void *)p;
    p += L.motors;
    double *rings = (double *)(void *)p;
    p += L.rings;
    double *pd = (double *)(void *)p;
    p += L.per_motor_d;
    char *pi = p;
    p += L.per_motor_i;
    double *scratch = (double *)(void *)p;
    p += L.scratch;
    void *s1 = p;
    p += L.s1;
    void *s2 = p;
    const int M = cfg->n_motors, C = cfg->n_chan, H = cfg->error_history;
    size_t off = 0;
    for (int k = 0; k < C; k++) {
        e->chan_off[k] = off;
        off += (size_t)cfg->chan[k].n_filt;
        const cmp_channel *ch = &cfg->chan[k];
        if (ch->source == CMP_SRC_LOAD && ch->signal == 0) e->has_load = 1;
        if (ch->source == CMP_SRC_LOAD && ch->signal == 1) e->has_emf = 1;
        if (ch->source == CMP_SRC_THERMAL) e->has_thermal = 1;
    }
    e->ring_floats = off;
    for (int i = 0; i < M; i++) {
        motor_mem *mm = &e->motor[i];
        mm->ring = rings + (size_t)i * off;
        mm->totals = pd;
        pd += C;
        mm->latest = pd;
        pd += C;
        mm->fault_devs = pd;
        pd += C;
        mm->err_t = pd;
        pd += H;
        mm->err_c = (int64_t *)(void *)pi;
        pi += (size_t)H * sizeof(int64_t);
        mm->fresh = (int32_t *)(void *)pi;
        pi += (size_t)C * sizeof(int32_t);
        mm->counts = (int32_t *)(void *)pi;
        pi += (size_t)C * sizeof(int32_t);
        mm->ring_len = (int32_t *)(void *)pi;
        pi += (size_t)C * sizeof(int32_t);
        mm->ring_head = (int32_t *)(void *)pi;
        pi += (size_t)C * sizeof(int32_t);
        for (int c = 0; c < C; c++) {
            window_clear(mm, c);
            mm->fault_devs[c] = NAN;
        }
        mm->window_t = mm->last_t = mm->setpoint_t = mm->throttle = NAN;
        mm->defined_since = mm->driven_since = mm->prev_t = mm->prev_rpm = NAN;
        mm->undecided_since = NAN;
        mm->fault_t = NAN;
        mm->fault_signal = CMP_SIG_NONE;
        mm->in_envelope = 1;
        mm->state = CMP_ST_STARTING;
        mm->reason = CMP_RS_NONE;
        thermal_reset(&mm->th);
    }
    e->stats = scratch;
    e->devs = scratch + C;
    e->votes = scratch + 2 * C;
    e->t_first = e->t_newest = NAN;
    e->offset = 0.0;
    cmp_status st = cmp_stream_init(&e->one_step, m, M, cfg->input_filter, cfg->max_gap_s,
                                    s1, L.s1);
    if (st == CMP_OK)
        st = cmp_stream_init(&e->free_run, m, M, cfg->input_filter, cfg->max_gap_s, s2, L.s2);
    const float anchor = (float)cfg->idle_throttle;
    if (st == CMP_OK) st = cmp_stream_set_closed_loop(&e->one_step, 0, anchor);
    if (st == CMP_OK)
        st = cmp_stream_set_closed_loop(&e->free_run, (unsigned)cfg->free_run_outputs, anchor);
    if (st == CMP_OK) st = cmp_stream_set_anchor_period(&e->free_run, cfg->free_run_horizon);
    if (st != CMP_OK) return st;
    *out = e;
    return CMP_OK;
}

const cmp_engine_config *cmp_engine_config_of(const cmp_engine *e) { return e ? &e->cfg : NULL; }

/* ------------------------------------------------------------------ helpers */

static int cmp_double(const void *a, const void *b) {
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

/* statistics.median of n finite values (sorted in place) */
static double median_of(double *v, int n) {
    qsort(v, (size_t)n, sizeof *v, cmp_double);
    const int h = n / 2;
    return n % 2 ? v[h] : (v[h - 1] + v[h]) / 2.0;
}

static void emit(cmp_event *ev, size_t *n_ev, double t, int motor, int kind, int signal,
                 double value, double threshold, int reason, uint64_t motors) {
    cmp_event *x = &ev[(*n_ev)++];
    x->t = t;
    x->motor = motor;
    x->kind = kind;
    x->signal = signal;
    x->value = value;
    x->threshold = threshold;
    x->reason = reason;
    x->motors = motors;
}

/* The internal time of an input stamped t; re-anchors on a backward step (oracle _clock). */
static double clock_of(cmp_engine *e, double t, cmp_event *ev, size_t *n_ev) {
    double ti = t + e->offset;
    const double newest = e->t_newest;
    if (!isfinite(ti)) return ti;
    if (!isnan(newest) && ti < newest - e->cfg.clock_step_s) {
        e->offset += newest - ti + e->cfg.sample_period_s;
        emit(ev, n_ev, t, -1, CMP_EV_TIME_STEP, CMP_SIG_NONE, ti - newest, e->cfg.clock_step_s,
             CMP_RS_NONE, 0);
        e->counters.time_steps++;
        ti = t + e->offset;
    }
    if (!(ti <= newest)) e->t_newest = ti;
    return ti;
}

static void timeouts(cmp_engine *e, double t, double t_in, cmp_event *ev, size_t *n_ev) {
    if (isnan(e->t_first)) e->t_first = t;
    const double limit = e->cfg.telemetry_timeout_s;
    for (int i = 0; i < e->cfg.n_motors; i++) {
        motor_mem *m = &e->motor[i];
        const double last = isnan(m->last_t) ? e->t_first : m->last_t;
        if (t - last > limit && m->state != CMP_ST_TELEMETRY_LOST && !m->faulted) {
            m->state = CMP_ST_TELEMETRY_LOST;
            m->reason = CMP_RS_NONE;
            emit(ev, n_ev, t_in, i, CMP_ST_TELEMETRY_LOST, CMP_SIG_NONE, t - last, limit,
                 CMP_RS_NONE, 0);
        }
    }
}

/* motor_memory.take_setpoint: 0 if older than the newest (ignored) */
static int take_setpoint(motor_mem *m, double t, double u) {
    if (t < m->setpoint_t) return 0;
    if (!isnan(m->setpoint_t)) {
        if (m->sp_len == CMP_ENG_SP_HISTORY) { /* a deque with maxlen: the oldest goes */
            m->sp_t[m->sp_head] = m->setpoint_t;
            m->sp_u[m->sp_head] = m->throttle;
            m->sp_head = (m->sp_head + 1) % CMP_ENG_SP_HISTORY;
        } else {
            const int k = (m->sp_head + m->sp_len) % CMP_ENG_SP_HISTORY;
            m->sp_t[k] = m->setpoint_t;
            m->sp_u[k] = m->throttle;
            m->sp_len++;
        }
    }
    m->setpoint_t = t;
    m->throttle = u;
    return 1;
}

static void setpoint_at(const motor_mem *m, double t, double *u, double *age) {
    if (m->setpoint_t <= t) {
        *u = m->throttle;
        *age = t - m->setpoint_t;
        return;
    }
    for (int j = m->sp_len - 1; j >= 0; j--) { /* newest first */
        const int k = (m->sp_head + j) % CMP_ENG_SP_HISTORY;
        if (m->sp_t[k] <= t) {
            *u = m->sp_u[k];
            *age = t - m->sp_t[k];
            return;
        }
    }
    *u = NAN;
    *age = INFINITY;
}

/* ------------------------------------------------------------------ channels' inputs */

static void signed_errors_one(const float p[4], const double x[4], double u, double idle,
                              double rpm_floor, double power_floor, double e[3]) {
    if (!(u >= idle)) {
        e[0] = e[1] = e[2] = NAN;
        return;
    }
    const double p0 = p[0], p1 = p[1], p2 = p[2], p3 = p[3];
    const double p_hat = p1 * p2;
    e[0] = !isnan(p0) ? (x[0] - p0) / (p0 >= rpm_floor ? p0 : rpm_floor) : NAN;
    const double a = fabs(p_hat);
    e[1] = !isnan(p_hat) ? (x[1] * x[2] - p_hat) / (a >= power_floor ? a : power_floor) : NAN;
    e[2] = (x[3] - p3) / (p3 + KELVIN_OFFSET);
}

static double load_error(const cmp_engine_config *k, double dt, double rpm_prev, double rpm,
                         double voltage, double current, double throttle, double idle) {
    if (!(dt > 0.0 && throttle >= idle)) return NAN;
    if (k->ld_period > 0.0) {
        double n = nearbyint(dt / k->ld_period); /* round half to even, as Python's round */
        if (!(n >= 1.0)) n = 1.0;
        dt = k->ld_period * n;
    }
    const double ke = k->ld_ke, r = k->ld_resistance;
    const double w = rpm * RPM_TO_RAD_S;
    const double kw = ke * w;
    const double power = voltage * current;
    const double disc = kw * kw + 4.0 * r * k->ld_efficiency * power;
    if (isnan(disc) || isnan(rpm_prev)) return NAN;
    if (!(power > 0.0 && throttle >= k->ld_min_throttle)) return 0.0;
    const double i_m = (sqrt(disc > 0.0 ? disc : 0.0) - kw) / (2.0 * r);
    const double w_prev = rpm_prev * RPM_TO_RAD_S;
    const double dw = w - w_prev;
    double q = ke * i_m + ke * ke * dw / (2.0 * r) -
               k->ld_friction * tanh(w / COULOMB_SMOOTHING_RAD_S);
    q -= k->ld_viscous * w + k->ld_inertia * dw / dt;
    const double lo = k->ld_floor_rad_s, k_q = k->ld_k_q;
    return (q - k_q * w * w) / (k_q * (w > lo ? w : lo) * (w_prev > lo ? w_prev : lo));
}

static double emf_error(const cmp_engine_config *k, double rpm, double voltage, double current,
                        double throttle, double idle) {
    if (!(throttle >= idle) || isnan(rpm) || isnan(voltage) || isnan(current)) return NAN;
    const double w = rpm * RPM_TO_RAD_S;
    const int evidence = voltage * current > 0.0 && throttle >= k->ld_min_throttle &&
                         throttle > 0.0;
    if (!(evidence && w >= k->ld_floor_rad_s)) return 0.0;
    const double i_m = k->ld_efficiency * current / throttle;
    return (throttle * voltage - k->ld_resistance * i_m) / (k->ld_ke * w) - 1.0;
}

static double thermal_push(const cmp_engine_config *k, thermal_state *th, double t,
                           double voltage, double current, double temperature) {
    double dt = t - th->t;
    if (!(dt <= k->th_reset)) {
        if (isnan(th->amb_c)) th->amb_c = temperature * k->th_inv_rc;
        th->hat = temperature;
        th->r = 0.0;
        th->start = t;
        th->sum = 0.0;
        th->n = 1;
        th->offset = NAN;
        th->t = t;
        return 0.0;
    }
    if (dt < 0.0) dt = 0.0;
    const double hat = th->hat =
        (th->hat + dt * (k->th_loss_c * fabs(voltage * current) + th->amb_c)) /
        (1.0 + dt * k->th_inv_rc);
    const double err = temperature - hat;
    double r;
    if (!isnan(th->offset)) {
        r = th->r;
        r += dt / (k->th_tau + dt) * (err - th->offset - r);
        th->r = r;
    } else if (t - th->start < k->th_settle) {
        th->sum += err;
        th->n++;
        r = 0.0;
    } else {
        th->offset = th->sum / (double)th->n;
        r = th->r = dt / (k->th_tau + dt) * (err - th->offset);
    }
    th->t = t;
    return r;
}

/* ------------------------------------------------------------------ one reading */

/* has_ec: 1 a counter, 0 none, -1 one beyond int64 (no counter: the reading is invalid) */
static int valid_reading(cmp_engine *e, motor_mem *m, double t, double u, const double x[4],
                         int has_ec, int64_t ec) {
    const cmp_engine_config *c = &e->cfg;
    int ok = isfinite(t) && isfinite(u);
    if (ok) {
        for (int j = 0; j < 4; j++) {
            if (!(isfinite(x[j]) && c->range_lo[j] <= x[j] && x[j] <= c->range_hi[j])) {
                ok = 0;
                break;
            }
        }
    }
    if (has_ec < 0) ok = 0;
    if (has_ec > 0) {
        const int H = c->error_history;
        if (m->err_len == H) { /* full: the oldest goes early (counted) */
            m->err_head = (m->err_head + 1) % H;
            m->err_len--;
            e->counters.error_history_full++;
        }
        const int k = (m->err_head + m->err_len) % H;
        m->err_t[k] = t;
        m->err_c[k] = ec;
        m->err_len++;
        while (m->err_len && m->err_t[m->err_head] < t - c->error_window_s) {
            m->err_head = (m->err_head + 1) % H;
            m->err_len--;
        }
        /* the newest entry is never popped when t is a number: err_len >= 1 (a NaN t pops
         * nothing: NaN < x is false); the difference as the oracle's integers take it, without
         * int64's wrap: a counter below the oldest is no jump, one above it by at least the
         * jump is */
        const int64_t oldest = m->err_c[m->err_head];
        ok = ok && (ec < oldest || (uint64_t)ec - (uint64_t)oldest < (uint64_t)c->error_jump);
    }
    return ok && !m->conflict;
}

static void check_rate(cmp_engine *e, int i, motor_mem *m, double t_in, cmp_event *ev,
                       size_t *n_ev) {
    m->rate_checked = 1;
    double v[CMP_ENG_RATE_READINGS];
    memcpy(v, m->intervals, sizeof(double) * (size_t)m->n_intervals);
    const double period = median_of(v, m->n_intervals);
    const double sp = e->cfg.sample_period_s;
    if (period > e->cfg.max_gap_s)
        emit(ev, n_ev, t_in, i, CMP_EV_RATE_TOO_LOW, CMP_SIG_NONE, period, e->cfg.max_gap_s,
             CMP_RS_NONE, 0);
    else if (!(0.5 * sp <= period && period <= 1.5 * sp))
        emit(ev, n_ev, t_in, i, CMP_EV_RATE_MISMATCH, CMP_SIG_NONE, period, sp, CMP_RS_NONE, 0);
}

static void common_cause(cmp_engine *e, double t_in, cmp_event *ev, size_t *n_ev) {
    if (e->common_cause_reported) return;
    const int M = e->cfg.n_motors;
    const int need = (M + 1) / 2 + 1; /* rules.common_cause_quorum: ceil(n/2) + 1 */
    int idx[CMP_ENG_MAX_MOTORS], n = 0;
    for (int i = 0; i < M; i++)
        if (e->motor[i].faulted) idx[n++] = i;
    /* sorted by (time, motor): insertion sort, a few motors */
    for (int a = 1; a < n; a++) {
        const int v = idx[a];
        int b = a - 1;
        while (b >= 0 && (e->motor[idx[b]].fault_t > e->motor[v].fault_t ||
                          (e->motor[idx[b]].fault_t == e->motor[v].fault_t && idx[b] > v))) {
            idx[b + 1] = idx[b];
            b--;
        }
        idx[b + 1] = v;
    }
    for (int k = need - 1; k < n; k++) {
        const double t = e->motor[idx[k]].fault_t;
        uint64_t mask = 0;
        int count = 0;
        for (int j = 0; j <= k; j++) {
            if (t - e->motor[idx[j]].fault_t <= e->cfg.common_cause_window_s) {
                mask |= (uint64_t)1 << idx[j];
                count++;
            }
        }
        if (count >= need) {
            e->common_cause_reported = 1;
            emit(ev, n_ev, t_in, -1, CMP_EV_COMMON_CAUSE, CMP_SIG_NONE, NAN, NAN, CMP_RS_NONE,
                 mask);
            return;
        }
    }
}

static void envelope_asymmetry(cmp_engine *e, int i, motor_mem *m, double t, double t_in,
                               double u, cmp_event *ev, size_t *n_ev) {
    if (m->asymmetry_reported) return;
    const double limit = e->cfg.telemetry_timeout_s;
    int fresh = 0, inside = 1;
    for (int j = 0; j < e->cfg.n_motors; j++) {
        const motor_mem *o = &e->motor[j];
        if (o == m || !(t - o->last_t <= limit)) continue;
        fresh++;
        if (!o->in_envelope) inside = 0;
    }
    if (fresh && inside) {
        m->asymmetry_reported = 1;
        emit(ev, n_ev, t_in, i, CMP_EV_ENVELOPE_ASYMMETRY, CMP_SIG_NONE, u,
             e->cfg.envelope_throttle_hi, CMP_RS_NONE, 0);
    }
}

typedef struct {
    int idx;
    double s, tau;
} detail;

static void assess(cmp_engine *e, int i, motor_mem *m, double t, double t_in, double u,
                   double age, const double x[4], int has_ec, int64_t ec, int gap,
                   cmp_assessment *a, double *stats_out, double *devs_out, cmp_event *ev,
                   size_t *n_ev) {
    const cmp_engine_config *cfg = &e->cfg;
    const int C = cfg->n_chan;
    memset(a, 0, sizeof *a); /* the record whole, its padding too: the same bytes every run */
    const int valid = valid_reading(e, m, t, u, x, has_ec, ec);
    const int lost = !(isfinite(u) && age <= cfg->setpoint_timeout_s);
    int env = 1;
    for (int k = 0; k < cfg->n_env; k++) {
        const double v = cfg->env_col[k] < 0 ? u : x[cfg->env_col[k]];
        if (!(cfg->env_lo[k] <= v && v <= cfg->env_hi[k])) {
            env = 0;
            break;
        }
    }
    m->in_envelope = env;
    const int feed = valid && !lost;
    float p1[4], pf[4];
    const float fu = (float)u, f0 = (float)x[0], f1 = (float)x[1], f2 = (float)x[2],
                f3 = (float)x[3];
    const float nf = NAN;
    (void)cmp_stream_push(&e->one_step, i, t, feed ? fu : nf, feed ? f0 : nf, feed ? f1 : nf,
                          feed ? f2 : nf, feed ? f3 : nf, p1);
    const int fe = feed && env;
    (void)cmp_stream_push(&e->free_run, i, t, fe ? fu : nf, fe ? f0 : nf, fe ? f1 : nf,
                          fe ? f2 : nf, fe ? f3 : nf, pf);
    const double idle = cfg->idle_throttle;
    double e1[3], ef[3];
    signed_errors_one(p1, x, u, idle, cfg->rpm_floor, cfg->power_floor_w, e1);
    signed_errors_one(pf, x, u, idle, cfg->rpm_floor, cfg->power_floor_w, ef);
    const int ready = !isnan(p1[0]) && !isnan(p1[1]) && !isnan(p1[2]) && !isnan(p1[3]);
    const int usable = feed && ready && u >= idle && !isnan(e1[0]) && !isnan(e1[1]) &&
                       !isnan(e1[2]);
    int active = 0, hold;
    if (!usable) {
        hold = 0;
        m->frozen = 0;
        m->defined_since = NAN;
    } else if (!env) {
        hold = 1;
        m->frozen = 1;
        m->defined_since = NAN;
    } else {
        if (!isnan(ef[0]) && !isnan(ef[1])) {
            if (isnan(m->defined_since)) m->defined_since = t;
            active = t - m->defined_since >= cfg->spool_up_s;
        } else {
            m->defined_since = NAN;
        }
        hold = !active && m->frozen;
        if (active) m->frozen = 0;
    }
    double *stats = e->stats, *devs = e->devs;
    for (int c = 0; c < C; c++) stats[c] = devs[c] = NAN;
    int filled = 0, over_any = 0, abstained = 0, side = 0;
    detail crossed = {CMP_SIG_NONE, NAN, NAN}, confirmed = {CMP_SIG_NONE, NAN, NAN};
    int have_crossed = 0, have_confirmed = 0;
    const int restart_load = active && m->load_stale;
    m->load_stale = hold;
    double el = NAN, em = NAN;
    if (e->has_load) {
        if (active && !restart_load) {
            el = load_error(cfg, t - m->prev_t, m->prev_rpm, x[0], x[1], x[2], u, idle);
            const int S = cfg->torque_smoothing;
            const double v = isnan(el) ? 0.0 : el;
            if (m->torque_len == S) {
                m->torque[m->torque_head] = v;
                m->torque_head = (m->torque_head + 1) % S;
            } else {
                m->torque[(m->torque_head + m->torque_len) % S] = v;
                m->torque_len++;
            }
            double sum = 0.0;
            for (int j = 0; j < m->torque_len; j++) sum += m->torque[(m->torque_head + j) % S];
            el = sum / m->torque_len;
        } else if (m->torque_len) {
            m->torque_len = 0;
            m->torque_head = 0;
        }
    }
    if (e->has_emf && active) {
        em = emf_error(cfg, x[0], x[1], x[2], u, idle);
        if (isnan(em)) em = 0.0;
    }
    m->prev_t = t;
    m->prev_rpm = x[0];
    double eth = NAN;
    if (e->has_thermal) {
        if (m->conflict) m->th.t = NAN; /* restart */
        eth = valid ? thermal_push(cfg, &m->th, t, x[1], x[2], x[3]) : m->th.r;
    }
    const double errs[4][3] = {{e1[0], e1[1], e1[2]}, {ef[0], ef[1], ef[2]}, {el, em, NAN},
                               {NAN, NAN, eth}};
    if (!hold) m->window_t = t;
    const double limit = cfg->telemetry_timeout_s;
    int voters[CMP_ENG_MAX_MOTORS], n_voters = 0;
    for (int j = 0; j < cfg->n_motors; j++)
        if (j != i && t - e->motor[j].window_t <= limit) voters[n_voters++] = j;
    for (int c = 0; !hold && c < C; c++) {
        const cmp_channel *ch = &cfg->chan[c];
        if (!active || (restart_load && ch->source == CMP_SRC_LOAD)) {
            window_clear(m, c);
            continue;
        }
        const double err = errs[ch->source][ch->signal];
        const double v = ch->is_signed ? err : fabs(err);
        const int n = ch->n_filt;
        double *ring = m->ring + e->chan_off[c];
        const int f = m->fresh[c] + 1;
        double total;
        int len = m->ring_len[c], head = m->ring_head[c];
        if (f >= n) {
            if (len == n) { /* append: the oldest goes */
                ring[head] = v;
                head = (head + 1) % n;
            } else {
                ring[(head + len) % n] = v;
                len++;
            }
            total = 0.0;
            for (int j = 0; j < len; j++) total += ring[(head + j) % n];
            m->totals[c] = total;
            m->fresh[c] = 0;
        } else if (len == n) {
            total = m->totals[c] = m->totals[c] + (v - ring[head]);
            ring[head] = v;
            head = (head + 1) % n;
            m->fresh[c] = f;
        } else {
            m->totals[c] += v;
            ring[(head + len) % n] = v;
            len++;
            m->fresh[c] = f;
            m->counts[c] = 0;
            m->latest[c] = NAN;
            m->ring_len[c] = len;
            m->ring_head[c] = head;
            continue;
        }
        m->ring_len[c] = len;
        m->ring_head[c] = head;
        double raw = m->latest[c] = total / n;
        if (ch->common_mode) {
            double *votes = e->votes;
            int nv = 0;
            votes[nv++] = raw;
            for (int j = 0; j < n_voters; j++) {
                const double w = e->motor[voters[j]].latest[c];
                if (!isnan(w)) votes[nv++] = w;
            }
            if (nv - 1 < CMP_ENG_MIN_OTHERS) {
                m->counts[c] = 0;
                abstained = 1;
                e->counters.common_mode_abstained++;
                continue;
            }
            raw -= median_of(votes, nv);
        }
        const double dev = ch->is_signed ? raw - ch->bias : raw;
        devs[c] = dev;
        const double s = fabs(dev);
        stats[c] = s;
        if (!isnan(s)) filled++;
        const double tau = ch->tau;
        int k = m->counts[c];
        if (dev > tau) { /* saturating: a latched fault may stay over its threshold for days */
            k = m->counts[c] = k > 0 ? (k < INT32_MAX ? k + 1 : k) : 1;
        } else if (ch->is_signed && dev < -tau) {
            k = m->counts[c] = k < 0 ? (k > -INT32_MAX ? k - 1 : k) : -1;
        } else {
            m->counts[c] = 0;
            continue;
        }
        over_any = 1;
        if (!have_crossed) {
            have_crossed = 1;
            crossed = (detail){c, s, tau};
        }
        if (!have_confirmed && abs(k) >= cfg->confirm_samples) {
            have_confirmed = 1;
            confirmed = (detail){c, s, tau};
            side = k > 0 ? 1 : -1;
        }
    }
    /* the stall rule: no model, no envelope */
    int stalled = 0;
    if (feed && u >= idle && cfg->stall_rpm > 0.0) {
        if (isnan(m->driven_since)) m->driven_since = t;
        stalled = t - m->driven_since >= cfg->spool_up_s && u >= cfg->stall_throttle &&
                  x[0] < cfg->stall_rpm;
    } else {
        m->driven_since = NAN;
    }
    if (stalled) {
        m->stall_count++;
        over_any = 1;
        if (!have_crossed) {
            have_crossed = 1;
            crossed = (detail){CMP_SIG_STALL, x[0], cfg->stall_rpm};
        }
        if (!have_confirmed && m->stall_count >= cfg->confirm_samples) {
            have_confirmed = 1;
            confirmed = (detail){CMP_SIG_STALL, x[0], cfg->stall_rpm};
            side = -1;
        }
    } else {
        m->stall_count = 0;
    }
    if (have_confirmed && !m->faulted) {
        m->faulted = 1;
        m->fault_t = t;
        m->fault_signal = confirmed.idx;
        m->fault_side = side;
        memcpy(m->fault_devs, devs, sizeof(double) * (size_t)C);
        common_cause(e, t_in, ev, n_ev);
    }
    const int full = filled == C;
    int state;
    if (m->conflict)
        state = CMP_ST_SENSOR_INVALID;
    else if (lost)
        state = CMP_ST_COMMAND_LOST;
    else if (!valid)
        state = CMP_ST_SENSOR_INVALID;
    else if (!env)
        state = CMP_ST_OUT_OF_ENVELOPE;
    else if (over_any)
        state = CMP_ST_WARNING;
    else if (!(active && full))
        state = CMP_ST_STARTING;
    else
        state = CMP_ST_OK;
    if (state == CMP_ST_OUT_OF_ENVELOPE && !m->faulted)
        envelope_asymmetry(e, i, m, t, t_in, u, ev, n_ev);
    else
        m->asymmetry_reported = 0;
    const int spinning = lost ? x[0] >= cfg->rpm_floor : u >= idle;
    int reason = CMP_RS_NONE;
    const int deciding = state == CMP_ST_OK || state == CMP_ST_WARNING || state == CMP_ST_FAULT;
    if (spinning && !deciding) {
        if (isnan(m->undecided_since)) m->undecided_since = t;
        if (t - m->undecided_since >= cfg->not_monitoring_s) {
            if (state == CMP_ST_COMMAND_LOST)
                reason = CMP_RS_NO_SETPOINTS;
            else if (state == CMP_ST_SENSOR_INVALID)
                reason = CMP_RS_INVALID_READINGS;
            else if (state == CMP_ST_OUT_OF_ENVELOPE)
                reason = CMP_RS_OUT_OF_ENVELOPE;
            else if (gap)
                reason = CMP_RS_RATE_TOO_LOW;
            else if (abstained)
                reason = CMP_RS_TOO_FEW_MOTORS;
            else
                reason = CMP_RS_STARTING;
            state = CMP_ST_NOT_MONITORING;
        }
    } else {
        m->undecided_since = NAN;
    }
    if (m->conflict) reason = CMP_RS_CONFLICTING_SOURCES;
    if (m->faulted) {
        state = CMP_ST_FAULT;
        reason = CMP_RS_NONE;
    }
    const int alarm = state >= CMP_ST_WARNING;
    const int changed = state != m->state || (reason != m->reason && alarm);
    if (changed && alarm) {
        if (state == CMP_ST_FAULT && have_confirmed)
            emit(ev, n_ev, t_in, i, state, confirmed.idx, confirmed.s, confirmed.tau,
                 CMP_RS_NONE, 0);
        else if (state == CMP_ST_WARNING && have_crossed)
            emit(ev, n_ev, t_in, i, state, crossed.idx, crossed.s, crossed.tau, CMP_RS_NONE, 0);
        else
            emit(ev, n_ev, t_in, i, state, CMP_SIG_NONE, NAN, NAN, reason, 0);
    }
    m->state = state;
    m->reason = reason;
    a->t = t_in;
    a->motor = i;
    a->state = state;
    a->reason = reason;
    a->throttle = u;
    a->age = age;
    double eo[3];
    signed_errors_one(p1, x, u, idle, E1_RPM_FLOOR, E1_POWER_FLOOR, eo);
    for (int j = 0; j < 4; j++) {
        a->predicted[j] = p1[j];
        a->free_run[j] = pf[j];
    }
    for (int j = 0; j < 3; j++) a->errors[j] = fabs(eo[j]);
    a->flags = (valid ? CMP_AF_VALID : 0u) | (lost ? CMP_AF_LOST : 0u) |
               (env ? CMP_AF_ENVELOPE : 0u) | (active ? CMP_AF_ACTIVE : 0u) |
               (hold ? CMP_AF_HOLD : 0u) | (spinning ? CMP_AF_SPINNING : 0u) |
               (gap ? CMP_AF_GAP : 0u) | (abstained ? CMP_AF_ABSTAINED : 0u) |
               (stalled ? CMP_AF_STALLED : 0u);
    memcpy(stats_out, stats, sizeof(double) * (size_t)C);
    if (devs_out) memcpy(devs_out, devs, sizeof(double) * (size_t)C);
}

static void push_reading(cmp_engine *e, const cmp_input *r, cmp_assessment *a, double *stats,
                         double *devs, cmp_event *ev, size_t *n_ev) {
    const int i = r->motor;
    motor_mem *m = &e->motor[i];
    const double t_in = r->t;
    const double t = clock_of(e, t_in, ev, n_ev);
    double u, age;
    if (r->kind == CMP_IN_READING) {
        setpoint_at(m, t, &u, &age);
    } else {
        u = r->throttle;
        age = r->age;
    }
    const double x[4] = {r->rpm, r->voltage, r->current, r->temperature};
    timeouts(e, t, t_in, ev, n_ev);
    m->conflict = (r->flags & CMP_INF_CONFLICT) != 0;
    if (r->flags & CMP_INF_NODE_CHANGED)
        emit(ev, n_ev, t_in, i, CMP_EV_NODE_CHANGED, CMP_SIG_NONE, (double)r->node, NAN,
             CMP_RS_NONE, 0);
    const int gap = t - m->last_t > e->cfg.max_gap_s || m->resumed;
    if (t - m->last_t > 0 && !m->rate_checked && !m->conflict && !m->resumed) {
        m->intervals[m->n_intervals++] = t - m->last_t;
        if (m->n_intervals >= CMP_ENG_RATE_READINGS) check_rate(e, i, m, t_in, ev, n_ev);
    }
    m->last_t = t;
    m->resumed = 0;
    const int has_ec = (r->flags & CMP_INF_BAD_COUNT) ? -1 : (r->flags & CMP_INF_ERROR_COUNT) != 0;
    assess(e, i, m, t, t_in, u, age, x, has_ec, r->error_count, gap, a, stats, devs, ev, n_ev);
}

void cmp_engine_resume(cmp_engine *e, double t_in) {
    if (!e) return;
    const double t = t_in + e->offset;
    if (!isfinite(t)) return;
    for (int i = 0; i < e->cfg.n_motors; i++) {
        motor_mem *m = &e->motor[i];
        if (isnan(m->last_t)) continue;
        if (t > m->last_t) m->last_t = t;
        m->resumed = 1;
    }
}

cmp_status cmp_engine_step(cmp_engine *e, const cmp_input *in, size_t n, cmp_assessment *out,
                           double *stats, cmp_event *events, size_t event_capacity,
                           size_t *n_events, size_t *n_done) {
    return cmp_engine_step_ex(e, in, n, out, stats, NULL, events, event_capacity, n_events,
                              n_done);
}

cmp_status cmp_engine_step_ex(cmp_engine *e, const cmp_input *in, size_t n,
                              cmp_assessment *out, double *stats, double *deviations,
                              cmp_event *events, size_t event_capacity, size_t *n_events,
                              size_t *n_done) {
    if (!e || !n_events || !n_done) return CMP_E_NULL;
    *n_events = 0;
    *n_done = 0;
    if (n == 0) return CMP_OK;
    if (!in || !events) return CMP_E_NULL;
    const size_t need = (size_t)e->cfg.n_motors + 6;
    const size_t C = (size_t)e->cfg.n_chan;
    size_t n_read = 0;
    for (size_t k = 0; k < n; k++) {
        const cmp_input *r = &in[k];
        if (event_capacity - *n_events < need) break;
        if (r->kind < CMP_IN_READING || r->kind > CMP_IN_TICK) {
            *n_done = k;
            return CMP_E_OPTION;
        }
        if (r->kind != CMP_IN_TICK && (r->motor < 0 || r->motor >= e->cfg.n_motors)) {
            *n_done = k;
            return CMP_E_MOTOR;
        }
        const size_t before = *n_events;
        if (r->kind == CMP_IN_READING || r->kind == CMP_IN_SAMPLE) {
            if (!out || (C && !stats)) return CMP_E_NULL;
            cmp_assessment *a = &out[n_read];
            push_reading(e, r, a, stats + n_read * C, deviations ? deviations + n_read * C : NULL,
                         events, n_events);
            a->n_events = (int32_t)(*n_events - before);
            n_read++;
        } else if (r->kind == CMP_IN_TICK) {
            const double t = clock_of(e, r->t, events, n_events);
            timeouts(e, t, r->t, events, n_events);
        } else {
            const double t = clock_of(e, r->t, events, n_events);
            if (!take_setpoint(&e->motor[r->motor], t, r->throttle)) e->counters.late_setpoints++;
            if (r->kind == CMP_IN_SETPOINT) timeouts(e, t, r->t, events, n_events);
        }
        *n_done = k + 1;
    }
    return CMP_OK;
}

/* ------------------------------------------------------------------ queries */

int cmp_engine_fault_detail(const cmp_engine *e, int motor, int *signal, int *side,
                            double *deviations) {
    if (!e || motor < 0 || motor >= e->cfg.n_motors || !e->motor[motor].faulted) return 0;
    const motor_mem *m = &e->motor[motor];
    if (signal) *signal = m->fault_signal;
    if (side) *side = m->fault_side;
    if (deviations) memcpy(deviations, m->fault_devs, sizeof(double) * (size_t)e->cfg.n_chan);
    return 1;
}

double cmp_engine_reading_period(const cmp_engine *e, int motor) {
    if (!e || motor < 0 || motor >= e->cfg.n_motors) return NAN;
    const motor_mem *m = &e->motor[motor];
    if (!m->n_intervals) return NAN;
    double v[CMP_ENG_RATE_READINGS];
    memcpy(v, m->intervals, sizeof(double) * (size_t)m->n_intervals);
    return median_of(v, m->n_intervals);
}

int cmp_engine_state(const cmp_engine *e, int motor, int *reason) {
    if (!e || motor < 0 || motor >= e->cfg.n_motors) return -1;
    if (reason) *reason = e->motor[motor].reason;
    return e->motor[motor].state;
}

cmp_engine_counters cmp_engine_counters_of(const cmp_engine *e) {
    cmp_engine_counters z = {0, 0, 0, 0};
    return e ? e->counters : z;
}
