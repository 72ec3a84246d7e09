/*
 * module.c - the thin CPython binding of the kernels: companion._rnn.
 *
 * Kernel: a packed model (arena and scratch allocated once, 64-byte aligned).
 *   predict(windows, out, standardized=False, thesis=False): buffer protocol,
 *     float32, C-contiguous, checked here with errors that name the problem;
 *     the GIL is released for large batches.
 *   time(windows, out, n_iter, thesis=False): the kernel alone, timed in C.
 *   stream(n_motors, input_filter, max_gap_s, closed_loop=0, anchor_throttle=0.1,
 *          anchor_period=0)
 *     -> Stream; closed_loop is the free-run bitmask (bit 0 rpm, 1 voltage,
 *     2 current, 3 temperature; see cmp_rnn.h).
 * Stream.push(motor, t, throttle, rpm, voltage, current, temperature) -> 4 floats.
 * Stream.push_many(motor, t, values, out): n pushes in order, int32 (n,), float64
 *   (n,), float32 (n, 5) and a writable float32 (n, 4), all C-contiguous; every
 *   motor index is checked before anything is pushed; the GIL is released around
 *   the loop. A Stream is not thread-safe: while push_many runs without the GIL,
 *   any other call on the same Stream raises RuntimeError instead of racing.
 * Everything Python-facing that is not hot lives in companion/model/predictor.py.
 */
#include "module_shared.h"

#include <math.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#ifndef CMP_BUILD_FLAGS
#define CMP_BUILD_FLAGS "unknown"
#endif
#ifndef CMP_NATIVE
#define CMP_NATIVE 0
#endif

#define GIL_RELEASE_BATCH 128

void *cmp_aligned_new(size_t bytes) {
    void *p = NULL;
    if (bytes == 0) bytes = CMP_ALIGN_BYTES;
    if (posix_memalign(&p, CMP_ALIGN_BYTES, bytes) != 0) return NULL;
    return p;
}

PyObject *cmp_status_error(cmp_status st, const char *what) {
    PyObject *exc = st == CMP_E_ISA ? PyExc_RuntimeError : PyExc_ValueError;
    PyErr_Format(exc, "%s: %s", what, cmp_status_str(st));
    return NULL;
}

/* ------------------------------------------------------------------ Kernel */

/* KernelObject: module_shared.h (the engine's binding reads its model) */

