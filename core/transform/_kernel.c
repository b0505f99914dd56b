/* haarvol.transform._kernel: the fused lossless Haar cycle (see _kernel_body.h).
 * Python side: haarvol.transform.haar, which checks shapes and dtypes and keeps the numpy
 * reference implementation that this kernel is tested against. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define AT uint8_t
#define DT int16_t
#define UT uint16_t
#define SFX _u8
#include "_kernel_body.h"
#undef AT
#undef DT
#undef UT
#undef SFX

#define AT int8_t
#define DT int16_t
#define UT uint16_t
#define SFX _i8
#include "_kernel_body.h"
#undef AT
#undef DT
#undef UT
#undef SFX

#define AT uint16_t
#define DT int32_t
#define UT uint32_t
#define SFX _u16
#include "_kernel_body.h"
#undef AT
#undef DT
#undef UT
#undef SFX

#define AT int16_t
#define DT int32_t
#define UT uint32_t
#define SFX _i16
#include "_kernel_body.h"
#undef AT
#undef DT
#undef UT
#undef SFX

#define AT uint32_t
#define DT int64_t
#define UT uint64_t
#define SFX _u32
#include "_kernel_body.h"
#undef AT
#undef DT
#undef UT
#undef SFX

#define AT int32_t
#define DT int64_t
#define UT uint64_t
#define SFX _i32
#include "_kernel_body.h"
#undef AT
#undef DT
#undef UT
#undef SFX

#define AT int64_t
#define DT int64_t
#define UT uint64_t
#define SFX _i64
#include "_kernel_body.h"
#undef AT
#undef DT
#undef UT
#undef SFX

/* The narrowed pairs (plan.coefficient_dtypes' span): details of values known to lie in a
 * narrow interval keep the input's width; the lifting wraps in UT, so it inverts exactly
 * even for a value outside that interval. */
#define AT uint16_t
#define DT int16_t
#define UT uint16_t
#define SFX _u16n
#include "_kernel_body.h"
#undef AT
#undef DT
#undef UT
#undef SFX

#define AT int16_t
#define DT int16_t
#define UT uint16_t
#define SFX _i16n
#include "_kernel_body.h"
#undef AT
#undef DT
#undef UT
#undef SFX

#define AT uint32_t
#define DT int32_t
#define UT uint32_t
#define SFX _u32n
#include "_kernel_body.h"
#undef AT
#undef DT
#undef UT
#undef SFX

#define AT int32_t
#define DT int32_t
#define UT uint32_t
#define SFX _i32n
#include "_kernel_body.h"
#undef AT
#undef DT
#undef UT
#undef SFX

typedef int (*forward_fn)(const size_t[4], const void *, void *, void *const[7]);
typedef int (*inverse_fn)(const size_t[4], const void *, const void *const[7], void *);

/* Indexed by the type code of haar._KERNEL_CODES. */
static const struct {
    forward_fn forward;
    inverse_fn inverse;
    size_t approx_size, detail_size;
} KERNELS[] = {
    {(forward_fn)forward_u8, (inverse_fn)inverse_u8, 1, 2},
    {(forward_fn)forward_i8, (inverse_fn)inverse_i8, 1, 2},
    {(forward_fn)forward_u16, (inverse_fn)inverse_u16, 2, 4},
    {(forward_fn)forward_i16, (inverse_fn)inverse_i16, 2, 4},
    {(forward_fn)forward_u32, (inverse_fn)inverse_u32, 4, 8},
    {(forward_fn)forward_i32, (inverse_fn)inverse_i32, 4, 8},
    {(forward_fn)forward_i64, (inverse_fn)inverse_i64, 8, 8},
    {(forward_fn)forward_u16n, (inverse_fn)inverse_u16n, 2, 2},
    {(forward_fn)forward_i16n, (inverse_fn)inverse_i16n, 2, 2},
    {(forward_fn)forward_u32n, (inverse_fn)inverse_u32n, 4, 4},
    {(forward_fn)forward_i32n, (inverse_fn)inverse_i32n, 4, 4},
};
#define N_KERNELS (sizeof(KERNELS) / sizeof(KERNELS[0]))

/* Expected element counts of the approximation and the seven bands of a cycle. */
static void band_sizes(const size_t d[4], size_t *approx, size_t bands[7])
{
    const size_t lo[3] = {(d[0] + 1) / 2, (d[1] + 1) / 2, (d[2] + 1) / 2};
    const size_t hi[3] = {d[0] / 2, d[1] / 2, d[2] / 2};
    *approx = lo[0] * lo[1] * lo[2] * d[3];
    for (int b = 1; b < 8; b++)
        bands[b - 1] = ((b & 4) ? hi[0] : lo[0]) * ((b & 2) ? hi[1] : lo[1]) * ((b & 1) ? hi[2] : lo[2]) * d[3];
}

