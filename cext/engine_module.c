/*
 * engine_module.c - the CPython face of the detector engine (cmp_engine.h): companion._rnn.Engine.
 *
 * Engine(kernel, params, channels): params is a dict of every name in ENGINE_PARAMS (the
 *   config's scalars, by the names of companion.detect.config.DetectorConfig where it has
 *   them), channels a sequence of (source, signal, n_filt, signed, common_mode, bias, tau).
 *   Engine.params() and Engine.channels() give them back as the engine holds them.
 * reading(paired, motor, t, throttle, age, rpm, voltage, current, temperature, error_count,
 *   flags, node) -> (state, reason, throttle, age, predicted, free_run, errors, stats, events)
 * setpoint(motor, t, throttle, timeouts) -> events;  tick(t) -> events
 *   events: a list of (t, motor, kind, signal, value, threshold, reason, motors).
 * run(inputs, assessments, stats, event_ends=None) -> (readings, events): inputs a buffer
 *   of cmp_input records (ENGINE_LAYOUT gives their size and offsets), assessments a writable
 *   buffer of cmp_assessment records and stats a writable float64 buffer of n_chan per
 *   reading input; every input is checked first (a bad kind or motor raises ValueError naming
 *   the input, and nothing is taken); event_ends, a writable int64 buffer of one per input,
 *   receives the number of events entered up to and including each input (which input
 *   entered which event); deviations, a writable float64 buffer like stats, the signed
 *   deviations the statistics are the magnitudes of (cmp_engine_step_ex); the GIL is released around the engine; events come back as bytes
 *   of cmp_event records. step and run are the same engine call: a flight fed one input at a time decides
 *   exactly as the whole flight at once.
 * companion/detect/engine.py is the Python side (the config, the records, the Pipeline).
 */
#include "module_shared.h" /* Python.h first */

#include <math.h>
#include <pthread.h>
#include <stddef.h>
#include <stdlib.h>
#include <string.h>

#include "cmp_engine.h"

#define EVENT_CHUNK 4096