static void Kernel_dealloc(KernelObject *self) {
    free(self->arena);
    free(self->work);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

/* Borrow a float32 C-contiguous buffer of exactly n floats, naming it in errors. */
static int get_floats(PyObject *obj, Py_ssize_t n, const char *name, Py_buffer *view) {
    if (PyObject_GetBuffer(obj, view, PyBUF_RECORDS_RO) != 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s: expected a float32 array, got %.100s", name,
                     Py_TYPE(obj)->tp_name);
        return -1;
    }
    const char *f = view->format ? view->format : "B";
    if (view->itemsize != 4 || !(strcmp(f, "f") == 0 || strcmp(f, "<f") == 0 ||
                                 strcmp(f, "=f") == 0)) {
        PyErr_Format(PyExc_ValueError, "%s: expected float32 values, got format '%s'", name, f);
        PyBuffer_Release(view);
        return -1;
    }
    if (!PyBuffer_IsContiguous(view, 'C')) {
        PyErr_Format(PyExc_ValueError, "%s: array is not C-contiguous", name);
        PyBuffer_Release(view);
        return -1;
    }
    if (view->len / 4 != n) {
        PyErr_Format(PyExc_ValueError, "%s: has %zd values, expected %zd", name, view->len / 4, n);
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static PyObject *Kernel_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    static char *kwlist[] = {"arch", "n_hist", "hidden", "activation", "output_activation",
                             "W_in", "W_rec", "b", "out_W", "out_b", "x_mean", "x_std",
                             "y_mean", "y_std", "isa", NULL};
    int arch, n_hist, act, out_act, isa = CMP_ISA_AUTO;
    PyObject *hidden, *W_in, *W_rec, *b, *out_W, *out_b, *xm, *xs, *ym, *ys;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "iiOiiOOOOOOOOO|i", kwlist, &arch, &n_hist,
                                     &hidden, &act, &out_act, &W_in, &W_rec, &b, &out_W, &out_b,
                                     &xm, &xs, &ym, &ys, &isa))
        return NULL;
    if (!PyTuple_Check(hidden) || !PyList_Check(W_in) || !PyList_Check(W_rec) || !PyList_Check(b)) {
        PyErr_SetString(PyExc_TypeError, "hidden must be a tuple; W_in, W_rec and b lists");
        return NULL;
    }
    const Py_ssize_t L = PyTuple_GET_SIZE(hidden);
    if (L < 1 || L > CMP_MAX_LAYERS || PyList_GET_SIZE(W_in) != L || PyList_GET_SIZE(W_rec) != L ||
        PyList_GET_SIZE(b) != L) {
        PyErr_Format(PyExc_ValueError, "need 1 to %d layers with one W_in, W_rec and b each",
                     CMP_MAX_LAYERS);
        return NULL;
    }
    cmp_spec spec;
    memset(&spec, 0, sizeof spec);
    spec.arch = (cmp_arch)arch;
    spec.n_hist = n_hist;
    spec.n_layers = (int)L;
    spec.activation = (cmp_act)act;
    spec.output_activation = (cmp_act)out_act;
    for (Py_ssize_t l = 0; l < L; l++) {
        long n = PyLong_AsLong(PyTuple_GET_ITEM(hidden, l));
        if (n == -1 && PyErr_Occurred()) return NULL;
        if (n < 1 || n > CMP_MAX_WIDTH) {
            PyErr_Format(PyExc_ValueError, "layer %zd: width %ld out of range 1..%d", l, n,
                         CMP_MAX_WIDTH);
            return NULL;
        }
        spec.hidden[l] = (int)n;
    }
    if (n_hist < 1 || n_hist > CMP_MAX_HIST) {
        PyErr_Format(PyExc_ValueError, "n_hist %d out of range 1..%d", n_hist, CMP_MAX_HIST);
        return NULL;
    }
    const int G = arch == CMP_ARCH_LSTM ? 4 : 1;
    /* views: 3 per layer + 6 */
    Py_buffer views[3 * CMP_MAX_LAYERS + 6];
    int n_views = 0;
    char name[64];
    KernelObject *self = NULL;
    for (Py_ssize_t l = 0; l < L; l++) {
        const Py_ssize_t n = spec.hidden[l];
        const Py_ssize_t K = l ? spec.hidden[l - 1] : (arch == CMP_ARCH_NN ? 1 + 5 * n_hist : 6);
        snprintf(name, sizeof name, "layers.%zd.W_in", l);
        if (get_floats(PyList_GET_ITEM(W_in, l), G * n * K, name, &views[n_views]) != 0) goto fail;
        spec.W_in[l] = views[n_views++].buf;
        if (arch != CMP_ARCH_NN) {
            snprintf(name, sizeof name, "layers.%zd.W_rec", l);
            if (get_floats(PyList_GET_ITEM(W_rec, l), G * n * n, name, &views[n_views]) != 0)
                goto fail;
            spec.W_rec[l] = views[n_views++].buf;
        }
        snprintf(name, sizeof name, "layers.%zd.b", l);
        if (get_floats(PyList_GET_ITEM(b, l), G * n, name, &views[n_views]) != 0) goto fail;
        spec.b[l] = views[n_views++].buf;
    }
    struct { PyObject *obj; Py_ssize_t n; const char *name; const float **dst; } rest[] = {
        {out_W, 4 * (Py_ssize_t)spec.hidden[L - 1], "out.W", &spec.out_W},
        {out_b, 4, "out.b", &spec.out_b},
        {xm, 6, "x_mean", &spec.x_mean},
        {xs, 6, "x_std", &spec.x_std},
        {ym, 4, "y_mean", &spec.y_mean},
        {ys, 4, "y_std", &spec.y_std},
    };
    for (size_t i = 0; i < sizeof rest / sizeof rest[0]; i++) {
        if (get_floats(rest[i].obj, rest[i].n, rest[i].name, &views[n_views]) != 0) goto fail;
        *rest[i].dst = views[n_views++].buf;
    }
    cmp_status st;
    const size_t need = cmp_model_arena_floats(&spec, &st);
    if (st != CMP_OK) {
        cmp_status_error(st, "model");
        goto fail;
    }
    self = (KernelObject *)type->tp_alloc(type, 0);
    if (!self) goto fail;
    self->arena = cmp_aligned_new(need * sizeof(float));
    if (!self->arena) {
        PyErr_NoMemory();
        goto fail;
    }
    st = cmp_model_init(&self->model, &spec, self->arena, need, (cmp_isa)isa);
    if (st != CMP_OK) {
        cmp_status_error(st, "model");
        goto fail;
    }
    self->work = cmp_aligned_new(cmp_work_floats(&self->model) * sizeof(float));
    if (!self->work) {
        PyErr_NoMemory();
        goto fail;
    }
    for (int i = 0; i < n_views; i++) PyBuffer_Release(&views[i]);
    return (PyObject *)self;
