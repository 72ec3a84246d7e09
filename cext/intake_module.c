/* intake_module.c - the CPython binding of the live intake (cmp_intake.h).
 *
 *   Intake(engine, config, wake_fd=-1)
 *     feed(frames, now)            frames (FRAME_DTYPE records) from the caller, in one call
 *     start(fd, transport)         a thread reading a SocketCAN or socketcand socket
 *     stop()                       join it (also on dealloc)
 *     drain(slots, events) -> (n, n_events)   decided inputs out, into caller buffers
 *     status() -> dict             the overload state, the counts, the lag
 *     counts() -> dict             the telemetry decoder's counts
 *     set_source(source)           the throttle source the service chose
 *
 * The engine is the Engine object's (engine_module.c), used under its lock; the intake keeps a
 * reference to it. feed() and drain() release the GIL while they hold the intake's locks, so
 * the reader thread is never waiting for Python. */
#include "module_shared.h" /* Python.h first */

#include <errno.h>
#include <math.h>
#include <stddef.h>
#include <stdlib.h>
#include <string.h>

#include "cmp_can.h"
#include "cmp_intake.h"

typedef struct {
    PyObject_HEAD
    PyObject *engine_obj;
    cmp_intake *intake;
    void *mem;
} IntakeObject;

static int dict_double(PyObject *d, const char *key, double *out) {
    PyObject *v = PyDict_GetItemString(d, key); /* borrowed */
    if (!v) return 0;
    const double x = PyFloat_AsDouble(v);
    if (x == -1.0 && PyErr_Occurred()) return -1;
    *out = x;
    return 0;
}

static int dict_int(PyObject *d, const char *key, int32_t *out) {
    PyObject *v = PyDict_GetItemString(d, key);
    if (!v || v == Py_None) return 0;
    const long x = PyLong_AsLong(v);
    if (x == -1 && PyErr_Occurred()) return -1;
    if (x < INT32_MIN || x > INT32_MAX) {
        PyErr_Format(PyExc_ValueError, "Intake: %s out of range", key);
        return -1;
    }
    *out = (int32_t)x;
    return 0;
}

/* an {ESC index: value} dict into table (None or absent: left as it is) */
static int dict_table(PyObject *d, const char *key, int32_t *table) {
    PyObject *m = PyDict_GetItemString(d, key);
    if (!m || m == Py_None) return 0;
    if (!PyDict_Check(m)) {
        PyErr_Format(PyExc_TypeError, "Intake: %s must be a dict", key);
        return -1;
    }
    for (int k = 0; k < CMP_TELEM_MAX_ESC; k++) table[k] = -1;
    PyObject *ko, *vo;
    Py_ssize_t pos = 0;
    while (PyDict_Next(m, &pos, &ko, &vo)) {
        const long i = PyLong_AsLong(ko), v = PyLong_AsLong(vo);
        if ((i == -1 || v == -1) && PyErr_Occurred()) return -1;
        if (i < 0 || i >= CMP_TELEM_MAX_ESC || v < 0 || v > INT32_MAX) {
            PyErr_Format(PyExc_ValueError, "Intake: %s entry %ld: %ld out of range", key, i, v);
            return -1;
        }
        table[i] = (int32_t)v;
    }
    return 0;
}

static int read_config(PyObject *d, cmp_intake_config *c) {
    if (!PyDict_Check(d)) {
        PyErr_SetString(PyExc_TypeError, "Intake: config must be a dict");
        return -1;
    }
    memset(c, 0, sizeof *c);
    for (int k = 0; k < CMP_TELEM_MAX_ESC; k++) {
        c->telem.esc_to_motor[k] = k; /* identity unless mapped */
        c->telem.expected_node[k] = -1;
    }
    c->telem.n_command = -1;
    c->telem.command_node = -1;
    c->telem.node_change_s = 3.0;
    c->telem.transfer_timeout_s = 0.1;
    c->telem.max_transfer_bytes = 64;
    c->lag_limit_s = 0.1;
    c->hold_s = 0.1;
    c->resume_s = 0.5;
    c->step_s = 0.25;
    c->source = CMP_SRC_AUTO;
    c->capacity = 4096;
    c->event_capacity = 4096;
    if (dict_table(d, "esc_to_motor", c->telem.esc_to_motor) < 0 ||
        dict_table(d, "esc_nodes", c->telem.expected_node) < 0 ||
        dict_int(d, "n_command", &c->telem.n_command) < 0 ||
        dict_int(d, "command_node", &c->telem.command_node) < 0 ||
        dict_double(d, "node_change_s", &c->telem.node_change_s) < 0 ||
        dict_double(d, "transfer_timeout_s", &c->telem.transfer_timeout_s) < 0 ||
        dict_int(d, "max_transfer_bytes", &c->telem.max_transfer_bytes) < 0 ||
        dict_double(d, "lag_limit_s", &c->lag_limit_s) < 0 ||
        dict_double(d, "hold_s", &c->hold_s) < 0 ||
        dict_double(d, "resume_s", &c->resume_s) < 0 ||
        dict_double(d, "step_s", &c->step_s) < 0 || dict_int(d, "source", &c->source) < 0 ||
        dict_int(d, "capacity", &c->capacity) < 0 ||
        dict_int(d, "event_capacity", &c->event_capacity) < 0)
        return -1;
    return 0;
}