typedef struct {
    const char *name;
    size_t offset;
    char type; /* 'd' double, 'i' int32 */
    int count; /* array length (1: a scalar) */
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

static const char *STATE_NAMES[CMP_ST_COUNT] = {
    [CMP_ST_STARTING] = "starting",
    [CMP_ST_OK] = "ok",
    [CMP_ST_WARNING] = "warning",
    [CMP_ST_FAULT] = "fault",
    [CMP_ST_TELEMETRY_LOST] = "telemetry_lost",
    [CMP_ST_SENSOR_INVALID] = "sensor_invalid",
    [CMP_ST_OUT_OF_ENVELOPE] = "out_of_envelope",
    [CMP_ST_COMMAND_LOST] = "command_lost",
    [CMP_ST_NOT_MONITORING] = "not_monitoring",
};
static const char *REASON_NAMES[CMP_RS_COUNT] = {
    [CMP_RS_NONE] = "",
    [CMP_RS_NO_SETPOINTS] = "no_setpoints",
    [CMP_RS_INVALID_READINGS] = "invalid_readings",
    [CMP_RS_OUT_OF_ENVELOPE] = "out_of_envelope",
    [CMP_RS_RATE_TOO_LOW] = "rate_too_low",
    [CMP_RS_TOO_FEW_MOTORS] = "too_few_motors",
    [CMP_RS_STARTING] = "starting",
    [CMP_RS_CONFLICTING_SOURCES] = "conflicting_sources",
};
static const struct {
    int code;
    const char *name;
} EVENT_NAMES[] = {
    {CMP_EV_TIME_STEP, "time_step"},
    {CMP_EV_RATE_TOO_LOW, "rate_too_low"},
    {CMP_EV_RATE_MISMATCH, "rate_mismatch"},
    {CMP_EV_NODE_CHANGED, "node_changed"},
    {CMP_EV_ENVELOPE_ASYMMETRY, "envelope_asymmetry"},
    {CMP_EV_COMMON_CAUSE, "common_cause"},
};

typedef struct {
    PyObject_HEAD
    KernelObject *kernel;
    cmp_engine *engine;
    void *mem;
    cmp_event *events; /* EVENT_CHUNK, for the one-input calls */
    int busy;          /* run() is running without the GIL */
    /* Held around every use of the engine: the live intake (intake_module.c) steps it from its
     * own thread, without the GIL, while the service's Python side ticks and queries it. */
    pthread_mutex_t lock;
    int lock_ready;
} EngineObject;

static PyTypeObject EngineType;

int cmp_engine_borrow(PyObject *obj, cmp_engine **engine, pthread_mutex_t **lock) {
    if (!PyObject_TypeCheck(obj, &EngineType)) {
        PyErr_SetString(PyExc_TypeError, "expected a companion._rnn.Engine");
        return -1;
    }
    EngineObject *self = (EngineObject *)obj;
    *engine = self->engine;
    *lock = &self->lock;
    return 0;
}

static int engine_free(EngineObject *self) {
    if (!self->busy) return 0;
    PyErr_SetString(PyExc_RuntimeError, "engine in use by another thread");
    return -1;
}

/* ------------------------------------------------------------------ construction */

static int read_params(PyObject *dict, cmp_engine_config *cfg) {
    if (!PyDict_Check(dict)) {
        PyErr_SetString(PyExc_TypeError, "Engine: params must be a dict");
        return -1;
    }
    for (size_t k = 0; k < N_PARAMS; k++) {
        const param_field *f = &PARAMS[k];
        PyObject *v = PyDict_GetItemString(dict, f->name); /* borrowed */
        if (!v) {
            PyErr_Format(PyExc_KeyError, "Engine: params has no %s", f->name);
            return -1;
        }
        char *dst = (char *)cfg + f->offset;
        for (int j = 0; j < f->count; j++) {
            PyObject *item = v;
            if (f->count > 1) {
                if (!PySequence_Check(v) || PySequence_Size(v) != f->count) {
                    PyErr_Format(PyExc_ValueError, "Engine: params[%s] must hold %d values",
                                 f->name, f->count);
                    return -1;
                }
                item = PySequence_GetItem(v, j);
                if (!item) return -1;
            }
            int bad;
            if (f->type == 'd') {
                const double x = PyFloat_AsDouble(item);
                bad = x == -1.0 && PyErr_Occurred();
                if (!bad) ((double *)(void *)dst)[j] = x;
            } else {
                const long x = PyLong_AsLong(item);
                bad = x == -1 && PyErr_Occurred();
                if (!bad && (x < INT32_MIN || x > INT32_MAX)) {
                    PyErr_Format(PyExc_ValueError, "Engine: params[%s] out of range", f->name);
                    bad = 1;
                }
                if (!bad) ((int32_t *)(void *)dst)[j] = (int32_t)x;
            }
            if (f->count > 1) Py_DECREF(item);
            if (bad) return -1;
        }
    }
    if (PyDict_Size(dict) != (Py_ssize_t)N_PARAMS) {
        PyErr_Format(PyExc_KeyError, "Engine: params holds names the engine does not know "
                     "(it takes exactly ENGINE_PARAMS)");
        return -1;
    }
    return 0;
}

static int read_channels(PyObject *seq, cmp_engine_config *cfg) {
    PyObject *fast = PySequence_Fast(seq, "Engine: channels must be a sequence");
    if (!fast) return -1;
    const Py_ssize_t n = PySequence_Fast_GET_SIZE(fast);
    if (n > CMP_ENG_MAX_CHAN) {
        Py_DECREF(fast);
        PyErr_Format(PyExc_ValueError, "Engine: at most %d channels, got %zd", CMP_ENG_MAX_CHAN,
                     n);
        return -1;
    }
    cfg->n_chan = (int32_t)n;
    for (Py_ssize_t k = 0; k < n; k++) {
        cmp_channel *ch = &cfg->chan[k];
        int is_signed = 0, common = 0;
        PyObject *item = PySequence_Fast_GET_ITEM(fast, k);
        PyObject *tuple = PySequence_Check(item) ? PySequence_Tuple(item) : NULL;
        if (!tuple) {
            PyErr_Clear();
            PyErr_Format(PyExc_TypeError, "Engine: channel %zd is not a sequence of (source, "
                         "signal, n_filt, signed, common_mode, bias, tau)", k);
            Py_DECREF(fast);
            return -1;
        }
        const int ok = PyArg_ParseTuple(tuple, "iiippdd;Engine: a channel is "
                                        "(source, signal, n_filt, signed, common_mode, bias, tau)",
                                        &ch->source, &ch->signal, &ch->n_filt, &is_signed,
                                        &common, &ch->bias, &ch->tau);
        Py_DECREF(tuple);
        if (!ok) {
            Py_DECREF(fast);
            return -1;
        }
        ch->is_signed = is_signed;
        ch->common_mode = common;
    }
    Py_DECREF(fast);
    return 0;
}

static void Engine_dealloc(EngineObject *self) {
    if (self->lock_ready) pthread_mutex_destroy(&self->lock);
    free(self->mem);
    free(self->events);
    Py_XDECREF(self->kernel);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *Engine_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    static char *kwlist[] = {"kernel", "params", "channels", NULL};
    PyObject *kernel, *params, *channels;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "O!OO", kwlist, &KernelType, &kernel, &params,
                                     &channels))
        return NULL;
    cmp_engine_config cfg;
    memset(&cfg, 0, sizeof cfg);
    if (read_params(params, &cfg) < 0 || read_channels(channels, &cfg) < 0) return NULL;
    KernelObject *k = (KernelObject *)kernel;
    const size_t bytes = cmp_engine_bytes(&k->model, &cfg);
    if (bytes == 0) {
        PyErr_SetString(PyExc_ValueError,
                        "Engine: a count out of range (motors 1..64, channels 0..32, n_filt "
                        "1..1000, torque_smoothing 1..10, source 0..3, signal 0..2, "
                        "confirm_samples >= 1, error_history 1..2^20, periods > 0)");
        return NULL;
    }
    EngineObject *self = (EngineObject *)type->tp_alloc(type, 0);
    if (!self) return NULL;
    self->mem = cmp_aligned_new(bytes);
    self->events = malloc(EVENT_CHUNK * sizeof(cmp_event));
    if (!self->mem || !self->events) {
        Py_DECREF(self);
        return PyErr_NoMemory();
    }
    Py_INCREF(kernel);
    self->kernel = k;
    if (pthread_mutex_init(&self->lock, NULL) != 0) {
        Py_DECREF(self);
        return PyErr_NoMemory();
    }
    self->lock_ready = 1;
    const cmp_status st = cmp_engine_init(&self->engine, &k->model, &cfg, self->mem, bytes);
    if (st != CMP_OK) {
        Py_DECREF(self);
        return cmp_status_error(st, "Engine");
    }
    return (PyObject *)self;
}