fail:
    for (int i = 0; i < n_views; i++) PyBuffer_Release(&views[i]);
    Py_XDECREF(self);
    return NULL;
}

/* Borrow windows (batch, n_hist, 6) and out (batch, 4). */
static int get_batch(KernelObject *self, PyObject *w_obj, PyObject *o_obj, Py_buffer *w,
                     Py_buffer *o) {
    if (PyObject_GetBuffer(w_obj, w, PyBUF_RECORDS_RO) != 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "windows: expected a float32 array, got %.100s",
                     Py_TYPE(w_obj)->tp_name);
        return -1;
    }
    const char *f = w->format ? w->format : "B";
    const int T = self->model.spec.n_hist;
    if (w->itemsize != 4 || !(strcmp(f, "f") == 0 || strcmp(f, "<f") == 0 || strcmp(f, "=f") == 0)) {
        PyErr_Format(PyExc_ValueError, "windows: expected float32, got format '%s'", f);
        goto fail_w;
    }
    if (w->ndim != 3 || w->shape[1] != T || w->shape[2] != 6) {
        if (w->ndim == 3)
            PyErr_Format(PyExc_ValueError,
                         "windows: expected shape (batch, %d, 6), got (%zd, %zd, %zd)", T,
                         w->shape[0], w->shape[1], w->shape[2]);
        else
            PyErr_Format(PyExc_ValueError, "windows: expected 3 dimensions (batch, %d, 6), got %d",
                         T, w->ndim);
        goto fail_w;
    }
    if (!PyBuffer_IsContiguous(w, 'C')) {
        PyErr_SetString(PyExc_ValueError,
                        "windows: array is not C-contiguous (numpy.ascontiguousarray fixes it)");
        goto fail_w;
    }
    if (PyObject_GetBuffer(o_obj, o, PyBUF_RECORDS) != 0) {
        PyErr_Clear();
        PyErr_SetString(PyExc_ValueError, "out: expected a writable float32 array");
        goto fail_w;
    }
    f = o->format ? o->format : "B";
    if (o->itemsize != 4 || !(strcmp(f, "f") == 0 || strcmp(f, "<f") == 0 || strcmp(f, "=f") == 0) ||
        o->ndim != 2 || o->shape[0] != w->shape[0] || o->shape[1] != 4 ||
        !PyBuffer_IsContiguous(o, 'C')) {
        PyErr_Format(PyExc_ValueError, "out: expected a C-contiguous float32 array (%zd, 4)",
                     w->shape[0]);
        PyBuffer_Release(o);
        goto fail_w;
    }
    return 0;
fail_w:
    PyBuffer_Release(w);
    return -1;
}

static PyObject *Kernel_predict(KernelObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs < 2 || nargs > 4) {
        PyErr_SetString(PyExc_TypeError, "predict(windows, out, standardized=False, thesis=False)");
        return NULL;
    }
    const int standardized = nargs > 2 ? PyObject_IsTrue(args[2]) : 0;
    const int thesis = nargs > 3 ? PyObject_IsTrue(args[3]) : 0;
    if (standardized < 0 || thesis < 0) return NULL;
    Py_buffer w, o;
    if (get_batch(self, args[0], args[1], &w, &o) != 0) return NULL;
    const size_t batch = (size_t)w.shape[0];
    const unsigned flags = standardized ? CMP_STANDARDIZED : 0u;
    cmp_status st;
    if (batch >= GIL_RELEASE_BATCH) {
        /* Without the GIL another thread may run this kernel at the same time: it gets
         * scratch of its own (one allocation per large batch, not per prediction). */
        float *work = cmp_aligned_new(cmp_work_floats(&self->model) * sizeof(float));
        if (!work) {
            PyBuffer_Release(&w);
            PyBuffer_Release(&o);
            return PyErr_NoMemory();
        }
        Py_BEGIN_ALLOW_THREADS
        st = thesis ? cmp_predict_thesis(&self->model, w.buf, batch, o.buf, work, flags)
                    : cmp_predict(&self->model, w.buf, batch, o.buf, work, flags);
        Py_END_ALLOW_THREADS
        free(work);
    } else {
        st = thesis ? cmp_predict_thesis(&self->model, w.buf, batch, o.buf, self->work, flags)
                    : cmp_predict(&self->model, w.buf, batch, o.buf, self->work, flags);
    }
    PyBuffer_Release(&w);
    PyBuffer_Release(&o);
    if (st != CMP_OK) return cmp_status_error(st, thesis ? "thesis kernel" : "predict");
    Py_RETURN_NONE;
}

static double now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e9 + (double)ts.tv_nsec;
}