static void Intake_dealloc(IntakeObject *self) {
    if (self->intake) {
        Py_BEGIN_ALLOW_THREADS;
        cmp_intake_stop(self->intake);
        Py_END_ALLOW_THREADS;
    }
    free(self->mem);
    Py_XDECREF(self->engine_obj);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *Intake_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    static char *kwlist[] = {"engine", "config", "wake_fd", NULL};
    PyObject *engine_obj, *config;
    int wake_fd = -1;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "OO|i", kwlist, &engine_obj, &config, &wake_fd))
        return NULL;
    cmp_engine *engine;
    pthread_mutex_t *lock;
    if (cmp_engine_borrow(engine_obj, &engine, &lock) < 0) return NULL;
    cmp_intake_config cfg;
    if (read_config(config, &cfg) < 0) return NULL;
    const size_t bytes = cmp_intake_bytes(&cfg);
    if (bytes == 0) {
        PyErr_SetString(PyExc_ValueError,
                        "Intake: capacity must be >= 1 and event_capacity >= 64");
        return NULL;
    }
    IntakeObject *self = (IntakeObject *)type->tp_alloc(type, 0);
    if (!self) return NULL;
    self->mem = cmp_aligned_new(bytes);
    if (!self->mem) {
        Py_DECREF(self);
        return PyErr_NoMemory();
    }
    Py_INCREF(engine_obj);
    self->engine_obj = engine_obj;
    const cmp_status st = cmp_intake_init(&self->intake, &cfg, engine, lock, wake_fd, self->mem,
                                          bytes);
    if (st != CMP_OK) {
        self->intake = NULL;
        Py_DECREF(self);
        if (st == CMP_E_OPTION) {
            PyErr_SetString(PyExc_ValueError,
                            "Intake: an option out of range (lag_limit_s > 0, hold_s >= 0, "
                            "resume_s >= 0, step_s > 0, source 0..2, node_change_s > 0, "
                            "transfer_timeout_s > 0, max_transfer_bytes >= 1)");
            return NULL;
        }
        return cmp_status_error(st, "Intake");
    }
    return (PyObject *)self;
}

static int get_buffer(PyObject *obj, const char *what, size_t size, int writable,
                      Py_buffer *view) {
    const int flags = PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "Intake: %s must be a C-contiguous%s buffer", what,
                     writable ? " writable" : "");
        return -1;
    }
    if (view->len % (Py_ssize_t)size != 0) {
        PyErr_Format(PyExc_ValueError, "Intake: %s holds %zd bytes, not whole records of %zu",
                     what, view->len, size);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static PyObject *Intake_feed(IntakeObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "feed(frames, now)");
        return NULL;
    }
    const double now = PyFloat_AsDouble(args[1]);
    if (now == -1.0 && PyErr_Occurred()) return NULL;
    Py_buffer b;
    if (get_buffer(args[0], "frames", sizeof(cmp_can_frame), 0, &b) < 0) return NULL;
    const size_t n = (size_t)b.len / sizeof(cmp_can_frame);
    Py_BEGIN_ALLOW_THREADS;
    cmp_intake_feed(self->intake, (const cmp_can_frame *)b.buf, n, now);
    Py_END_ALLOW_THREADS;
    PyBuffer_Release(&b);
    Py_RETURN_NONE;
}

static PyObject *Intake_start(IntakeObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "start(fd, transport)");
        return NULL;
    }
    const long fd = PyLong_AsLong(args[0]), tr = PyLong_AsLong(args[1]);
    if ((fd == -1 || tr == -1) && PyErr_Occurred()) return NULL;
    const int e = cmp_intake_start(self->intake, (int)fd, (int)tr);
    if (e != 0) {
        errno = e;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    Py_RETURN_NONE;
}