/* ------------------------------------------------------------------ results */

static PyObject *event_tuple(const cmp_event *x) {
    return Py_BuildValue("(diiiddiK)", x->t, (int)x->motor, (int)x->kind, (int)x->signal,
                         x->value, x->threshold, (int)x->reason,
                         (unsigned long long)x->motors);
}

static PyObject *event_list(const cmp_event *ev, size_t n) {
    PyObject *list = PyList_New((Py_ssize_t)n);
    if (!list) return NULL;
    for (size_t k = 0; k < n; k++) {
        PyObject *t = event_tuple(&ev[k]);
        if (!t) {
            Py_DECREF(list);
            return NULL;
        }
        PyList_SET_ITEM(list, (Py_ssize_t)k, t);
    }
    return list;
}

static PyObject *doubles(const double *v, int n) {
    PyObject *t = PyTuple_New(n);
    if (!t) return NULL;
    for (int k = 0; k < n; k++) {
        PyObject *f = PyFloat_FromDouble(v[k]);
        if (!f) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, k, f);
    }
    return t;
}

/* one input through the engine; events into self->events */
static int step_one(EngineObject *self, const cmp_input *in, cmp_assessment *a, double *stats,
                    size_t *n_ev) {
    size_t done = 0;
    pthread_mutex_lock(&self->lock);
    const cmp_status st =
        cmp_engine_step(self->engine, in, 1, a, stats, self->events, EVENT_CHUNK, n_ev, &done);
    pthread_mutex_unlock(&self->lock);
    if (st == CMP_E_MOTOR) {
        PyErr_Format(PyExc_IndexError, "motor %d out of range 0..%d", (int)in->motor,
                     (int)cmp_engine_config_of(self->engine)->n_motors - 1);
        return -1;
    }
    if (st != CMP_OK || done != 1) {
        cmp_status_error(st, "engine");
        return -1;
    }
    return 0;
}

static int parse_doubles(PyObject *const *args, int n, double *out) {
    for (int k = 0; k < n; k++) {
        out[k] = PyFloat_AsDouble(args[k]);
        if (out[k] == -1.0 && PyErr_Occurred()) return -1;
    }
    return 0;
}

static PyObject *Engine_reading(EngineObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (engine_free(self) != 0) return NULL;
    if (nargs != 12) {
        PyErr_SetString(PyExc_TypeError,
                        "reading(paired, motor, t, throttle, age, rpm, voltage, current, "
                        "temperature, error_count, flags, node)");
        return NULL;
    }
    cmp_input in;
    memset(&in, 0, sizeof in);
    const int paired = PyObject_IsTrue(args[0]);
    if (paired < 0) return NULL;
    in.kind = paired ? CMP_IN_SAMPLE : CMP_IN_READING;
    const long motor = PyLong_AsLong(args[1]);
    if (motor == -1 && PyErr_Occurred()) return NULL;
    in.motor = motor < INT32_MIN || motor > INT32_MAX ? -1 : (int32_t)motor;
    double v[7];
    if (parse_doubles(args + 2, 7, v) < 0) return NULL;
    in.t = v[0];
    in.throttle = v[1];
    in.age = v[2];
    in.rpm = v[3];
    in.voltage = v[4];
    in.current = v[5];
    in.temperature = v[6];
    const long flags = PyLong_AsLong(args[10]);
    if (flags == -1 && PyErr_Occurred()) return NULL;
    in.flags = (uint32_t)flags & (CMP_INF_CONFLICT | CMP_INF_NODE_CHANGED);
    if (args[9] != Py_None) {
        int overflow = 0;
        const long long ec = PyLong_AsLongLongAndOverflow(args[9], &overflow);
        if (ec == -1 && PyErr_Occurred()) return NULL;
        /* a counter beyond int64 is no counter: the reading is invalid (the oracle's rule) */
        if (!overflow) {
            in.error_count = ec;
            in.flags |= CMP_INF_ERROR_COUNT;
        } else {
            in.flags |= CMP_INF_BAD_COUNT;
        }
    }
    const long node = PyLong_AsLong(args[11]);
    if (node == -1 && PyErr_Occurred()) return NULL;
    in.node = node < INT32_MIN || node > INT32_MAX ? -1 : (int32_t)node;
    if (engine_free(self) != 0) return NULL;
    const int C = cmp_engine_config_of(self->engine)->n_chan;
    cmp_assessment a;
    double stats[CMP_ENG_MAX_CHAN];
    size_t n_ev = 0;
    if (step_one(self, &in, &a, stats, &n_ev) < 0) return NULL;
    PyObject *ev = event_list(self->events, n_ev);
    if (!ev) return NULL;
    return Py_BuildValue("(iiddNNNNN)", (int)a.state, (int)a.reason, a.throttle, a.age,
                         doubles(a.predicted, CMP_N_OUT), doubles(a.free_run, CMP_N_OUT),
                         doubles(a.errors, 3), doubles(stats, C), ev);
}