/* time(windows, out, n_iter, thesis=False) -> seconds for n_iter batch calls, timed in C. */
static PyObject *Kernel_time(KernelObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs < 3 || nargs > 4) {
        PyErr_SetString(PyExc_TypeError, "time(windows, out, n_iter, thesis=False)");
        return NULL;
    }
    const long n_iter = PyLong_AsLong(args[2]);
    if (n_iter == -1 && PyErr_Occurred()) return NULL;
    if (n_iter < 1) {
        PyErr_SetString(PyExc_ValueError, "n_iter must be >= 1");
        return NULL;
    }
    const int thesis = nargs > 3 ? PyObject_IsTrue(args[3]) : 0;
    if (thesis < 0) return NULL;
    Py_buffer w, o;
    if (get_batch(self, args[0], args[1], &w, &o) != 0) return NULL;
    const size_t batch = (size_t)w.shape[0];
    float *work = cmp_aligned_new(cmp_work_floats(&self->model) * sizeof(float)); /* see predict */
    if (!work) {
        PyBuffer_Release(&w);
        PyBuffer_Release(&o);
        return PyErr_NoMemory();
    }
    cmp_status st = CMP_OK;
    double t0, t1;
    Py_BEGIN_ALLOW_THREADS
    t0 = now_ns();
    for (long i = 0; i < n_iter && st == CMP_OK; i++)
        st = thesis ? cmp_predict_thesis(&self->model, w.buf, batch, o.buf, work, 0)
                    : cmp_predict(&self->model, w.buf, batch, o.buf, work, 0);
    t1 = now_ns();
    Py_END_ALLOW_THREADS
    free(work);
    PyBuffer_Release(&w);
    PyBuffer_Release(&o);
    if (st != CMP_OK) return cmp_status_error(st, thesis ? "thesis kernel" : "time");
    return PyFloat_FromDouble((t1 - t0) * 1e-9);
}

static PyObject *Stream_create(KernelObject *kernel, int n_motors, int input_filter,
                               double max_gap_s, long closed_loop, double anchor_throttle,
                               int anchor_period);

static PyObject *Kernel_stream(KernelObject *self, PyObject *args, PyObject *kwds) {
    static char *kwlist[] = {"n_motors", "input_filter", "max_gap_s", "closed_loop",
                             "anchor_throttle", "anchor_period", NULL};
    int n_motors, input_filter, anchor_period = 0;
    double max_gap_s, anchor_throttle = (double)CMP_ANCHOR_THROTTLE_DEFAULT;
    long closed_loop = 0;
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "iid|ldi", kwlist, &n_motors, &input_filter,
                                     &max_gap_s, &closed_loop, &anchor_throttle,
                                     &anchor_period))
        return NULL;
    return Stream_create(self, n_motors, input_filter, max_gap_s, closed_loop, anchor_throttle,
                         anchor_period);
}

static PyObject *Kernel_get_isa(KernelObject *self, void *closure) {
    (void)closure;
    return PyUnicode_FromString(cmp_isa_name(self->model.isa));
}
static PyObject *Kernel_get_macs(KernelObject *self, void *closure) {
    (void)closure;
    return PyLong_FromUnsignedLongLong(cmp_macs_performed(&self->model));
}
static PyObject *Kernel_get_macs_eq20(KernelObject *self, void *closure) {
    (void)closure;
    return PyLong_FromUnsignedLongLong(cmp_macs_eq20(&self->model));
}
static PyObject *Kernel_get_n_hist(KernelObject *self, void *closure) {
    (void)closure;
    return PyLong_FromLong(self->model.spec.n_hist);
}

