/* The CPython binding of cmp_can.h's dronecan part (to be written). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include "cmp_can.h"
#include "module_shared.h"

int cmp_dronecan_module_add(PyObject *m) {
    (void)m;
    return 0;
}
