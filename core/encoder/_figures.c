/* haarvol.encoder._figures: the error figures of every level of a brick in one pass over
 * its 8/16-bit integer voxels, without expanding the approximations into arrays.
 * Python side: haarvol.metrics.levels_error_sums, whose numpy path (ErrorSums.add over the
 * slabs of level_error_sums) gives the same figures bit for bit and is tested against it:
 * the sums of squares are int64 per slab of max(2**k, 8) z-planes, added to a double in
 * slab order, as the numpy path adds them. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

/* the hot loop, compiled also for AVX2 where GCC can pick the version at load time */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
#define HOT __attribute__((target_clones("avx2", "default")))
#else
#define HOT
#endif

/* the element kinds taken: numpy's type characters, in this order */
enum { K_U8, K_I8, K_U16, K_I16, K_COUNT };

static int kind_of(const char *format, Py_ssize_t itemsize) {
    char c = format[0] == '<' || format[0] == '=' || format[0] == '@' ? format[1] : format[0];
    if (itemsize == 1 && c == 'B') return K_U8;
    if (itemsize == 1 && c == 'b') return K_I8;
    if (itemsize == 2 && c == 'H') return K_U16;
    if (itemsize == 2 && c == 'h') return K_I16;
    return -1;
}

/* a row of ``n`` elements widened to int32 (the switch out of the inner loops) */
HOT static void widen(const void *p, Py_ssize_t n, int kind, int32_t *out) {
    Py_ssize_t i;
    switch (kind) {
    case K_U8: for (i = 0; i < n; i++) out[i] = ((const uint8_t *)p)[i]; break;
    case K_I8: for (i = 0; i < n; i++) out[i] = ((const int8_t *)p)[i]; break;
    case K_U16: for (i = 0; i < n; i++) out[i] = ((const uint16_t *)p)[i]; break;
    default: for (i = 0; i < n; i++) out[i] = ((const int16_t *)p)[i]; break;
    }
}

typedef struct {
    const char *data;  /* the level's approximation, C order (z, y, x[, c]) */
    int kind;
    Py_ssize_t ny, nx;  /* its y and x extents */
    int shift;          /* the level k: voxel i covers approximation index i >> k */
    Py_ssize_t step;    /* z-planes per slab: max(2**k, 8) */
    int32_t *row;       /* the approximation's row expanded along x to the voxels' row */
    Py_ssize_t row_z, row_y;  /* which approximation row ``row`` holds (-1: none) */
    int32_t max_abs;
    uint64_t slab;      /* the current slab's sum of squares, wrapping as numpy's int64 sum */
    double squares;
} Level;

HOT static void add_row(Level *lv, const int32_t *ref, Py_ssize_t n) {
    const int32_t *e = lv->row;
    int32_t m = lv->max_abs;
    uint64_t s = 0;
    for (Py_ssize_t i = 0; i < n; i++) {
        int32_t d = ref[i] - e[i];
        d = d < 0 ? -d : d;
        m = d > m ? d : m;
        uint64_t u = (uint32_t)d;  /* |d| < 2**17: the unsigned 32x32 -> 64 multiply vectorises */
        s += u * u;
    }
    lv->max_abs = m;
    lv->slab += s;
}

/* ``lv->row`` = the approximation row under voxel row (z, y), each value repeated 2**k
 * times along x; ``scratch`` holds the row widened first */
HOT static void expand_row(Level *lv, Py_ssize_t z, Py_ssize_t y, Py_ssize_t nx, Py_ssize_t channels,
                       int32_t *scratch) {
    Py_ssize_t az = z >> lv->shift, ay = y >> lv->shift;
    if (az == lv->row_z && ay == lv->row_y) return;
    Py_ssize_t itemsize = lv->kind == K_U8 || lv->kind == K_I8 ? 1 : 2;
    Py_ssize_t used = ((nx - 1) >> lv->shift) + 1;  /* the approximation's columns the row reaches */
    const int32_t *from = lv->shift ? scratch : lv->row;  /* level 0 is widened in place */
    widen(lv->data + (az * lv->ny + ay) * lv->nx * channels * itemsize, used * channels, lv->kind,
          (int32_t *)from);
    if (lv->shift && channels == 1) {
        for (Py_ssize_t x = 0; x < nx; x++) lv->row[x] = from[x >> lv->shift];
    } else if (lv->shift) {
        for (Py_ssize_t x = 0; x < nx; x++)
            memcpy(lv->row + x * channels, from + (x >> lv->shift) * channels, (size_t)channels * sizeof(int32_t));
    }
    lv->row_z = az;
    lv->row_y = ay;
}

/* level_sums(reference, approximations, levels) -> (low, high, [(max_abs, squares), ...])
 * reference: C-contiguous (z, y, x[, c]) 8/16-bit integers, at least one voxel;
 * approximations[i]: level levels[i]'s, C-contiguous, 8/16-bit, as many dimensions,
 * at least ceil(n / 2**levels[i]) along each spatial axis. */