static PyMethodDef Kernel_methods[] = {
    {"predict", (PyCFunction)(void (*)(void))Kernel_predict, METH_FASTCALL,
     "predict(windows, out, standardized=False, thesis=False): fill out (batch, 4)."},
    {"time", (PyCFunction)(void (*)(void))Kernel_time, METH_FASTCALL,
     "time(windows, out, n_iter, thesis=False) -> seconds for n_iter batch calls, timed in C."},
    {"stream", (PyCFunction)(void (*)(void))Kernel_stream, METH_VARARGS | METH_KEYWORDS,
     "stream(n_motors, input_filter, max_gap_s, closed_loop=0, anchor_throttle=0.1, "
     "anchor_period=0) -> Stream."},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Kernel_getset[] = {
    {"isa", (getter)Kernel_get_isa, NULL, "instruction set of the forward pass", NULL},
    {"macs_performed", (getter)Kernel_get_macs, NULL, "multiply-adds per prediction", NULL},
    {"macs_eq20", (getter)Kernel_get_macs_eq20, NULL, "the thesis' eq. 20 count", NULL},
    {"n_hist", (getter)Kernel_get_n_hist, NULL, "history length", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

PyTypeObject KernelType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "companion._rnn.Kernel",
    .tp_basicsize = sizeof(KernelObject),
    .tp_dealloc = (destructor)Kernel_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "A packed prediction model (see companion.model.Predictor).",
    .tp_methods = Kernel_methods,
    .tp_getset = Kernel_getset,
    .tp_new = Kernel_new,
};

/* ------------------------------------------------------------------ Stream */

typedef struct {
    PyObject_HEAD
    KernelObject *kernel;
    cmp_stream stream;
    void *mem;
    int busy; /* push_many is running without the GIL; read and written under the GIL */
} StreamObject;

static PyTypeObject StreamType;

static PyObject *Stream_create(KernelObject *kernel, int n_motors, int input_filter,
                               double max_gap_s, long closed_loop, double anchor_throttle,
                               int anchor_period) {
    if (n_motors < 1 || n_motors > 1024) {
        PyErr_Format(PyExc_ValueError, "n_motors must be 1..1024, got %d", n_motors);
        return NULL;
    }
    if (input_filter < 0 || input_filter > 1000) {
        PyErr_Format(PyExc_ValueError, "input_filter must be 0..1000, got %d", input_filter);
        return NULL;
    }
    if (!(max_gap_s > 0.0)) {
        PyErr_SetString(PyExc_ValueError, "max_gap_s must be > 0");
        return NULL;
    }
    if (closed_loop < 0 || closed_loop > (long)CMP_CL_ALL) {
        PyErr_Format(PyExc_ValueError,
                     "closed_loop must be a bitmask 0..%u (1 rpm, 2 voltage, 4 current, "
                     "8 temperature), got %ld",
                     CMP_CL_ALL, closed_loop);
        return NULL;
    }
    if (!isfinite(anchor_throttle) || !isfinite((float)anchor_throttle)) {
        PyErr_Format(PyExc_ValueError, "anchor_throttle must be a finite float32, got %s",
                     isnan(anchor_throttle) ? "nan" : "an infinite value");
        return NULL;
    }
    if (anchor_period < 0 || (anchor_period > 0 && anchor_period <= kernel->model.spec.n_hist)) {
        PyErr_Format(PyExc_ValueError, "anchor_period must be 0 (never) or more than n_hist "
                     "(%d), got %d", kernel->model.spec.n_hist, anchor_period);
        return NULL;
    }
    StreamObject *self = PyObject_New(StreamObject, &StreamType);
    if (!self) return NULL;
    self->busy = 0;
    const size_t bytes = cmp_stream_bytes(&kernel->model, n_motors, input_filter);
    self->mem = cmp_aligned_new(bytes);
    if (!self->mem) {
        self->kernel = NULL;
        Py_DECREF(self);
        return PyErr_NoMemory();
    }
    Py_INCREF(kernel);
    self->kernel = kernel;
    cmp_status st = cmp_stream_init(&self->stream, &kernel->model, n_motors, input_filter,
                                    max_gap_s, self->mem, bytes);
    if (st == CMP_OK)
        st = cmp_stream_set_closed_loop(&self->stream, (unsigned)closed_loop,
                                        (float)anchor_throttle);
    if (st == CMP_OK) st = cmp_stream_set_anchor_period(&self->stream, anchor_period);
    if (st != CMP_OK) {
        Py_DECREF(self);
        return cmp_status_error(st, "stream");
    }
    return (PyObject *)self;
}

static void Stream_dealloc(StreamObject *self) {
    free(self->mem);
    Py_XDECREF(self->kernel);
    PyObject_Free(self);
}

/* 0 when the stream is free; otherwise RuntimeError and -1. */
static int check_free(StreamObject *self) {
    if (!self->busy) return 0;
    PyErr_SetString(PyExc_RuntimeError, "stream in use by another thread");
    return -1;
}

static PyObject *Stream_push(StreamObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (check_free(self) != 0) return NULL;
    if (nargs != 7) {
        PyErr_SetString(PyExc_TypeError,
                        "push(motor, t, throttle, rpm, voltage, current, temperature)");
        return NULL;
    }
    const long motor = PyLong_AsLong(args[0]);
    if (motor == -1 && PyErr_Occurred()) return NULL;
    if (motor < 0 || motor >= self->stream.n_motors) {
        PyErr_Format(PyExc_IndexError, "motor %ld out of range 0..%d", motor,
                     self->stream.n_motors - 1);
        return NULL;
    }
    double v[6];
    for (int i = 0; i < 6; i++) {
        v[i] = PyFloat_AsDouble(args[i + 1]);
        if (v[i] == -1.0 && PyErr_Occurred()) return NULL;
    }
    if (check_free(self) != 0) return NULL; /* a __float__ above may have let a thread in */
    float out[CMP_N_OUT];
    cmp_status st = cmp_stream_push(&self->stream, (int)motor, v[0], (float)v[1], (float)v[2],
                                    (float)v[3], (float)v[4], (float)v[5], out);
    if (st != CMP_OK) return cmp_status_error(st, "push");
    PyObject *t = PyTuple_New(CMP_N_OUT);
    if (!t) return NULL;
    for (int i = 0; i < CMP_N_OUT; i++) {
        PyObject *f = PyFloat_FromDouble(out[i]);
        if (!f) {
            Py_DECREF(t);
            return NULL;
        }
        PyTuple_SET_ITEM(t, i, f);
    }
    return t;
}

static PyObject *Stream_reset(StreamObject *self, PyObject *const *args, Py_ssize_t nargs) {
    long motor = -1;
    if (check_free(self) != 0) return NULL;
    if (nargs > 1) {
        PyErr_SetString(PyExc_TypeError, "reset(motor=-1)");
        return NULL;
    }
    if (nargs == 1) {
        motor = PyLong_AsLong(args[0]);
        if (motor == -1 && PyErr_Occurred()) return NULL;
    }
    if (motor >= self->stream.n_motors) {
        PyErr_Format(PyExc_IndexError, "motor %ld out of range 0..%d", motor,
                     self->stream.n_motors - 1);
        return NULL;
    }
    if (check_free(self) != 0) return NULL;
    cmp_stream_reset(&self->stream, (int)motor);
    Py_RETURN_NONE;
}

static PyObject *Stream_ready(StreamObject *self, PyObject *arg) {
    const long motor = PyLong_AsLong(arg);
    if (motor == -1 && PyErr_Occurred()) return NULL;
    if (motor < 0 || motor >= self->stream.n_motors) {
        PyErr_Format(PyExc_IndexError, "motor %ld out of range 0..%d", motor,
                     self->stream.n_motors - 1);
        return NULL;
    }
    if (check_free(self) != 0) return NULL;
    return PyBool_FromLong(cmp_stream_ready(&self->stream, (int)motor));
}

/* Borrow a C-contiguous 1- or 2-D buffer of one item type, naming the problem in errors:
 * TypeError when obj exports no buffer, ValueError for the dtype, shape or layout.
 * n < 0 takes any length. */
static int get_array(PyObject *obj, const char *name, char code, Py_ssize_t itemsize,
                     const char *dtype, int ndim, Py_ssize_t n, Py_ssize_t width, int writable,
                     Py_buffer *view) {
    const int flags = writable ? PyBUF_RECORDS : PyBUF_RECORDS_RO;
    if (PyObject_GetBuffer(obj, view, flags) != 0) {
        if (writable && PyObject_CheckBuffer(obj)) {
            PyErr_Clear();
            PyErr_Format(PyExc_ValueError, "%s: array is read-only", name);
            return -1;
        }
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "%s: expected a numpy %s array, got %.100s", name, dtype,
                     Py_TYPE(obj)->tp_name);
        return -1;
    }
    const char *f = view->format ? view->format : "B";
    if (*f == '<' || *f == '=' || *f == '@') f++;
    int ok_format = view->itemsize == itemsize && f[0] == code && f[1] == 0;
    if (!ok_format && code == 'i' && view->itemsize == 4 && (f[0] == 'l') && f[1] == 0)
        ok_format = 1; /* int32 may be exported as 'l' where long is 32 bits */
    if (!ok_format) {
        PyErr_Format(PyExc_ValueError, "%s: expected %s, got format '%s' (itemsize %zd)", name,
                     dtype, view->format ? view->format : "B", view->itemsize);
        goto fail;
    }
    if (view->ndim != ndim || (n >= 0 && view->shape[0] != n) ||
        (ndim == 2 && view->shape[1] != width)) {
        char want[48], got[48];
        if (ndim == 1)
            snprintf(want, sizeof want, "(%zd,)", n);
        else
            snprintf(want, sizeof want, "(%zd, %zd)", n, width);
        if (view->ndim == 1)
            snprintf(got, sizeof got, "(%zd,)", view->shape[0]);
        else if (view->ndim == 2)
            snprintf(got, sizeof got, "(%zd, %zd)", view->shape[0], view->shape[1]);
        else
            snprintf(got, sizeof got, "%d dimensions", view->ndim);
        PyErr_Format(PyExc_ValueError, "%s: expected shape %s%s, got %s", name, want,
                     ndim == 1 && n >= 0 ? " like motor" : "", got);
        goto fail;
    }
    if (!PyBuffer_IsContiguous(view, 'C')) {
        PyErr_Format(PyExc_ValueError,
                     "%s: array is not C-contiguous (numpy.ascontiguousarray fixes it)", name);
        goto fail;
    }
    return 0;
fail:
    PyBuffer_Release(view);
    return -1;
}

static PyObject *Stream_push_many(StreamObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 4) {
        PyErr_SetString(PyExc_TypeError, "push_many(motor, t, values, out)");
        return NULL;
    }
    if (check_free(self) != 0) return NULL;
    Py_buffer bm, bt, bv, bo;
    if (get_array(args[0], "motor", 'i', 4, "int32", 1, -1, 0, 0, &bm) != 0) return NULL;
    const Py_ssize_t n = bm.shape[0];
    if (get_array(args[1], "t", 'd', 8, "float64", 1, n, 0, 0, &bt) != 0) goto fail_m;
    if (get_array(args[2], "values", 'f', 4, "float32", 2, n, 5, 0, &bv) != 0) goto fail_t;
    if (get_array(args[3], "out", 'f', 4, "float32", 2, n, CMP_N_OUT, 1, &bo) != 0) goto fail_v;
    const int32_t *motor = bm.buf;
    for (Py_ssize_t i = 0; i < n; i++) {
        if (motor[i] < 0 || motor[i] >= self->stream.n_motors) {
            PyErr_Format(PyExc_IndexError, "motor[%zd] = %d out of range 0..%d; nothing pushed",
                         i, (int)motor[i], self->stream.n_motors - 1);
            goto fail_o;
        }
    }
    if (check_free(self) != 0) goto fail_o; /* getting a buffer may have run Python code */
    cmp_status st;
    self->busy = 1;
    Py_BEGIN_ALLOW_THREADS
    st = cmp_stream_push_many(&self->stream, (size_t)n, motor, bt.buf, bv.buf, bo.buf);
    Py_END_ALLOW_THREADS
    self->busy = 0;
    PyBuffer_Release(&bo);
    PyBuffer_Release(&bv);
    PyBuffer_Release(&bt);
    PyBuffer_Release(&bm);
    if (st != CMP_OK) return cmp_status_error(st, "push_many");
    Py_RETURN_NONE;
fail_o:
    PyBuffer_Release(&bo);
fail_v:
    PyBuffer_Release(&bv);
fail_t:
    PyBuffer_Release(&bt);
fail_m:
    PyBuffer_Release(&bm);
    return NULL;
}