static PyObject *Engine_setpoint(EngineObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (engine_free(self) != 0) return NULL;
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "setpoint(motor, t, throttle, timeouts)");
        return NULL;
    }
    cmp_input in;
    memset(&in, 0, sizeof in);
    const long motor = PyLong_AsLong(args[0]);
    if (motor == -1 && PyErr_Occurred()) return NULL;
    in.motor = motor < INT32_MIN || motor > INT32_MAX ? -1 : (int32_t)motor;
    double v[2];
    if (parse_doubles(args + 1, 2, v) < 0) return NULL;
    in.t = v[0];
    in.throttle = v[1];
    const int timeouts = PyObject_IsTrue(args[3]);
    if (timeouts < 0) return NULL;
    in.kind = timeouts ? CMP_IN_SETPOINT : CMP_IN_SETPOINT_ELSEWHERE;
    if (engine_free(self) != 0) return NULL;
    size_t n_ev = 0;
    if (step_one(self, &in, NULL, NULL, &n_ev) < 0) return NULL;
    return event_list(self->events, n_ev);
}

static PyObject *Engine_resume(EngineObject *self, PyObject *arg) {
    if (engine_free(self) != 0) return NULL;
    const double t = PyFloat_AsDouble(arg);
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    pthread_mutex_lock(&self->lock);
    cmp_engine_resume(self->engine, t);
    pthread_mutex_unlock(&self->lock);
    Py_RETURN_NONE;
}

static PyObject *Engine_tick(EngineObject *self, PyObject *arg) {
    if (engine_free(self) != 0) return NULL;
    cmp_input in;
    memset(&in, 0, sizeof in);
    in.kind = CMP_IN_TICK;
    in.t = PyFloat_AsDouble(arg);
    if (in.t == -1.0 && PyErr_Occurred()) return NULL;
    if (engine_free(self) != 0) return NULL;
    size_t n_ev = 0;
    if (step_one(self, &in, NULL, NULL, &n_ev) < 0) return NULL;
    return event_list(self->events, n_ev);
}

/* 1 if a buffer's struct format is the one item code (a byte-order prefix allowed) */
static int format_is(const Py_buffer *view, const char *codes) {
    const char *f = view->format ? view->format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    return f[0] && !f[1] && strchr(codes, f[0]) != NULL;
}