static int get_bands(PyObject *seq, Py_buffer views[7], int writable, const size_t expected[7], size_t itemsize)
{
    if (!PyTuple_Check(seq) || PyTuple_GET_SIZE(seq) != 7) {
        PyErr_SetString(PyExc_ValueError, "expected a tuple of 7 detail buffers");
        return -1;
    }
    for (int i = 0; i < 7; i++) {
        int flags = PyBUF_C_CONTIGUOUS | (writable ? PyBUF_WRITABLE : 0);
        if (PyObject_GetBuffer(PyTuple_GET_ITEM(seq, i), &views[i], flags) < 0) {
            while (--i >= 0)
                PyBuffer_Release(&views[i]);
            return -1;
        }
        if ((size_t)views[i].len != expected[i] * itemsize) {
            PyErr_Format(PyExc_ValueError, "detail buffer %d has %zd bytes, expected %zu", i, views[i].len,
                         expected[i] * itemsize);
            for (; i >= 0; i--)
                PyBuffer_Release(&views[i]);
            return -1;
        }
    }
    return 0;
}

static PyObject *forward_cycle(PyObject *self, PyObject *args)
{
    int code;
    size_t dims[4], n_approx, n_bands[7];
    Py_ssize_t z, y, x, c;
    Py_buffer src, approx, views[7];
    PyObject *bands;
    (void)self;
    if (!PyArg_ParseTuple(args, "i(nnnn)y*w*O", &code, &z, &y, &x, &c, &src, &approx, &bands))
        return NULL;
    if (code < 0 || (size_t)code >= N_KERNELS || z < 1 || y < 1 || x < 1 || c < 1) {
        PyErr_SetString(PyExc_ValueError, "invalid kernel code or shape");
        goto fail_plain;
    }
    dims[0] = (size_t)z; dims[1] = (size_t)y; dims[2] = (size_t)x; dims[3] = (size_t)c;
    band_sizes(dims, &n_approx, n_bands);
    if ((size_t)src.len != dims[0] * dims[1] * dims[2] * dims[3] * KERNELS[code].approx_size ||
        (size_t)approx.len != n_approx * KERNELS[code].approx_size) {
        PyErr_SetString(PyExc_ValueError, "source or approximation buffer has the wrong size");
        goto fail_plain;
    }
    if (get_bands(bands, views, 1, n_bands, KERNELS[code].detail_size) < 0)
        goto fail_plain;
    {
        void *det[7];
        int rc;
        for (int i = 0; i < 7; i++)
            det[i] = views[i].buf;
        Py_BEGIN_ALLOW_THREADS
        rc = KERNELS[code].forward(dims, src.buf, approx.buf, det);
        Py_END_ALLOW_THREADS
        for (int i = 0; i < 7; i++)
            PyBuffer_Release(&views[i]);
        PyBuffer_Release(&src);
        PyBuffer_Release(&approx);
        if (rc < 0)
            return PyErr_NoMemory();
    }
    Py_RETURN_NONE;
fail_plain:
    PyBuffer_Release(&src);
    PyBuffer_Release(&approx);
    return NULL;
}

static PyObject *inverse_cycle(PyObject *self, PyObject *args)
{
    int code;
    size_t dims[4], n_approx, n_bands[7];
    Py_ssize_t z, y, x, c;
    Py_buffer approx, dst, views[7];
    PyObject *bands;
    (void)self;
    if (!PyArg_ParseTuple(args, "i(nnnn)y*Ow*", &code, &z, &y, &x, &c, &approx, &bands, &dst))
        return NULL;
    if (code < 0 || (size_t)code >= N_KERNELS || z < 1 || y < 1 || x < 1 || c < 1) {
        PyErr_SetString(PyExc_ValueError, "invalid kernel code or shape");
        goto fail_plain;
    }
    dims[0] = (size_t)z; dims[1] = (size_t)y; dims[2] = (size_t)x; dims[3] = (size_t)c;
    band_sizes(dims, &n_approx, n_bands);
    if ((size_t)dst.len != dims[0] * dims[1] * dims[2] * dims[3] * KERNELS[code].approx_size ||
        (size_t)approx.len != n_approx * KERNELS[code].approx_size) {
        PyErr_SetString(PyExc_ValueError, "output or approximation buffer has the wrong size");
        goto fail_plain;
    }
    if (get_bands(bands, views, 0, n_bands, KERNELS[code].detail_size) < 0)
        goto fail_plain;
    {
        const void *det[7];
        int rc;
        for (int i = 0; i < 7; i++)
            det[i] = views[i].buf;
        Py_BEGIN_ALLOW_THREADS
        rc = KERNELS[code].inverse(dims, approx.buf, det, dst.buf);
        Py_END_ALLOW_THREADS
        for (int i = 0; i < 7; i++)
            PyBuffer_Release(&views[i]);
        PyBuffer_Release(&approx);
        PyBuffer_Release(&dst);
        if (rc < 0)
            return PyErr_NoMemory();
    }
    Py_RETURN_NONE;
fail_plain:
    PyBuffer_Release(&approx);
    PyBuffer_Release(&dst);
    return NULL;
}

/* The inverse of the store's zigzag map of detail coefficients, in place on unsigned
 * values of `width` bytes: u -> (u >> 1) ^ -(u & 1), the two's complement bits of the
 * signed detail (haarvol.codecs.base.unzigzag is the numpy reference). */
