/* The arguments of the Python functions of the package's C extensions (envs/_step.c,
 * agents/_presolve.c): their number, and vectors (a 1-D buffer of float64, such as a numpy
 * array, strided or not). */
#ifndef FBMPC_PYARGS_H
#define FBMPC_PYARGS_H

#include <Python.h>
#include <stdint.h>

/* 0 if a function `name` got n arguments, else -1 with a TypeError. */
static inline int fbmpc_check_nargs(const char *name, Py_ssize_t nargs, Py_ssize_t n) {
    if (nargs == n) return 0;
    PyErr_Format(PyExc_TypeError, "%s takes %zd arguments, got %zd", name, n, nargs);
    return -1;
}

/* The struct address an int `obj` holds: non-NULL, or NULL with an error (a ValueError naming
 * `what` for address 0, which no set-up call gives). */
static inline void *fbmpc_address(PyObject *obj, const char *what) {
    void *address = PyLong_AsVoidPtr(obj);
    if (address == NULL && !PyErr_Occurred())
        PyErr_Format(PyExc_ValueError, "%s must be the address of a set-up struct, got 0", what);
    return address;
}

/* Acquire the buffer of `obj` as n float64 in native byte order, element k at byte offset
 * k * view->strides[0] from view->buf: 0, or -1 with a TypeError naming `what` (nothing held).
 * A 0 is to be followed by PyBuffer_Release(view). */
static inline int fbmpc_float64_vector(PyObject *obj, int64_t n, const char *what,
                                       Py_buffer *view) {
    if (PyObject_GetBuffer(obj, view, PyBUF_RECORDS_RO) != 0) {
        if (!PyErr_ExceptionMatches(PyExc_TypeError)) return -1;
        PyErr_Clear();  /* a list, a float, ...: say what was expected, not "bytes-like" */
        PyErr_Format(PyExc_TypeError, "%s must be %lld float64 values (a 1-D numpy array), got %s",
                     what, (long long)n, Py_TYPE(obj)->tp_name);
        return -1;
    }
    const char *f = view->format == NULL ? "B" : view->format;
    const int native = f[0] == 'd' || ((f[0] == '@' || f[0] == '=') && f[1] == 'd')
                       || (PY_LITTLE_ENDIAN && f[0] == '<' && f[1] == 'd');
    if (view->ndim != 1 || view->shape[0] != n || view->itemsize != 8 || !native) {
        PyBuffer_Release(view);
        PyErr_Format(PyExc_TypeError, "%s must be %lld float64 values", what, (long long)n);
        return -1;
    }
    return 0;
}

#endif
