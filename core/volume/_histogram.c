/* haarvol.volume._histogram: the value histogram of 8/16-bit integers, counted in place.
 * Python side: haarvol.volume.stats.ValueStatsAccumulator, whose numpy path (np.bincount
 * over slabs, which copies each to int64 first) gives the same counts and is tested
 * against it. Signed values are offset as there: bin = value + 2**(bits - 1). */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* values per block: each uint32 sub-count stays below 2**32 */
#define BLOCK ((Py_ssize_t)1 << 30)

/* two interleaved uint32 tables, so that runs of one value (air, background) do not wait
 * on the previous increment of the same counter; flushed into the int64 bins per block */
#define COUNT_LOOP(type, flip)                                                    \
    do {                                                                          \
        const type *v = (const type *)data;                                       \
        for (Py_ssize_t start = 0; start < n; start += BLOCK) {                   \
            Py_ssize_t end = n - start < BLOCK ? n : start + BLOCK, i = start;    \
            memset(sub, 0, 2 * bins * sizeof(uint32_t));                          \
            for (; i + 1 < end; i += 2) {                                         \
                sub[(uint32_t)(uint16_t)(v[i] ^ (flip))]++;                       \
                sub[bins + (uint32_t)(uint16_t)(v[i + 1] ^ (flip))]++;            \
            }                                                                     \
            if (i < end) sub[(uint32_t)(uint16_t)(v[i] ^ (flip))]++;              \
            for (Py_ssize_t b = 0; b < bins; b++) counts[b] += (int64_t)sub[b] + sub[bins + b]; \
        }                                                                         \
    } while (0)

/* add_counts(data, counts): counts[bin of v] += 1 for every value v of the C-contiguous
 * uint8/int8/uint16/int16 buffer ``data``; ``counts`` a C-contiguous int64 buffer of
 * 256 (8-bit) or 65536 (16-bit) bins. */
static PyObject *add_counts(PyObject *Py_UNUSED(self), PyObject *args) {
    PyObject *data_obj, *counts_obj;
    if (!PyArg_ParseTuple(args, "OO", &data_obj, &counts_obj)) return NULL;
    Py_buffer in, out;
    if (PyObject_GetBuffer(data_obj, &in, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return NULL;
    if (PyObject_GetBuffer(counts_obj, &out, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_WRITABLE) < 0) {
        PyBuffer_Release(&in);
        return NULL;
    }
    const char *f = in.format, *g = out.format;
    char c = f[0] == '<' || f[0] == '=' || f[0] == '@' ? f[1] : f[0];
    char d = g[0] == '<' || g[0] == '=' || g[0] == '@' ? g[1] : g[0];
    Py_ssize_t bins = (Py_ssize_t)1 << (8 * in.itemsize);
    int ok = (in.itemsize == 1 && (c == 'B' || c == 'b')) || (in.itemsize == 2 && (c == 'H' || c == 'h'));
    PyObject *result = NULL;
    if (!ok) {
        PyErr_Format(PyExc_ValueError, "add_counts: data must be 8/16-bit integers, found format '%s'", f);
    } else if (out.itemsize != 8 || (d != 'q' && d != 'l') || out.len != bins * 8) {
        PyErr_Format(PyExc_ValueError, "add_counts: counts must be %zd int64 bins, found %zd bytes of '%s'",
                     bins, out.len, g);
    } else {
        uint32_t *sub = malloc(2 * (size_t)bins * sizeof(uint32_t));
        if (!sub) {
            PyErr_NoMemory();
        } else {
            const void *data = in.buf;
            int64_t *counts = out.buf;
            Py_ssize_t n = in.len / in.itemsize;
            Py_BEGIN_ALLOW_THREADS
            switch (c) {
            case 'B': COUNT_LOOP(uint8_t, 0); break;
            case 'b': COUNT_LOOP(uint8_t, 0x80); break;
            case 'H': COUNT_LOOP(uint16_t, 0); break;
            default: COUNT_LOOP(uint16_t, 0x8000); break;
            }
            Py_END_ALLOW_THREADS
            free(sub);
            result = Py_None;
            Py_INCREF(result);
        }
    }
    PyBuffer_Release(&out);
    PyBuffer_Release(&in);
    return result;
}

static PyMethodDef methods[] = {
    {"add_counts", add_counts, METH_VARARGS,
     "add_counts(data, counts): add the histogram of 8/16-bit integers to int64 bins (signed: offset)"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_histogram", NULL, -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__histogram(void) { return PyModule_Create(&module); }
