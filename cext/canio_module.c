/* canio_module.c - the CPython face of cmp_can.h's transports (cmp_canio.c).
 *
 * socketcan_setup(fd): SO_TIMESTAMPNS, SO_RXQ_OVFL and the receive buffer on a CAN_RAW socket;
 *   OSError from the errno.
 * socketcan_read(fd, frames_out, drops_out=None) -> n: the frames waiting (at most
 *   SOCKETCAN_BATCH, and at most what frames_out holds) as cmp_can_frame records
 *   (companion/io/dronecan/frame_array.py FRAME_DTYPE) at the start of frames_out, the GIL
 *   released around recvmmsg; 0 if none; OSError from the errno (ENETDOWN: the interface went
 *   down). drops_out, a writable uint32 buffer of one item, receives the kernel's count of
 *   frames lost to a full receive buffer (SO_RXQ_OVFL), when a frame read carried it.
 * ScdParser(): the socketcand rawmode parser. feed(data, frames_out) -> n parses a bytes-like
 *   chunk of the stream into frames_out (n <= len(frames_out); frames beyond are counted in
 *   counts()["lost"]; len(data) // SCD_MIN_MSG + 1 records always suffice). counts() -> dict.
 * companion/io/dronecan/c_transport.py opens the sockets. */
#include "module_shared.h" /* Python.h first */

#include <errno.h>
#include <stdint.h>
#include <string.h>

#include "cmp_can.h"

/* 1 if a buffer's item is a single byte code (a byte-order prefix allowed) */
static int is_bytes_format(const Py_buffer *view) {
    const char *f = view->format ? view->format : "B";
    if (*f == '<' || *f == '=' || *f == '@' || *f == '>' || *f == '!') f++;
    return (f[0] == 'B' || f[0] == 'b' || f[0] == 'c') && !f[1];
}

/* a writable C-contiguous buffer of whole cmp_can_frame records: records of that size (a
 * FRAME_DTYPE array) or raw bytes */
static int get_frames(PyObject *obj, const char *fn, Py_buffer *view) {
    const int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE;
    if (PyObject_GetBuffer(obj, view, flags) < 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError,
                     "%s: frames_out must be a C-contiguous writable buffer (a FRAME_DTYPE "
                     "array)", fn);
        return -1;
    }
    if (view->itemsize != (Py_ssize_t)sizeof(cmp_can_frame) && !is_bytes_format(view)) {
        PyErr_Format(PyExc_TypeError,
                     "%s: frames_out must hold %zu-byte frame records, not items of format "
                     "'%s'", fn, sizeof(cmp_can_frame), view->format ? view->format : "B");
        PyBuffer_Release(view);
        return -1;
    }
    if (view->len % (Py_ssize_t)sizeof(cmp_can_frame) != 0) {
        PyErr_Format(PyExc_ValueError, "%s: frames_out holds %zd bytes, not whole records of %zu",
                     fn, view->len, sizeof(cmp_can_frame));
        PyBuffer_Release(view);
        return -1;
    }
    return 0;
}

static int fd_of(PyObject *obj, const char *fn, int *fd) {
    const long v = PyLong_AsLong(obj);
    if (v == -1 && PyErr_Occurred()) return -1;
    if (v < 0 || v > INT32_MAX) {
        PyErr_Format(PyExc_ValueError, "%s: %ld is not a file descriptor", fn, v);
        return -1;
    }
    *fd = (int)v;
    return 0;
}

static PyObject *errno_error(int negative_errno) {
    errno = -negative_errno;
    return PyErr_SetFromErrno(PyExc_OSError);
}

static PyObject *canio_socketcan_setup(PyObject *mod, PyObject *arg) {
    (void)mod;
    int fd;
    if (fd_of(arg, "socketcan_setup", &fd) < 0) return NULL;
    const int rc = cmp_socketcan_setup(fd);
    if (rc < 0) return errno_error(rc);
    Py_RETURN_NONE;
}

static PyObject *canio_socketcan_read(PyObject *mod, PyObject *const *args, Py_ssize_t nargs) {
    (void)mod;
    if (nargs < 2 || nargs > 3) {
        PyErr_SetString(PyExc_TypeError, "socketcan_read(fd, frames_out, drops_out=None)");
        return NULL;
    }
    int fd;
    if (fd_of(args[0], "socketcan_read", &fd) < 0) return NULL;
    Py_buffer frames, drops;
    const int with_drops = nargs == 3 && args[2] != Py_None;
    if (get_frames(args[1], "socketcan_read", &frames) < 0) return NULL;
    if (with_drops) {
        if (PyObject_GetBuffer(args[2], &drops, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT |
                                                    PyBUF_WRITABLE) < 0) {
            PyBuffer_Release(&frames);
            PyErr_Clear();
            PyErr_SetString(PyExc_TypeError, "socketcan_read: drops_out must be a writable "
                                             "buffer of one uint32");
            return NULL;
        }
        const char *f = drops.format ? drops.format : "B";
        if (*f == '<' || *f == '=' || *f == '@') f++;
        if (drops.itemsize != 4 || !(f[0] == 'I' || f[0] == 'L') || f[1] || drops.len < 4) {
            PyErr_Format(PyExc_TypeError, "socketcan_read: drops_out must hold a uint32, not "
                         "items of format '%s'", drops.format ? drops.format : "B");
            PyBuffer_Release(&frames);
            PyBuffer_Release(&drops);
            return NULL;
        }
    }
    const Py_ssize_t cap = frames.len / (Py_ssize_t)sizeof(cmp_can_frame);
    const int max = cap > CMP_SOCKETCAN_BATCH ? CMP_SOCKETCAN_BATCH : (int)cap;
    uint32_t dropped = with_drops ? *(uint32_t *)drops.buf : 0;
    int rc;
    Py_BEGIN_ALLOW_THREADS;
    rc = cmp_socketcan_read_drops(fd, frames.buf, max, &dropped);
    Py_END_ALLOW_THREADS;
    if (with_drops) {
        *(uint32_t *)drops.buf = dropped;
        PyBuffer_Release(&drops);
    }
    PyBuffer_Release(&frames);
    if (rc < 0) return errno_error(rc);
    return PyLong_FromLong(rc);
}