static PyObject *Intake_stop(IntakeObject *self, PyObject *noargs) {
    (void)noargs;
    Py_BEGIN_ALLOW_THREADS;
    cmp_intake_stop(self->intake);
    Py_END_ALLOW_THREADS;
    Py_RETURN_NONE;
}

static PyObject *Intake_drain(IntakeObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "drain(slots, events)");
        return NULL;
    }
    Py_buffer bs, be;
    if (get_buffer(args[0], "slots", sizeof(cmp_intake_slot), 1, &bs) < 0) return NULL;
    if (get_buffer(args[1], "events", sizeof(cmp_event), 1, &be) < 0) {
        PyBuffer_Release(&bs);
        return NULL;
    }
    size_t n, n_ev = 0;
    Py_BEGIN_ALLOW_THREADS;
    n = cmp_intake_drain(self->intake, (cmp_intake_slot *)bs.buf,
                         (size_t)bs.len / sizeof(cmp_intake_slot), (cmp_event *)be.buf,
                         (size_t)be.len / sizeof(cmp_event), &n_ev);
    Py_END_ALLOW_THREADS;
    PyBuffer_Release(&bs);
    PyBuffer_Release(&be);
    return Py_BuildValue("(nn)", (Py_ssize_t)n, (Py_ssize_t)n_ev);
}

static PyObject *Intake_status(IntakeObject *self, PyObject *noargs) {
    (void)noargs;
    cmp_intake_status s;
    Py_BEGIN_ALLOW_THREADS;
    s = cmp_intake_status_of(self->intake);
    Py_END_ALLOW_THREADS;
    return Py_BuildValue(
        "{s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:d,s:d,s:d,s:d,s:d,s:d,s:d,s:O,s:i,s:i,s:O}",
        "frames_read", (unsigned long long)s.frames_read, "decided",
        (unsigned long long)s.decided, "stale_dropped", (unsigned long long)s.stale_dropped,
        "hold_dropped", (unsigned long long)s.hold_dropped, "ring_dropped",
        (unsigned long long)s.ring_dropped, "ignored_setpoints",
        (unsigned long long)s.ignored_setpoints, "overloads", (unsigned long long)s.overloads,
        "clock_steps", (unsigned long long)s.clock_steps, "wakes", (unsigned long long)s.wakes,
        "reads", (unsigned long long)s.reads, "rejected", (unsigned long long)s.rejected,
        "max_lag_s", s.max_lag_s, "lag_s", s.lag_s, "overload_lag_s", s.overload_lag_s,
        "overload_since", s.overload_since,
        "overload_ended", s.overload_ended, "t_newest", s.t_newest, "source_chosen_t",
        s.source_chosen_t, "overloaded", s.overloaded ? Py_True : Py_False, "source",
        (int)s.source, "error", (int)s.error, "running", s.running ? Py_True : Py_False);
}

static PyObject *Intake_counts(IntakeObject *self, PyObject *noargs) {
    (void)noargs;
    cmp_telem_counts c;
    Py_BEGIN_ALLOW_THREADS;
    cmp_intake_telem_counts(self->intake, &c);
    Py_END_ALLOW_THREADS;
    PyObject *rej = PyDict_New();
    if (!rej) return NULL;
    for (int k = 0; k < CMP_DC_N_REASONS; k++) {
        if (!c.rejections[k]) continue;
        PyObject *v = PyLong_FromUnsignedLongLong((unsigned long long)c.rejections[k]);
        if (!v || PyDict_SetItemString(rej, CMP_DC_REASON_NAMES[k], v) < 0) {
            Py_XDECREF(v);
            Py_DECREF(rej);
            return NULL;
        }
        Py_DECREF(v);
    }
    PyObject *nodes = PyList_New(0);
    if (!nodes) {
        Py_DECREF(rej);
        return NULL;
    }
    for (int n = 0; n < 128; n++) {
        if (!((c.nodes_seen[n / 64] >> (n % 64)) & 1u)) continue;
        PyObject *v = PyLong_FromLong(n);
        if (!v || PyList_Append(nodes, v) < 0) {
            Py_XDECREF(v);
            Py_DECREF(rej);
            Py_DECREF(nodes);
            return NULL;
        }
        Py_DECREF(v);
    }
    return Py_BuildValue("{s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:K,s:N,s:N,s:s,s:s}", "frames",
                         (unsigned long long)c.frames, "accepted", (unsigned long long)c.accepted,
                         "readings", (unsigned long long)c.readings, "setpoints",
                         (unsigned long long)c.setpoints, "node_status",
                         (unsigned long long)c.node_status, "unmapped",
                         (unsigned long long)c.unmapped, "foreign_commands",
                         (unsigned long long)c.foreign_commands, "conflicting_readings",
                         (unsigned long long)c.conflicting_readings, "node_changes",
                         (unsigned long long)c.node_changes, "rejections", rej, "nodes_seen",
                         nodes, "last_conflict", c.last_conflict, "last_change", c.last_change);
}

