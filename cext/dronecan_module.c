/* The CPython binding of cmp_can.h's DroneCAN part: companion._rnn.Telemetry.
 *
 * Telemetry(esc_to_motor=None, n_motors=None, command_node=None, esc_nodes=None,
 *           node_change_s=3.0, transfer_timeout_s=0.1, max_transfer_bytes=64)
 *   the arguments of companion.io.dronecan.can_bus.TelemetryDecoder and of its Decoder; what
 *   the Python would refuse (or fail on later: a negative n_motors) raises ValueError here.
 * feed(frames, times, inputs_out, source_t_out, power_out) -> (n_inputs, n_frames_taken)
 *   frames: cmp_can_frame records (frame_array.FRAME_DTYPE), times: float64, one per frame
 *   (the reader's monotonic clock); the outputs: writable cmp_input records (the engine's
 *   INPUT_DTYPE), float64 source stamps and int32 power_rating_pct (-1 for a set-point), all
 *   of one length. Stops before a frame when fewer than TELEM_MAX_OUT output slots are left.
 * expire(t): abandon transfers older than the timeout at t (Decoder.expire).
 * counts() -> dict: every cmp_telem_counts field; rejections by name with zero counts left
 *   out (as Python's Counter shows them), nodes_seen as a sorted tuple.
 * Module constants: DC_REASON_NAMES, CAN_FRAME_SIZE, TELEM_MAX_OUT.
 * The calls are short (one burst of frames) and hold the GIL. companion/io/dronecan/c_decoder.py
 * is the Python side. */
#include "module_shared.h" /* Python.h first */

#include <math.h>
#include <stdlib.h>
#include <string.h>

#include "cmp_can.h"

typedef struct {
    PyObject_HEAD
    cmp_telem *telem;
    void *mem;
} TelemetryObject;

