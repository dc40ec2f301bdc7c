/* Arrays handed to the compiled kernels (_rodkernel.c, _dynkernel.c, _camkernel.c) through the buffer protocol:
   checked for layout, element format and size, refused with a ValueError that names the argument. And the one
   portability spelling the kernels share. */
#ifndef BRONCHOCONSOLE_BUFFERS_H
#define BRONCHOCONSOLE_BUFFERS_H
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <string.h>

#if defined(_MSC_VER) && !defined(__cplusplus) /* MSVC's C before /std:c11 spells it so */
#define restrict __restrict
#endif

typedef struct {
    Py_buffer b;
    int held; /* released by the caller when set */
} Buf;

/* A C-contiguous buffer of n elements of struct format fmt ("d", "f", "i", "b"; n < 0: any count) */
static int take(PyObject *o, Buf *x, Py_ssize_t n, const char *fmt, int writable, const char *name) {
    if (PyObject_GetBuffer(o, &x->b, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0)) < 0)
        return 0;
    x->held = 1;
    const char *f = x->b.format ? x->b.format : "B";
    if (f[0] == '<' || f[0] == '=' || f[0] == '@') f++;
    if (strcmp(f, fmt) != 0 || (n >= 0 && x->b.len != n * x->b.itemsize)) {
        PyErr_Format(PyExc_ValueError, "%s: expected %zd values of format '%s'", name, n, fmt);
        return 0;
    }
    return 1;
}

#endif