/* ---- ScdParser ------------------------------------------------------------------------------ */

typedef struct {
    PyObject_HEAD
    cmp_scd_parser parser;
} ScdParserObject;

static PyObject *ScdParser_new(PyTypeObject *type, PyObject *args, PyObject *kwds) {
    if (PyTuple_GET_SIZE(args) != 0 || (kwds && PyDict_GET_SIZE(kwds) != 0)) {
        PyErr_SetString(PyExc_TypeError, "ScdParser() takes no arguments");
        return NULL;
    }
    ScdParserObject *self = (ScdParserObject *)type->tp_alloc(type, 0);
    if (self) cmp_scd_init(&self->parser);
    return (PyObject *)self;
}

static PyObject *ScdParser_feed(ScdParserObject *self, PyObject *const *args, Py_ssize_t nargs) {
    if (nargs != 2) {
        PyErr_SetString(PyExc_TypeError, "feed(data, frames_out)");
        return NULL;
    }
    Py_buffer data, frames;
    if (PyObject_GetBuffer(args[0], &data, PyBUF_C_CONTIGUOUS) < 0) {
        PyErr_Clear();
        PyErr_SetString(PyExc_TypeError, "feed: data must be a bytes-like object");
        return NULL;
    }
    if (get_frames(args[1], "feed", &frames) < 0) {
        PyBuffer_Release(&data);
        return NULL;
    }
    /* the GIL stays held: a feed is microseconds, and it keeps two threads off one parser */
    const size_t n = cmp_scd_feed(&self->parser, data.buf, (size_t)data.len, frames.buf,
                                  (size_t)frames.len / sizeof(cmp_can_frame));
    PyBuffer_Release(&data);
    PyBuffer_Release(&frames);
    return PyLong_FromSize_t(n);
}

static PyObject *ScdParser_counts(ScdParserObject *self, PyObject *unused) {
    (void)unused;
    const cmp_scd_parser *p = &self->parser;
    return Py_BuildValue("{s:K,s:K,s:K,s:K,s:K,s:n}", "frames", (unsigned long long)p->frames,
                         "bad", (unsigned long long)p->bad, "other",
                         (unsigned long long)p->other, "overflow",
                         (unsigned long long)p->overflow, "lost", (unsigned long long)p->lost,
                         "held", (Py_ssize_t)p->len);
}

static PyMethodDef ScdParser_methods[] = {
    {"feed", (PyCFunction)(void (*)(void))ScdParser_feed, METH_FASTCALL,
     "feed(data, frames_out) -> n: parse a chunk of the stream into frame records."},
    {"counts", (PyCFunction)ScdParser_counts, METH_NOARGS,
     "counts() -> {frames, bad, other, overflow, lost, held}"},
    {NULL, NULL, 0, NULL},
};

static PyTypeObject ScdParserType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "companion._rnn.ScdParser",
    .tp_basicsize = sizeof(ScdParserObject),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "socketcand rawmode parser (cext/cmp_can.h; companion.io.dronecan.c_transport).",
    .tp_methods = ScdParser_methods,
    .tp_new = ScdParser_new,
};

static PyMethodDef canio_functions[] = {
    {"socketcan_setup", canio_socketcan_setup, METH_O,
     "socketcan_setup(fd): receive stamps, drop count and buffer on a CAN_RAW socket."},
    {"socketcan_read", (PyCFunction)(void (*)(void))canio_socketcan_read, METH_FASTCALL,
     "socketcan_read(fd, frames_out, drops_out=None) -> n: the frames waiting, non-blocking."},
    {NULL, NULL, 0, NULL},
};

int cmp_canio_module_add(PyObject *m) {
    if (PyType_Ready(&ScdParserType) < 0) return -1;
    Py_INCREF(&ScdParserType);
    if (PyModule_AddObject(m, "ScdParser", (PyObject *)&ScdParserType) < 0) {
        Py_DECREF(&ScdParserType);
        return -1;
    }
    if (PyModule_AddFunctions(m, canio_functions) < 0) return -1;
    if (PyModule_AddIntConstant(m, "SOCKETCAN_BATCH", CMP_SOCKETCAN_BATCH) < 0 ||
        PyModule_AddIntConstant(m, "SOCKETCAN_RCVBUF", CMP_SOCKETCAN_RCVBUF) < 0 ||
        PyModule_AddIntConstant(m, "SCD_BUF", CMP_SCD_BUF) < 0 ||
        PyModule_AddIntConstant(m, "SCD_MIN_MSG", CMP_SCD_MIN_MSG) < 0 ||
        PyModule_AddIntConstant(m, "CAN_FRAME_SIZE", (long)sizeof(cmp_can_frame)) < 0)
        return -1;
    return 0;
}