static void Telemetry_dealloc(TelemetryObject *self) {
    free(self->mem);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* An int argument: None -> none_value; otherwise lo..INT32_MAX (larger ones clamped if clamp,
 * else refused). 0, or -1 with ValueError naming it. */
static int int_arg(PyObject *obj, const char *name, int32_t none_value, long lo, int clamp,
                   int32_t *out) {
    if (obj == NULL || obj == Py_None) {
        *out = none_value;
        return 0;
    }
    int overflow = 0;
    const long long v = PyLong_AsLongLongAndOverflow(obj, &overflow);
    if (v == -1 && PyErr_Occurred()) return -1;
    if (overflow < 0 || (!overflow && v < lo)) {
        PyErr_Format(PyExc_ValueError, "Telemetry: %s must be >= %ld", name, lo);
        return -1;
    }
    if (overflow > 0 || v > INT32_MAX) {
        if (!clamp) {
            PyErr_Format(PyExc_ValueError, "Telemetry: %s is out of range", name);
            return -1;
        }
        *out = INT32_MAX;
        return 0;
    }
    *out = (int32_t)v;
    return 0;
}

/* A dict ESC index -> value into table (None: identity if identity, else all -1). Keys outside
 * 0..CMP_TELEM_MAX_ESC-1 can never match an index on the wire and are ignored; a None value is
 * no entry; values must be >= 0. */
static int index_map(PyObject *obj, const char *name, int identity, int32_t *table) {
    for (int k = 0; k < CMP_TELEM_MAX_ESC; k++) table[k] = identity ? k : -1;
    if (obj == NULL || obj == Py_None) return 0;
    if (!PyDict_Check(obj)) {
        PyErr_Format(PyExc_TypeError, "Telemetry: %s must be a dict or None", name);
        return -1;
    }
    for (int k = 0; k < CMP_TELEM_MAX_ESC; k++) table[k] = -1;
    PyObject *key, *value;
    Py_ssize_t pos = 0;
    while (PyDict_Next(obj, &pos, &key, &value)) {
        if (!PyLong_Check(key)) {
            PyErr_Format(PyExc_TypeError, "Telemetry: %s keys must be ESC indices (int)", name);
            return -1;
        }
        int overflow = 0;
        const long long k = PyLong_AsLongLongAndOverflow(key, &overflow);
        if (k == -1 && PyErr_Occurred()) return -1;
        int32_t v;
        if (int_arg(value, name, -1, 0, 0, &v) < 0) return -1;
        if (!overflow && k >= 0 && k < CMP_TELEM_MAX_ESC) table[k] = v;
    }
    return 0;
}

static int Telemetry_init(TelemetryObject *self, PyObject *args, PyObject *kwds) {
    static char *kw[] = {"esc_to_motor",      "n_motors",           "command_node",
                         "esc_nodes",         "node_change_s",      "transfer_timeout_s",
                         "max_transfer_bytes", NULL};
    PyObject *esc_to_motor = NULL, *n_motors = NULL, *command_node = NULL, *esc_nodes = NULL;
    PyObject *max_bytes = NULL;
    double node_change_s = 3.0, timeout = 0.1;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "|OOOOddO:Telemetry", kw, &esc_to_motor,
                                     &n_motors, &command_node, &esc_nodes, &node_change_s,
                                     &timeout, &max_bytes))
        return -1;
    cmp_telem_config cfg;
    memset(&cfg, 0, sizeof cfg);
    cfg.node_change_s = node_change_s;
    cfg.transfer_timeout_s = timeout;
    cfg.max_transfer_bytes = 64;
    if (index_map(esc_to_motor, "esc_to_motor", 1, cfg.esc_to_motor) < 0 ||
        index_map(esc_nodes, "esc_nodes", 0, cfg.expected_node) < 0 ||
        int_arg(n_motors, "n_motors", -1, 0, 1, &cfg.n_command) < 0 ||
        int_arg(command_node, "command_node", -1, 0, 1, &cfg.command_node) < 0 ||
        (max_bytes && int_arg(max_bytes, "max_transfer_bytes", 64, 1, 1,
                              &cfg.max_transfer_bytes) < 0))
        return -1;
    if (!(isfinite(timeout) && timeout > 0)) {
        PyErr_SetString(PyExc_ValueError,
                        "Telemetry: transfer_timeout_s must be a finite number > 0");
        return -1;
    }
    if (!(node_change_s > 0)) {
        PyErr_SetString(PyExc_ValueError, "Telemetry: node_change_s must be > 0");
        return -1;
    }
    void *mem = cmp_aligned_new(cmp_telem_bytes());
    if (!mem) {
        PyErr_NoMemory();
        return -1;
    }
    cmp_telem *telem = NULL;
    const cmp_status st = cmp_telem_init(&telem, &cfg, mem, cmp_telem_bytes());
    if (st != CMP_OK) {
        free(mem);
        cmp_status_error(st, "Telemetry");
        return -1;
    }
    free(self->mem); /* __init__ called again: a fresh decoder */
    self->mem = mem;
    self->telem = telem;
    return 0;
}

static int ready(TelemetryObject *self) {
    if (self->telem) return 0;
    PyErr_SetString(PyExc_RuntimeError, "Telemetry: not initialised");
    return -1;
}

/* 1 if a buffer's struct format is the one item code (a byte-order prefix allowed) */
static int format_is(const Py_buffer *view, const char *codes) {
    const char *f = view->format ? view->format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    return f[0] && !f[1] && strchr(codes, f[0]) != NULL;
}

/* A C-contiguous buffer of whole items of size bytes (codes NULL: records of any layout of that
 * size), naming it in errors. */