static PyObject *level_sums(PyObject *Py_UNUSED(self), PyObject *args) {
    PyObject *ref_obj, *list, *shifts;
    if (!PyArg_ParseTuple(args, "OO!O!", &ref_obj, &PyList_Type, &list, &PyTuple_Type, &shifts)) return NULL;
    Py_ssize_t levels = PyList_GET_SIZE(list);
    if (PyTuple_GET_SIZE(shifts) != levels) {
        PyErr_SetString(PyExc_ValueError, "level_sums: one level per approximation");
        return NULL;
    }
    Py_buffer ref;
    if (PyObject_GetBuffer(ref_obj, &ref, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_ND) < 0) return NULL;
    Py_buffer *views = calloc((size_t)(levels ? levels : 1), sizeof(Py_buffer));
    Level *lv = calloc((size_t)(levels ? levels : 1), sizeof(Level));
    int32_t *widened = NULL, *scratch = NULL;
    Py_ssize_t got = 0;
    PyObject *result = NULL;
    if (!views || !lv) {
        PyErr_NoMemory();
        goto done;
    }
    int ref_kind = kind_of(ref.format, ref.itemsize);
    if (ref_kind < 0 || (ref.ndim != 3 && ref.ndim != 4)) {
        PyErr_SetString(PyExc_ValueError, "level_sums: the reference must be 3-D or 4-D 8/16-bit integers");
        goto done;
    }
    Py_ssize_t nz = ref.shape[0], ny = ref.shape[1], nx = ref.shape[2];
    Py_ssize_t channels = ref.ndim == 4 ? ref.shape[3] : 1;
    Py_ssize_t row_items = nx * channels;
    for (; got < levels; got++) {
        if (PyObject_GetBuffer(PyList_GET_ITEM(list, got), &views[got],
                               PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | PyBUF_ND) < 0) goto done;
        Py_buffer *v = &views[got];
        Level *l = &lv[got];
        l->kind = kind_of(v->format, v->itemsize);
        long shift = PyLong_AsLong(PyTuple_GET_ITEM(shifts, got));
        if (shift < 0 || shift > 30) {
            got++;
            if (!PyErr_Occurred()) PyErr_SetString(PyExc_ValueError, "level_sums: a level is outside 0..30");
            goto done;
        }
        Py_ssize_t f = (Py_ssize_t)1 << shift;
        if (l->kind < 0 || v->ndim != ref.ndim || (ref.ndim == 4 && v->shape[3] != channels)
                || v->shape[0] < (nz + f - 1) / f || v->shape[1] < (ny + f - 1) / f
                || v->shape[2] < (nx + f - 1) / f) {
            got++;
            PyErr_Format(PyExc_ValueError, "level_sums: approximation %zd does not cover the reference", got - 1);
            goto done;
        }
        l->data = v->buf;
        l->ny = v->shape[1];
        l->nx = v->shape[2];
        l->shift = (int)shift;
        l->step = f > 8 ? f : 8;
        l->row_z = l->row_y = -1;
        l->row = malloc((size_t)(row_items ? row_items : 1) * sizeof(int32_t));
        if (!l->row) {
            got++;
            PyErr_NoMemory();
            goto done;
        }
    }
    widened = malloc((size_t)(row_items ? row_items : 1) * sizeof(int32_t));
    scratch = malloc((size_t)(row_items ? row_items : 1) * sizeof(int32_t));
    if (!widened || !scratch) {
        PyErr_NoMemory();
        goto done;
    }
    int32_t low = INT32_MAX, high = INT32_MIN;
    Py_BEGIN_ALLOW_THREADS
    Py_ssize_t itemsize = ref.itemsize;
    for (Py_ssize_t z = 0; z < nz; z++) {
        for (Py_ssize_t k = 0; k < levels; k++) {
            if (z && z % lv[k].step == 0) {  /* a slab ends: its int64 sum joins the double, as in numpy */
                lv[k].squares += (double)(int64_t)lv[k].slab;
                lv[k].slab = 0;
            }
        }
        for (Py_ssize_t y = 0; y < ny; y++) {
            widen((const char *)ref.buf + (z * ny + y) * row_items * itemsize, row_items, ref_kind, widened);
            for (Py_ssize_t i = 0; i < row_items; i++) {
                low = widened[i] < low ? widened[i] : low;
                high = widened[i] > high ? widened[i] : high;
            }
            for (Py_ssize_t k = 0; k < levels; k++) {
                expand_row(&lv[k], z, y, nx, channels, scratch);
                add_row(&lv[k], widened, row_items);
            }
        }
    }
    for (Py_ssize_t k = 0; k < levels; k++) lv[k].squares += (double)(int64_t)lv[k].slab;
    Py_END_ALLOW_THREADS
    PyObject *figures = PyList_New(levels);
    if (!figures) goto done;
    for (Py_ssize_t k = 0; k < levels; k++) {
        PyObject *pair = Py_BuildValue("(id)", (int)lv[k].max_abs, lv[k].squares);
        if (!pair) {
            Py_DECREF(figures);
            goto done;
        }
        PyList_SET_ITEM(figures, k, pair);
    }
    result = Py_BuildValue("(iiN)", (int)low, (int)high, figures);
done:
    for (Py_ssize_t k = 0; k < got; k++) {
        PyBuffer_Release(&views[k]);
        free(lv[k].row);
    }
    free(widened);
    free(scratch);
    free(views);
    free(lv);
    PyBuffer_Release(&ref);
    return result;
}

static PyMethodDef methods[] = {
    {"level_sums", level_sums, METH_VARARGS,
     "level_sums(reference, approximations, levels) -> (low, high, [(max_abs, squares) per level])"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_figures", NULL, -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__figures(void) { return PyModule_Create(&module); }