static PyObject *Stream_get_n_motors(StreamObject *self, void *closure) {
    (void)closure;
    return PyLong_FromLong(self->stream.n_motors);
}
static PyObject *Stream_get_input_filter(StreamObject *self, void *closure) {
    (void)closure;
    return PyLong_FromLong(self->stream.filter);
}
static PyObject *Stream_get_max_gap(StreamObject *self, void *closure) {
    (void)closure;
    return PyFloat_FromDouble(self->stream.max_gap_s);
}
static PyObject *Stream_get_closed_loop(StreamObject *self, void *closure) {
    (void)closure;
    return PyLong_FromUnsignedLong(self->stream.closed_loop);
}
static PyObject *Stream_get_anchor_period(StreamObject *self, void *closure) {
    (void)closure;
    return PyLong_FromLong(self->stream.anchor_period);
}
static PyObject *Stream_get_anchor_throttle(StreamObject *self, void *closure) {
    (void)closure;
    return PyFloat_FromDouble(self->stream.anchor_throttle);
}
static PyObject *Stream_get_busy(StreamObject *self, void *closure) {
    (void)closure;
    return PyBool_FromLong(self->busy);
}

static PyMethodDef Stream_methods[] = {
    {"push", (PyCFunction)(void (*)(void))Stream_push, METH_FASTCALL,
     "push(motor, t, throttle, rpm, voltage, current, temperature) -> (rpm, V, A, degC) "
     "predicted for this reading, NaN while there is no prediction (warming up, restarted)."},
    {"push_many", (PyCFunction)(void (*)(void))Stream_push_many, METH_FASTCALL,
     "push_many(motor, t, values, out): n pushes in order; motor int32 (n,), t float64 (n,), "
     "values float32 (n, 5) throttle, rpm, voltage, current, temperature; out float32 (n, 4) "
     "is filled. All C-contiguous. Motor indices are checked before anything is pushed. "
     "Runs without the GIL; other calls on this Stream meanwhile raise RuntimeError."},
    {"reset", (PyCFunction)(void (*)(void))Stream_reset, METH_FASTCALL,
     "reset(motor=-1): forget one motor's history, or all."},
    {"ready", (PyCFunction)Stream_ready, METH_O, "ready(motor): will the next push predict?"},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Stream_getset[] = {
    {"n_motors", (getter)Stream_get_n_motors, NULL, "number of motors", NULL},
    {"input_filter", (getter)Stream_get_input_filter, NULL, "moving-average length", NULL},
    {"max_gap_s", (getter)Stream_get_max_gap, NULL, "a longer gap restarts a motor", NULL},
    {"closed_loop", (getter)Stream_get_closed_loop, NULL,
     "free-run bitmask: 1 rpm, 2 voltage, 4 current, 8 temperature (0 = one-step)", NULL},
    {"anchor_period", (getter)Stream_get_anchor_period, NULL,
     "re-anchor the free run every this many samples (0 = never)", NULL},
    {"anchor_throttle", (getter)Stream_get_anchor_throttle, NULL,
     "below this filtered throttle the history holds measurements", NULL},
    {"busy", (getter)Stream_get_busy, NULL,
     "True while push_many runs (without the GIL) in some thread", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject StreamType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "companion._rnn.Stream",
    .tp_basicsize = sizeof(StreamObject),
    .tp_dealloc = (destructor)Stream_dealloc,
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "Per-motor streaming prediction; made by Kernel.stream().",
    .tp_methods = Stream_methods,
    .tp_getset = Stream_getset,
};

/* ------------------------------------------------------------------ module */

static PyObject *mod_isa_available(PyObject *mod, PyObject *arg) {
    (void)mod;
    const long isa = PyLong_AsLong(arg);
    if (isa == -1 && PyErr_Occurred()) return NULL;
    return PyBool_FromLong(isa >= 0 && isa <= CMP_ISA_AVX512 && cmp_isa_available((cmp_isa)isa));
}

static PyObject *mod_build_info(PyObject *mod, PyObject *noargs) {
    (void)mod;
    (void)noargs;
    return Py_BuildValue("{s:s,s:s,s:O}", "compiler",
#ifdef __VERSION__
                         __VERSION__,
#else
                         "unknown",
#endif
                         "flags", CMP_BUILD_FLAGS, "native", CMP_NATIVE ? Py_True : Py_False);
}

static PyMethodDef module_methods[] = {
    {"isa_available", mod_isa_available, METH_O, "isa_available(isa: int) -> bool"},
    {"build_info", mod_build_info, METH_NOARGS, "compiler, flags and native build of the kernels"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module_def = {
    PyModuleDef_HEAD_INIT, "companion._rnn",
    "Compiled prediction kernels of companion (see cext/cmp_rnn.h).", -1, module_methods,
    NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC PyInit__rnn(void) {
    if (PyType_Ready(&KernelType) < 0 || PyType_Ready(&StreamType) < 0) return NULL;
    PyObject *m = PyModule_Create(&module_def);
    if (!m) return NULL;
    Py_INCREF(&KernelType);
    Py_INCREF(&StreamType);
    if (PyModule_AddObject(m, "Kernel", (PyObject *)&KernelType) < 0 ||
        PyModule_AddObject(m, "Stream", (PyObject *)&StreamType) < 0 ||
        PyModule_AddIntConstant(m, "ARCH_RNN", CMP_ARCH_RNN) < 0 ||
        PyModule_AddIntConstant(m, "ARCH_LSTM", CMP_ARCH_LSTM) < 0 ||
        PyModule_AddIntConstant(m, "ARCH_NN", CMP_ARCH_NN) < 0 ||
        PyModule_AddIntConstant(m, "ACT_LINEAR", CMP_ACT_LINEAR) < 0 ||
        PyModule_AddIntConstant(m, "ACT_SELU", CMP_ACT_SELU) < 0 ||
        PyModule_AddIntConstant(m, "ISA_AUTO", CMP_ISA_AUTO) < 0 ||
        PyModule_AddIntConstant(m, "ISA_BASELINE", CMP_ISA_BASELINE) < 0 ||
        PyModule_AddIntConstant(m, "ISA_AVX2", CMP_ISA_AVX2) < 0 ||
        PyModule_AddIntConstant(m, "ISA_AVX512", CMP_ISA_AVX512) < 0 ||
        cmp_engine_module_add(m) < 0 || cmp_dronecan_module_add(m) < 0 ||
        cmp_canio_module_add(m) < 0 || cmp_intake_module_add(m) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