static PyObject *Intake_set_source(IntakeObject *self, PyObject *arg) {
    const long s = PyLong_AsLong(arg);
    if (s == -1 && PyErr_Occurred()) return NULL;
    if (s < CMP_SRC_AUTO || s > CMP_SRC_MAVLINK) {
        PyErr_SetString(PyExc_ValueError, "set_source: SRC_AUTO, SRC_RAW or SRC_MAVLINK");
        return NULL;
    }
    Py_BEGIN_ALLOW_THREADS;
    cmp_intake_set_source(self->intake, (int)s);
    Py_END_ALLOW_THREADS;
    Py_RETURN_NONE;
}

static PyMethodDef Intake_methods[] = {
    {"feed", (PyCFunction)(void (*)(void))Intake_feed, METH_FASTCALL,
     "feed(frames, now): frames (FRAME_DTYPE) from the caller, stamped with now"},
    {"start", (PyCFunction)(void (*)(void))Intake_start, METH_FASTCALL,
     "start(fd, transport): a thread reading a non-blocking socket (TR_SOCKETCAN/SOCKETCAND)"},
    {"stop", (PyCFunction)Intake_stop, METH_NOARGS, "stop(): join the reader thread"},
    {"drain", (PyCFunction)(void (*)(void))Intake_drain, METH_FASTCALL,
     "drain(slots, events) -> (n, n_events): decided inputs, oldest first"},
    {"status", (PyCFunction)Intake_status, METH_NOARGS, "the overload state and counts"},
    {"counts", (PyCFunction)Intake_counts, METH_NOARGS, "the telemetry decoder's counts"},
    {"set_source", (PyCFunction)Intake_set_source, METH_O, "set_source(SRC_RAW|SRC_MAVLINK)"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject IntakeType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "companion._rnn.Intake",
    .tp_basicsize = sizeof(IntakeObject),
    .tp_dealloc = (destructor)Intake_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The live intake (cext/cmp_intake.h; companion.service.intake).",
    .tp_methods = Intake_methods,
    .tp_new = Intake_new,
};

int cmp_intake_module_add(PyObject *m) {
    if (PyType_Ready(&IntakeType) < 0) return -1;
    Py_INCREF(&IntakeType);
    if (PyModule_AddObject(m, "Intake", (PyObject *)&IntakeType) < 0) {
        Py_DECREF(&IntakeType);
        return -1;
    }
    PyObject *layout = Py_BuildValue(
        "(n{s:n,s:n,s:n,s:n,s:n,s:n,s:n,s:n})", (Py_ssize_t)sizeof(cmp_intake_slot), "in",
        (Py_ssize_t)offsetof(cmp_intake_slot, in), "source_t",
        (Py_ssize_t)offsetof(cmp_intake_slot, source_t), "decided_wall",
        (Py_ssize_t)offsetof(cmp_intake_slot, decided_wall), "decided_mono",
        (Py_ssize_t)offsetof(cmp_intake_slot, decided_mono), "power_pct",
        (Py_ssize_t)offsetof(cmp_intake_slot, power_pct), "n_events",
        (Py_ssize_t)offsetof(cmp_intake_slot, n_events), "a",
        (Py_ssize_t)offsetof(cmp_intake_slot, a), "stats",
        (Py_ssize_t)offsetof(cmp_intake_slot, stats));
    if (!layout || PyModule_AddObject(m, "INTAKE_SLOT_LAYOUT", layout) < 0) {
        Py_XDECREF(layout);
        return -1;
    }
    if (PyModule_AddIntConstant(m, "SRC_AUTO", CMP_SRC_AUTO) < 0 ||
        PyModule_AddIntConstant(m, "SRC_RAW", CMP_SRC_RAW) < 0 ||
        PyModule_AddIntConstant(m, "SRC_MAVLINK", CMP_SRC_MAVLINK) < 0 ||
        PyModule_AddIntConstant(m, "TR_SOCKETCAN", CMP_TR_SOCKETCAN) < 0 ||
        PyModule_AddIntConstant(m, "TR_SOCKETCAND", CMP_TR_SOCKETCAND) < 0 ||
        PyModule_AddIntConstant(m, "INTAKE_MAX_CHAN", CMP_ENG_MAX_CHAN) < 0)
        return -1;
    return 0;
}