static int get_items(PyObject *obj, const char *name, size_t size, int writable,
                     const char *codes, const char *what, Py_buffer *view) {
    const int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "feed: %s must be a C-contiguous%s array of %s", name,
                     writable ? " writable" : "", what);
        return -1;
    }
    if (view->itemsize != (Py_ssize_t)size || (codes && !format_is(view, codes)) ||
        view->len % (Py_ssize_t)size != 0) {
        PyErr_Format(PyExc_ValueError, "feed: %s must hold %s (%zu-byte items), not items of "
                     "format '%s' and %zd bytes", name, what, size,
                     view->format ? view->format : "B", view->itemsize);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static PyObject *Telemetry_feed(TelemetryObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (ready(self) < 0) return NULL;
    if (nargs != 5) {
        PyErr_SetString(PyExc_TypeError,
                        "feed(frames, times, inputs_out, source_t_out, power_out)");
        return NULL;
    }
    Py_buffer bf, bt, bi, bs, bp;
    if (get_items(args[0], "frames", sizeof(cmp_can_frame), 0, NULL, "FRAME_DTYPE records",
                  &bf) < 0)
        return NULL;
    if (get_items(args[1], "times", sizeof(double), 0, "d", "float64", &bt) < 0) goto fail_f;
    if (get_items(args[2], "inputs_out", sizeof(cmp_input), 1, NULL, "INPUT_DTYPE records",
                  &bi) < 0)
        goto fail_t;
    if (get_items(args[3], "source_t_out", sizeof(double), 1, "d", "float64", &bs) < 0)
        goto fail_i;
    if (get_items(args[4], "power_out", sizeof(int32_t), 1, "i", "int32", &bp) < 0) goto fail_s;
    const Py_ssize_t n_frames = bf.len / (Py_ssize_t)sizeof(cmp_can_frame);
    const Py_ssize_t cap = bi.len / (Py_ssize_t)sizeof(cmp_input);
    if (bt.len / (Py_ssize_t)sizeof(double) != n_frames) {
        PyErr_Format(PyExc_ValueError, "feed: %zd frames need as many times, got %zd", n_frames,
                     bt.len / (Py_ssize_t)sizeof(double));
        goto fail_p;
    }
    if (bs.len / (Py_ssize_t)sizeof(double) != cap || bp.len / (Py_ssize_t)sizeof(int32_t) != cap) {
        PyErr_Format(PyExc_ValueError, "feed: inputs_out holds %zd records; source_t_out and "
                     "power_out must hold as many, not %zd and %zd", cap,
                     bs.len / (Py_ssize_t)sizeof(double), bp.len / (Py_ssize_t)sizeof(int32_t));
        goto fail_p;
    }
    const cmp_can_frame *frames = bf.buf;
    const double *times = bt.buf;
    cmp_input *in = bi.buf;
    double *source_t = bs.buf;
    int32_t *power = bp.buf;
    Py_ssize_t i = 0, n_out = 0;
    for (; i < n_frames && cap - n_out >= CMP_TELEM_MAX_OUT; i++)
        n_out += cmp_telem_feed(self->telem, &frames[i], times[i], in + n_out, source_t + n_out,
                                power + n_out);
    PyBuffer_Release(&bp);
    PyBuffer_Release(&bs);
    PyBuffer_Release(&bi);
    PyBuffer_Release(&bt);
    PyBuffer_Release(&bf);
    return Py_BuildValue("(nn)", n_out, i);
fail_p:
    PyBuffer_Release(&bp);
fail_s:
    PyBuffer_Release(&bs);
fail_i:
    PyBuffer_Release(&bi);
fail_t:
    PyBuffer_Release(&bt);
fail_f:
    PyBuffer_Release(&bf);
    return NULL;
}

static PyObject *Telemetry_expire(TelemetryObject *self, PyObject *arg) {
    if (ready(self) < 0) return NULL;
    const double t = PyFloat_AsDouble(arg);
    if (t == -1.0 && PyErr_Occurred()) return NULL;
    cmp_telem_expire(self->telem, t);
    Py_RETURN_NONE;
}

/* Set d[name] = value and drop the reference to value (NULL: an error already set). */
static int put(PyObject *d, const char *name, PyObject *value) {
    if (!value) return -1;
    const int rc = PyDict_SetItemString(d, name, value);
    Py_DECREF(value);
    return rc;
}

static PyObject *Telemetry_counts(TelemetryObject *self, PyObject *Py_UNUSED(ignored)) {
    if (ready(self) < 0) return NULL;
    const cmp_telem_counts *c = cmp_telem_counts_of(self->telem);
    PyObject *d = PyDict_New(), *rej = PyDict_New(), *nodes = PyList_New(0);
    if (!d || !rej || !nodes) goto fail;
    const struct {
        const char *name;
        uint64_t value;
    } fields[] = {{"frames", c->frames},
                  {"accepted", c->accepted},
                  {"readings", c->readings},
                  {"setpoints", c->setpoints},
                  {"node_status", c->node_status},
                  {"unmapped", c->unmapped},
                  {"foreign_commands", c->foreign_commands},
                  {"conflicting_readings", c->conflicting_readings},
                  {"node_changes", c->node_changes}};
    for (size_t k = 0; k < sizeof fields / sizeof fields[0]; k++)
        if (put(d, fields[k].name, PyLong_FromUnsignedLongLong(fields[k].value)) < 0) goto fail;
    for (int k = 0; k < CMP_DC_N_REASONS; k++)
        if (c->rejections[k] &&
            put(rej, CMP_DC_REASON_NAMES[k], PyLong_FromUnsignedLongLong(c->rejections[k])) < 0)
            goto fail;
    for (int n = 0; n < 128; n++) {
        if (!(c->nodes_seen[n >> 6] >> (n & 63) & 1u)) continue;
        PyObject *v = PyLong_FromLong(n);
        const int bad = !v || PyList_Append(nodes, v) < 0;
        Py_XDECREF(v);
        if (bad) goto fail;
    }
    if (put(d, "rejections", rej) < 0) {
        rej = NULL;
        goto fail;
    }
    rej = NULL;
    PyObject *tup = PyList_AsTuple(nodes);
    Py_CLEAR(nodes);
    if (put(d, "nodes_seen", tup) < 0 ||
        put(d, "last_conflict", PyUnicode_FromString(c->last_conflict)) < 0 ||
        put(d, "last_change", PyUnicode_FromString(c->last_change)) < 0)
        goto fail;
    return d;
fail:
    Py_XDECREF(d);
    Py_XDECREF(rej);
    Py_XDECREF(nodes);
    return NULL;
}

static PyMethodDef Telemetry_methods[] = {
    {"feed", (PyCFunction)(void (*)(void))Telemetry_feed, METH_FASTCALL,
     "feed(frames, times, inputs_out, source_t_out, power_out) -> (n_inputs, n_frames_taken)"},
    {"expire", (PyCFunction)Telemetry_expire, METH_O,
     "expire(t): abandon transfers older than the timeout at t"},
    {"counts", (PyCFunction)Telemetry_counts, METH_NOARGS,
     "counts() -> dict of every count (rejections by name, nodes_seen, last_conflict, ...)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject TelemetryType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "companion._rnn.Telemetry",
    .tp_basicsize = sizeof(TelemetryObject),
    .tp_dealloc = (destructor)Telemetry_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The DroneCAN decoder and the telemetry decoder (cmp_can.h cmp_telem)",
    .tp_methods = Telemetry_methods,
    .tp_init = (initproc)Telemetry_init,
    .tp_new = PyType_GenericNew,
};

int cmp_dronecan_module_add(PyObject *m) {
    if (PyType_Ready(&TelemetryType) < 0) return -1;
    Py_INCREF(&TelemetryType);
    if (PyModule_AddObject(m, "Telemetry", (PyObject *)&TelemetryType) < 0) {
        Py_DECREF(&TelemetryType);
        return -1;
    }
    PyObject *names = PyTuple_New(CMP_DC_N_REASONS);
    if (!names) return -1;
    for (int k = 0; k < CMP_DC_N_REASONS; k++) {
        PyObject *s = PyUnicode_FromString(CMP_DC_REASON_NAMES[k]);
        if (!s) {
            Py_DECREF(names);
            return -1;
        }
        PyTuple_SET_ITEM(names, k, s);
    }
    if (PyModule_AddObject(m, "DC_REASON_NAMES", names) < 0) {
        Py_DECREF(names);
        return -1;
    }
    if (PyModule_AddIntConstant(m, "CAN_FRAME_SIZE", (long)sizeof(cmp_can_frame)) < 0 ||
        PyModule_AddIntConstant(m, "TELEM_MAX_OUT", CMP_TELEM_MAX_OUT) < 0)
        return -1;
    return 0;
}
