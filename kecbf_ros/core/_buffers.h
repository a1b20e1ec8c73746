/* The Python glue the compiled loops share (kecbf_ros/core/_loops.c and
 * sim_bridge/_fci_loops.c): arguments taken as aligned, C-contiguous float64 buffers of the
 * right length, or None where optional. Anything else is a TypeError naming the argument:
 * a caller's bug, which the filter never takes for a numerical failure. Include after
 * Python.h. */
#ifndef KECBF_BUFFERS_H
#define KECBF_BUFFERS_H

#include <stdint.h>
#include <string.h>

#define MAX_JOINTS 32

typedef struct {
    Py_buffer view;
    int held;
} Arg;

/* obj as float64 numbers (any count where length < 0): the count, held until release; or
 * -1 with the error, nothing held */
static Py_ssize_t get_numbers(PyObject *obj, Py_ssize_t length, int writable, Arg *arg,
                              const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    arg->held = 0;
    if (PyObject_GetBuffer(obj, &arg->view, flags) == 0) {
        /* numpy says "=d", not "d", for an unaligned array */
        if (strcmp(arg->view.format ? arg->view.format : "B", "d") == 0 &&
            ((uintptr_t)arg->view.buf % sizeof(double)) == 0 &&
            (length < 0 || arg->view.len == length * (Py_ssize_t)sizeof(double))) {
            arg->held = 1;
            return arg->view.len / (Py_ssize_t)sizeof(double);
        }
        PyBuffer_Release(&arg->view);
    }
    PyErr_Clear();
    if (length < 0)
        PyErr_Format(PyExc_TypeError, "%s must be aligned, contiguous%s float64 numbers", name,
                     writable ? ", writable" : "");
    else
        PyErr_Format(PyExc_TypeError, "%s must be %zd aligned, contiguous%s float64 numbers",
                     name, length, writable ? ", writable" : "");
    return -1;
}

/* get_numbers of exactly `length`, or nothing held where optional and obj is None:
 * 0, or -1 with the error */
static int get_vector(PyObject *obj, Py_ssize_t length, int writable, int optional, Arg *arg,
                      const char *name) {
    arg->held = 0;
    if (optional && obj == Py_None) return 0;
    return get_numbers(obj, length, writable, arg, name) < 0 ? -1 : 0;
}

static void release(Arg *args, int count) {
    for (int i = 0; i < count; i++)
        if (args[i].held) PyBuffer_Release(&args[i].view);
}

static const double *data(const Arg *a) {
    return a->held ? (const double *)a->view.buf : NULL;
}

static Py_ssize_t joints_of(PyObject *b) {
    Py_ssize_t n = PyObject_Length(b);
    if (n < 0) return -1;
    if (n < 1 || n > MAX_JOINTS) {
        PyErr_Format(PyExc_TypeError, "1 to %d joints; got %zd", MAX_JOINTS, n);
        return -1;
    }
    return n;
}

#endif
