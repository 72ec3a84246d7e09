/* module_shared.h - what the binding's C files share (not part of any API). */
#ifndef CMP_MODULE_SHARED_H
#define CMP_MODULE_SHARED_H

#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "cmp_rnn.h"

typedef struct {
    PyObject_HEAD
    cmp_model model;
    float *arena;
    float *work;
} KernelObject;

extern PyTypeObject KernelType;

void *cmp_aligned_new(size_t bytes);
PyObject *cmp_status_error(cmp_status st, const char *what);
/* engine_module.c: adds Engine and the engine's vocabularies to the module (0, or -1 with an
 * exception set) */
int cmp_engine_module_add(PyObject *module);
/* cmp_can.h's bindings: the telemetry decoder (dronecan_module.c), the transports
 * (canio_module.c) and the live intake (intake_module.c). */
int cmp_dronecan_module_add(PyObject *module);
int cmp_canio_module_add(PyObject *module);
int cmp_intake_module_add(PyObject *module);

/* engine_module.c: an Engine object's engine and the lock every use of it holds (0, or -1 with
 * TypeError set if obj is not an Engine). The intake keeps a reference to the object. */
#include <pthread.h>

#include "cmp_engine.h"
int cmp_engine_borrow(PyObject *obj, cmp_engine **engine, pthread_mutex_t **lock);

#endif