#define UNZIGZAG(T)                                                                  \
    do {                                                                             \
        T *v = (T *)buf.buf;                                                         \
        for (size_t i = 0; i < n; i++)                                               \
            v[i] = (T)((v[i] >> 1) ^ (T)(0 - (v[i] & 1)));                           \
    } while (0)

static PyObject *unzigzag(PyObject *self, PyObject *args)
{
    Py_buffer buf;
    int width;
    (void)self;
    if (!PyArg_ParseTuple(args, "w*i", &buf, &width))
        return NULL;
    if ((width != 1 && width != 2 && width != 4 && width != 8) || buf.len % width) {
        PyErr_Format(PyExc_ValueError, "unzigzag: %zd bytes are not whole values of 1, 2, 4 or 8 bytes (width %d)",
                     buf.len, width);
        PyBuffer_Release(&buf);
        return NULL;
    }
    {
        const size_t n = (size_t)buf.len / (size_t)width;
        Py_BEGIN_ALLOW_THREADS
        switch (width) {
        case 1: UNZIGZAG(uint8_t); break;
        case 2: UNZIGZAG(uint16_t); break;
        case 4: UNZIGZAG(uint32_t); break;
        default: UNZIGZAG(uint64_t); break;
        }
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&buf);
    Py_RETURN_NONE;
}
#undef UNZIGZAG

/* The store's zigzag map of signed detail coefficients of `width_in` bytes into unsigned
 * values of `width_out` bytes, from one C-contiguous buffer into another: s -> (s << 1) ^
 * (s >> (bits - 1)), truncated to `width_out` bytes as numpy's unsafe cast truncates (exact
 * for narrowed details, whose values fit the narrower width; haarvol.codecs.base.zigzag
 * then astype is the numpy reference). One pass where numpy takes four. */
#define ZIGZAG(TI, TU, TO)                                                             \
    do {                                                                             \
        const TI *s = (const TI *)src.buf;                                           \
        TO *d = (TO *)dst.buf;                                                       \
        for (size_t i = 0; i < n; i++)                                               \
            d[i] = (TO)(TU)((TU)((TU)s[i] << 1) ^ (TU)(s[i] >> (sizeof(TI) * 8 - 1)));  \
    } while (0)
#define ZIGZAG_TO(TI, TU)                                                              \
    do {                                                                             \
        switch (width_out) {                                                         \
        case 1: ZIGZAG(TI, TU, uint8_t); break;                                      \
        case 2: ZIGZAG(TI, TU, uint16_t); break;                                     \
        case 4: ZIGZAG(TI, TU, uint32_t); break;                                     \
        default: ZIGZAG(TI, TU, uint64_t); break;                                    \
        }                                                                            \
    } while (0)

static PyObject *zigzag(PyObject *self, PyObject *args)
{
    Py_buffer src, dst;
    int width_in, width_out;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*iw*i", &src, &width_in, &dst, &width_out))
        return NULL;
    if ((width_in != 1 && width_in != 2 && width_in != 4 && width_in != 8)
        || (width_out != 1 && width_out != 2 && width_out != 4 && width_out != 8)
        || src.len % width_in || dst.len % width_out || src.len / width_in != dst.len / width_out) {
        PyErr_Format(PyExc_ValueError, "zigzag: %zd bytes of width %d do not fill %zd bytes of width %d",
                     src.len, width_in, dst.len, width_out);
        PyBuffer_Release(&src);
        PyBuffer_Release(&dst);
        return NULL;
    }
    {
        const size_t n = (size_t)src.len / (size_t)width_in;
        Py_BEGIN_ALLOW_THREADS
        switch (width_in) {
        case 1: ZIGZAG_TO(int8_t, uint8_t); break;
        case 2: ZIGZAG_TO(int16_t, uint16_t); break;
        case 4: ZIGZAG_TO(int32_t, uint32_t); break;
        default: ZIGZAG_TO(int64_t, uint64_t); break;
        }
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&src);
    PyBuffer_Release(&dst);
    Py_RETURN_NONE;
}
#undef ZIGZAG_TO
#undef ZIGZAG

static PyMethodDef METHODS[] = {
    {"forward_cycle", forward_cycle, METH_VARARGS,
     "forward_cycle(code, (Z, Y, X, C), src, approx, details7): one lossless cycle."},
    {"inverse_cycle", inverse_cycle, METH_VARARGS,
     "inverse_cycle(code, (Z, Y, X, C), approx, details7, dst): undo one lossless cycle."},
    {"unzigzag", unzigzag, METH_VARARGS,
     "unzigzag(buffer, width): undo the zigzag map in place on a C-contiguous buffer of width-byte values."},
    {"zigzag", zigzag, METH_VARARGS,
     "zigzag(src, width_in, dst, width_out): the zigzag map of signed values into unsigned ones of another width."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef MODULE = {PyModuleDef_HEAD_INIT, "_kernel", "Fused lossless Haar cycles.", -1, METHODS};

PyMODINIT_FUNC PyInit__kernel(void) { return PyModule_Create(&MODULE); }