/* records (codes NULL: any layout of that size) or items of one of codes */
static int get_records(PyObject *obj, const char *name, size_t size, int writable,
                       Py_buffer *view, const char *codes) {
    const int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "run: %s must be a C-contiguous%s buffer", name,
                     writable ? " writable" : "");
        return -1;
    }
    if (codes && (view->itemsize != (Py_ssize_t)size || !format_is(view, codes))) {
        PyErr_Format(PyExc_TypeError, "run: %s must hold %s, not items of format '%s'", name,
                     codes[0] == 'd' ? "float64" : "int64", view->format ? view->format : "B");
        PyBuffer_Release(view);
        return -1;
    }
    if (view->len % (Py_ssize_t)size != 0) {
        PyErr_Format(PyExc_ValueError, "run: %s holds %zd bytes, not whole records of %zu", name,
                     view->len, size);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static PyObject *Engine_run(EngineObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (engine_free(self) != 0) return NULL;
    if (nargs < 3 || nargs > 5) {
        PyErr_SetString(PyExc_TypeError,
                        "run(inputs, assessments, stats, event_ends=None, deviations=None)");
        return NULL;
    }
    const cmp_engine_config *cfg = cmp_engine_config_of(self->engine);
    const size_t C = (size_t)cfg->n_chan;
    Py_buffer bi, ba, bs, be, bd;
    const int ends = nargs >= 4 && args[3] != Py_None;
    const int with_devs = nargs == 5 && args[4] != Py_None;
    if (get_records(args[0], "inputs", sizeof(cmp_input), 0, &bi, NULL) < 0) return NULL;
    if (get_records(args[1], "assessments", sizeof(cmp_assessment), 1, &ba, NULL) < 0) {
        PyBuffer_Release(&bi);
        return NULL;
    }
    if (get_records(args[2], "stats", sizeof(double), 1, &bs, "d") < 0) {
        PyBuffer_Release(&bi);
        PyBuffer_Release(&ba);
        return NULL;
    }
    if (ends && get_records(args[3], "event_ends", sizeof(int64_t), 1, &be, "ql") < 0) {
        PyBuffer_Release(&bi);
        PyBuffer_Release(&ba);
        PyBuffer_Release(&bs);
        return NULL;
    }
    if (with_devs && get_records(args[4], "deviations", sizeof(double), 1, &bd, "d") < 0) {
        PyBuffer_Release(&bi);
        PyBuffer_Release(&ba);
        PyBuffer_Release(&bs);
        if (ends) PyBuffer_Release(&be);
        return NULL;
    }
    PyObject *result = NULL;
    cmp_event *ev = NULL;
    const cmp_input *in = bi.buf;
    const size_t n = (size_t)bi.len / sizeof(cmp_input);
    size_t readings = 0;
    for (size_t k = 0; k < n; k++) {
        const cmp_input *r = &in[k];
        if (r->kind < CMP_IN_READING || r->kind > CMP_IN_TICK) {
            PyErr_Format(PyExc_ValueError, "run: inputs[%zu].kind is %d, not an input kind", k,
                         (int)r->kind);
            goto done;
        }
        if (r->kind != CMP_IN_TICK && (r->motor < 0 || r->motor >= cfg->n_motors)) {
            PyErr_Format(PyExc_ValueError, "run: inputs[%zu].motor is %d, outside 0..%d", k,
                         (int)r->motor, (int)cfg->n_motors - 1);
            goto done;
        }
        readings += r->kind == CMP_IN_READING || r->kind == CMP_IN_SAMPLE;
    }
    if (with_devs && (size_t)bd.len / sizeof(double) < readings * C) {
        PyErr_Format(PyExc_ValueError, "run: %zu reading inputs need %zu deviations, got %zd",
                     readings, readings * C, bd.len / (Py_ssize_t)sizeof(double));
        goto done;
    }
    if (ends && (size_t)be.len / sizeof(int64_t) < n) {
        PyErr_Format(PyExc_ValueError, "run: %zu inputs need %zu event_ends, got %zd", n, n,
                     be.len / (Py_ssize_t)sizeof(int64_t));
        goto done;
    }
    if ((size_t)ba.len / sizeof(cmp_assessment) < readings ||
        (size_t)bs.len / sizeof(double) < readings * C) {
        PyErr_Format(PyExc_ValueError,
                     "run: %zu reading inputs need %zu assessments and %zu stats, got %zd "
                     "and %zd", readings, readings, readings * C,
                     ba.len / (Py_ssize_t)sizeof(cmp_assessment),
                     bs.len / (Py_ssize_t)sizeof(double));
        goto done;
    }
    size_t cap = EVENT_CHUNK + (size_t)cfg->n_motors + 6, n_ev = 0;
    ev = malloc(cap * sizeof *ev);
    if (!ev) {
        PyErr_NoMemory();
        goto done;
    }
    size_t pos = 0, read = 0;
    cmp_status st = CMP_OK;
    self->busy = 1;
    Py_BEGIN_ALLOW_THREADS;
    pthread_mutex_lock(&self->lock);
    while (pos < n && st == CMP_OK) {
        if (cap - n_ev < (size_t)cfg->n_motors + 6) {
            cmp_event *grown = realloc(ev, 2 * cap * sizeof *ev);
            if (!grown) {
                st = CMP_E_BUFFER;
                break;
            }
            ev = grown;
            cap *= 2;
        }
        size_t got = 0, done = 0;
        cmp_assessment *a = (cmp_assessment *)ba.buf + read;
        double *s = (double *)bs.buf + read * C;
        /* with event_ends, one input a call: each one's events are counted apart */
        double *d = with_devs ? (double *)bd.buf + read * C : NULL;
        st = cmp_engine_step_ex(self->engine, in + pos, ends ? 1 : n - pos, a, s, d, ev + n_ev,
                                cap - n_ev, &got, &done);
        if (ends && done) ((int64_t *)be.buf)[pos] = (int64_t)(n_ev + got);
        for (size_t k = pos; k < pos + done; k++)
            read += in[k].kind == CMP_IN_READING || in[k].kind == CMP_IN_SAMPLE;
        pos += done;
        n_ev += got;
    }
    pthread_mutex_unlock(&self->lock);
    Py_END_ALLOW_THREADS;
    self->busy = 0;
    if (st == CMP_E_BUFFER) {
        PyErr_NoMemory();
        goto done;
    }
    if (st != CMP_OK) {
        cmp_status_error(st, "run");
        goto done;
    }
    PyObject *evb = PyBytes_FromStringAndSize((const char *)ev, (Py_ssize_t)(n_ev * sizeof *ev));
    if (evb) result = Py_BuildValue("(nN)", (Py_ssize_t)read, evb);
done:
    free(ev);
    PyBuffer_Release(&bi);
    PyBuffer_Release(&ba);
    PyBuffer_Release(&bs);
    if (ends) PyBuffer_Release(&be);
    if (with_devs) PyBuffer_Release(&bd);
    return result;
}

/* ------------------------------------------------------------------ queries */

static PyObject *Engine_params(EngineObject *self, PyObject *noargs) {
    (void)noargs;
    const cmp_engine_config *cfg = cmp_engine_config_of(self->engine);
    PyObject *d = PyDict_New();
    if (!d) return NULL;
    for (size_t k = 0; k < N_PARAMS; k++) {
        const param_field *f = &PARAMS[k];
        const char *src = (const char *)cfg + f->offset;
        PyObject *v = f->count > 1 ? PyTuple_New(f->count) : NULL;
        if (f->count > 1 && !v) goto fail;
        for (int j = 0; j < f->count; j++) {
            PyObject *x = f->type == 'd' ? PyFloat_FromDouble(((const double *)(const void *)src)[j])
                                         : PyLong_FromLong(((const int32_t *)(const void *)src)[j]);
            if (!x) {
                Py_XDECREF(v);
                goto fail;
            }
            if (f->count > 1)
                PyTuple_SET_ITEM(v, j, x);
            else
                v = x;
        }
        const int bad = PyDict_SetItemString(d, f->name, v);
        Py_DECREF(v);
        if (bad < 0) goto fail;
    }
    return d;
fail:
    Py_DECREF(d);
    return NULL;
}

static PyObject *Engine_channels(EngineObject *self, PyObject *noargs) {
    (void)noargs;
    const cmp_engine_config *cfg = cmp_engine_config_of(self->engine);
    PyObject *list = PyList_New(cfg->n_chan);
    if (!list) return NULL;
    for (int k = 0; k < cfg->n_chan; k++) {
        const cmp_channel *c = &cfg->chan[k];
        PyObject *t = Py_BuildValue("(iiiNNdd)", (int)c->source, (int)c->signal, (int)c->n_filt,
                                    PyBool_FromLong(c->is_signed), PyBool_FromLong(c->common_mode),
                                    c->bias, c->tau);
        if (!t) {
            Py_DECREF(list);
            return NULL;
        }
        PyList_SET_ITEM(list, k, t);
    }
    return list;
}

static PyObject *Engine_fault_detail(EngineObject *self, PyObject *arg) {
    const long motor = PyLong_AsLong(arg);
    if (motor == -1 && PyErr_Occurred()) return NULL;
    int signal = 0, side = 0;
    double devs[CMP_ENG_MAX_CHAN];
    int has = 0;
    if (motor >= 0 && motor <= INT32_MAX) {
        pthread_mutex_lock(&self->lock);
        has = cmp_engine_fault_detail(self->engine, (int)motor, &signal, &side, devs);
        pthread_mutex_unlock(&self->lock);
    }
    if (!has) Py_RETURN_NONE;
    return Py_BuildValue("(iiN)", signal, side,
                         doubles(devs, cmp_engine_config_of(self->engine)->n_chan));
}

static PyObject *Engine_reading_period(EngineObject *self, PyObject *arg) {
    const long motor = PyLong_AsLong(arg);
    if (motor == -1 && PyErr_Occurred()) return NULL;
    double period = NAN;
    if (motor >= 0 && motor <= INT32_MAX) {
        pthread_mutex_lock(&self->lock);
        period = cmp_engine_reading_period(self->engine, (int)motor);
        pthread_mutex_unlock(&self->lock);
    }
    return PyFloat_FromDouble(period);
}

static PyObject *Engine_states(EngineObject *self, PyObject *noargs) {
    (void)noargs;
    const int M = cmp_engine_config_of(self->engine)->n_motors;
    PyObject *list = PyList_New(M);
    if (!list) return NULL;
    for (int i = 0; i < M; i++) {
        int reason = 0;
        pthread_mutex_lock(&self->lock);
        const int state = cmp_engine_state(self->engine, i, &reason);
        pthread_mutex_unlock(&self->lock);
        PyObject *t = Py_BuildValue("(ii)", state, reason);
        if (!t) {
            Py_DECREF(list);
            return NULL;
        }
        PyList_SET_ITEM(list, i, t);
    }
    return list;
}

static PyObject *Engine_counters(EngineObject *self, PyObject *noargs) {
    (void)noargs;
    pthread_mutex_lock(&self->lock);
    const cmp_engine_counters c = cmp_engine_counters_of(self->engine);
    pthread_mutex_unlock(&self->lock);
    return Py_BuildValue("{s:K,s:K,s:K,s:K}", "common_mode_abstained",
                         (unsigned long long)c.common_mode_abstained, "time_steps",
                         (unsigned long long)c.time_steps, "late_setpoints",
                         (unsigned long long)c.late_setpoints, "error_history_full",
                         (unsigned long long)c.error_history_full);
}

static PyMethodDef Engine_methods[] = {
    {"reading", (PyCFunction)(void (*)(void))Engine_reading, METH_FASTCALL,
     "reading(paired, motor, t, throttle, age, rpm, voltage, current, temperature, "
     "error_count, flags, node) -> (state, reason, throttle, age, predicted, free_run, errors, "
     "stats, events)"},
    {"setpoint", (PyCFunction)(void (*)(void))Engine_setpoint, METH_FASTCALL,
     "setpoint(motor, t, throttle, timeouts) -> events"},
    {"tick", (PyCFunction)Engine_tick, METH_O, "tick(t) -> events"},
    {"resume", (PyCFunction)Engine_resume, METH_O,
     "resume(t): the stream starts again at t after a dropped spell (cmp_engine_resume)"},
    {"run", (PyCFunction)(void (*)(void))Engine_run, METH_FASTCALL,
     "run(inputs, assessments, stats, event_ends=None, deviations=None) -> (readings, events)"},
    {"params", (PyCFunction)Engine_params, METH_NOARGS, "the config's scalars, as held"},
    {"channels", (PyCFunction)Engine_channels, METH_NOARGS, "the channels, as held"},
    {"fault_detail", (PyCFunction)Engine_fault_detail, METH_O,
     "fault_detail(motor) -> (signal, side, deviations) or None"},
    {"reading_period", (PyCFunction)Engine_reading_period, METH_O,
     "reading_period(motor) -> median reading period so far (NaN before two readings)"},
    {"states", (PyCFunction)Engine_states, METH_NOARGS, "[(state, reason)] per motor"},
    {"counters", (PyCFunction)Engine_counters, METH_NOARGS, "the engine's counters"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject EngineType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "companion._rnn.Engine",
    .tp_basicsize = sizeof(EngineObject),
    .tp_dealloc = (destructor)Engine_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The detector engine (cext/cmp_engine.h; companion.detect.engine).",
    .tp_methods = Engine_methods,
    .tp_new = Engine_new,
};

/* ------------------------------------------------------------------ module */


static PyObject *layout_of(const char *const *names, const size_t *offsets, size_t n,
                           size_t size) {
    PyObject *fields = PyDict_New();
    if (!fields) return NULL;
    for (size_t k = 0; k < n; k++) {
        PyObject *o = PyLong_FromSize_t(offsets[k]);
        if (!o || PyDict_SetItemString(fields, names[k], o) < 0) {
            Py_XDECREF(o);
            Py_DECREF(fields);
            return NULL;
        }
        Py_DECREF(o);
    }
    return Py_BuildValue("(nN)", (Py_ssize_t)size, fields);
}

int cmp_engine_module_add(PyObject *m) {
    if (PyType_Ready(&EngineType) < 0) return -1;
    Py_INCREF(&EngineType);
    if (PyModule_AddObject(m, "Engine", (PyObject *)&EngineType) < 0) {
        Py_DECREF(&EngineType);
        return -1;
    }
    PyObject *states = PyTuple_New(CMP_ST_COUNT), *reasons = PyTuple_New(CMP_RS_COUNT);
    PyObject *events = PyDict_New(), *params = PyTuple_New((Py_ssize_t)N_PARAMS);
    if (!states || !reasons || !events || !params) goto fail;
    for (int k = 0; k < CMP_ST_COUNT; k++)
        PyTuple_SET_ITEM(states, k, PyUnicode_FromString(STATE_NAMES[k]));
    for (int k = 0; k < CMP_RS_COUNT; k++)
        PyTuple_SET_ITEM(reasons, k, PyUnicode_FromString(REASON_NAMES[k]));
    for (size_t k = 0; k < N_PARAMS; k++)
        PyTuple_SET_ITEM(params, (Py_ssize_t)k, PyUnicode_FromString(PARAMS[k].name));
    for (size_t k = 0; k < sizeof EVENT_NAMES / sizeof EVENT_NAMES[0]; k++) {
        PyObject *code = PyLong_FromLong(EVENT_NAMES[k].code);
        PyObject *name = PyUnicode_FromString(EVENT_NAMES[k].name);
        const int bad = !code || !name || PyDict_SetItem(events, code, name) < 0;
        Py_XDECREF(code);
        Py_XDECREF(name);
        if (bad) goto fail;
    }
    static const char *const in_names[] = {"t", "throttle", "age", "rpm", "voltage", "current",
                                           "temperature", "error_count", "kind", "motor",
                                           "flags", "node"};
    const size_t in_off[] = {
        offsetof(cmp_input, t), offsetof(cmp_input, throttle), offsetof(cmp_input, age),
        offsetof(cmp_input, rpm), offsetof(cmp_input, voltage), offsetof(cmp_input, current),
        offsetof(cmp_input, temperature), offsetof(cmp_input, error_count),
        offsetof(cmp_input, kind), offsetof(cmp_input, motor), offsetof(cmp_input, flags),
        offsetof(cmp_input, node)};
    static const char *const as_names[] = {"t",      "throttle", "age",    "predicted",
                                           "free_run", "errors", "motor",  "state",
                                           "reason", "n_events", "flags"};
    const size_t as_off[] = {
        offsetof(cmp_assessment, t), offsetof(cmp_assessment, throttle),
        offsetof(cmp_assessment, age), offsetof(cmp_assessment, predicted),
        offsetof(cmp_assessment, free_run), offsetof(cmp_assessment, errors),
        offsetof(cmp_assessment, motor), offsetof(cmp_assessment, state),
        offsetof(cmp_assessment, reason), offsetof(cmp_assessment, n_events),
        offsetof(cmp_assessment, flags)};
    static const char *const ev_names[] = {"t", "value", "threshold", "motors", "motor",
                                           "kind", "signal", "reason"};
    const size_t ev_off[] = {offsetof(cmp_event, t), offsetof(cmp_event, value),
                             offsetof(cmp_event, threshold), offsetof(cmp_event, motors),
                             offsetof(cmp_event, motor), offsetof(cmp_event, kind),
                             offsetof(cmp_event, signal), offsetof(cmp_event, reason)};
    PyObject *layout = Py_BuildValue(
        "{s:N,s:N,s:N}", "input", layout_of(in_names, in_off, 12, sizeof(cmp_input)),
        "assessment", layout_of(as_names, as_off, 11, sizeof(cmp_assessment)), "event",
        layout_of(ev_names, ev_off, 8, sizeof(cmp_event)));
    if (!layout) goto fail;
    if (PyModule_AddObject(m, "ENGINE_STATES", states) < 0) goto fail_layout;
    states = NULL;
    if (PyModule_AddObject(m, "ENGINE_REASONS", reasons) < 0) goto fail_layout;
    reasons = NULL;
    if (PyModule_AddObject(m, "ENGINE_EVENTS", events) < 0) goto fail_layout;
    events = NULL;
    if (PyModule_AddObject(m, "ENGINE_PARAMS", params) < 0) goto fail_layout;
    params = NULL;
    if (PyModule_AddObject(m, "ENGINE_LAYOUT", layout) < 0) goto fail_layout;
    if (PyModule_AddIntConstant(m, "SIG_NONE", CMP_SIG_NONE) < 0 ||
        PyModule_AddIntConstant(m, "SIG_STALL", CMP_SIG_STALL) < 0 ||
        PyModule_AddIntConstant(m, "IN_READING", CMP_IN_READING) < 0 ||
        PyModule_AddIntConstant(m, "IN_SAMPLE", CMP_IN_SAMPLE) < 0 ||
        PyModule_AddIntConstant(m, "IN_SETPOINT", CMP_IN_SETPOINT) < 0 ||
        PyModule_AddIntConstant(m, "IN_SETPOINT_ELSEWHERE", CMP_IN_SETPOINT_ELSEWHERE) < 0 ||
        PyModule_AddIntConstant(m, "IN_TICK", CMP_IN_TICK) < 0 ||
        PyModule_AddIntConstant(m, "INF_ERROR_COUNT", CMP_INF_ERROR_COUNT) < 0 ||
        PyModule_AddIntConstant(m, "INF_CONFLICT", CMP_INF_CONFLICT) < 0 ||
        PyModule_AddIntConstant(m, "INF_NODE_CHANGED", CMP_INF_NODE_CHANGED) < 0 ||
        PyModule_AddIntConstant(m, "INF_BAD_COUNT", CMP_INF_BAD_COUNT) < 0 ||
        PyModule_AddIntConstant(m, "ENGINE_MAX_MOTORS", CMP_ENG_MAX_MOTORS) < 0 ||
        PyModule_AddIntConstant(m, "AF_VALID", CMP_AF_VALID) < 0 ||
        PyModule_AddIntConstant(m, "AF_LOST", CMP_AF_LOST) < 0 ||
        PyModule_AddIntConstant(m, "AF_ENVELOPE", CMP_AF_ENVELOPE) < 0 ||
        PyModule_AddIntConstant(m, "AF_ACTIVE", CMP_AF_ACTIVE) < 0 ||
        PyModule_AddIntConstant(m, "AF_HOLD", CMP_AF_HOLD) < 0 ||
        PyModule_AddIntConstant(m, "AF_SPINNING", CMP_AF_SPINNING) < 0 ||
        PyModule_AddIntConstant(m, "AF_GAP", CMP_AF_GAP) < 0 ||
        PyModule_AddIntConstant(m, "AF_ABSTAINED", CMP_AF_ABSTAINED) < 0 ||
        PyModule_AddIntConstant(m, "AF_STALLED", CMP_AF_STALLED) < 0 ||
        PyModule_AddIntConstant(m, "ENGINE_RATE_READINGS", CMP_ENG_RATE_READINGS) < 0)
        return -1;
    return 0;
fail_layout:
    Py_DECREF(layout);
fail:
    Py_XDECREF(states);
    Py_XDECREF(reasons);
    Py_XDECREF(events);
    Py_XDECREF(params);
    return -1;
}
