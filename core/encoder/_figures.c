/* haarvol.encoder._figures: the error figures of every level of a brick in one pass over
 * its 8/16-bit integer voxels, without expanding the approximations into arrays.
 * Python side: haarvol.metrics.levels_error_sums, whose numpy path (ErrorSums.add over the
 * slabs of level_error_sums) gives the same figures bit for bit and is tested against it:
 * the sums of squares are int64 per slab of max(2**k, 8) z-planes, added to a double in
 * slab order, as the numpy path adds them. Levels above 0 come from block moments (sum,
 * sum of squares, least and greatest voxel), built once for all levels. */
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

/* one z-plane of blocks of 2**k voxels per axis: each block's sum, sum of squares, least
 * and greatest voxel, per channel, in C order (y, x, c) */
typedef struct {
    Py_ssize_t ny, nx;  /* blocks along y and x */
    int64_t *sum;
    uint64_t *squares;  /* wrapping: only their combination below, mod 2**64, is used */
    int32_t *low, *high;
} Moments;

typedef struct {
    const char *data;  /* the level's approximation, C order (z, y, x[, c]) */
    int kind;
    Py_ssize_t ny, nx;  /* its y and x extents */
    int shift;          /* the level k: voxel i covers approximation index i >> k */
    int same;           /* level 0 whose approximation is the reference itself: no error */
    Py_ssize_t step;    /* z-planes per slab: max(2**k, 8) */
    int32_t max_abs;
    uint64_t slab;      /* the current slab's sum of squares, wrapping as numpy's int64 sum */
    double squares;
} Level;

static int moments_alloc(Moments *m, Py_ssize_t ny, Py_ssize_t nx, Py_ssize_t channels) {
    size_t n = (size_t)(ny * nx * channels);
    n = n ? n : 1;
    m->ny = ny;
    m->nx = nx;
    m->sum = malloc(n * sizeof(int64_t));
    m->squares = malloc(n * sizeof(uint64_t));
    m->low = malloc(n * sizeof(int32_t));
    m->high = malloc(n * sizeof(int32_t));
    return m->sum && m->squares && m->low && m->high;
}

static void moments_reset(Moments *m, Py_ssize_t channels) {
    size_t n = (size_t)(m->ny * m->nx * channels);
    memset(m->sum, 0, n * sizeof(int64_t));
    memset(m->squares, 0, n * sizeof(uint64_t));
    for (size_t i = 0; i < n; i++) {
        m->low[i] = INT32_MAX;
        m->high[i] = INT32_MIN;
    }
}

static void moments_free(Moments *m) {
    free(m->sum);
    free(m->squares);
    free(m->low);
    free(m->high);
}

/* widened voxel rows y and y + 1 (``w1`` NULL past the edge) into level 1's plane: 2x2
 * voxels along y, x into one block */
HOT static void add_voxels(Moments *m, Py_ssize_t y, const int32_t *w0, const int32_t *w1, Py_ssize_t nx,
                           Py_ssize_t channels) {
    Py_ssize_t base = (y >> 1) * m->nx * channels;
    int64_t *s1 = m->sum + base;
    uint64_t *s2 = m->squares + base;
    int32_t *lo = m->low + base, *hi = m->high + base;
    if (channels == 1 && w1) {
        Py_ssize_t pairs = nx >> 1;
        for (Py_ssize_t j = 0; j < pairs; j++) {
            int32_t a = w0[2 * j], b = w0[2 * j + 1], c = w1[2 * j], d = w1[2 * j + 1];
            s1[j] += a + b + c + d;
            /* each square < 2**32 (|value| < 2**16), so two of them fit a uint64 */
            s2[j] += (uint64_t)((uint32_t)a * (uint32_t)a) + (uint32_t)b * (uint32_t)b
                     + (uint64_t)((uint32_t)c * (uint32_t)c) + (uint32_t)d * (uint32_t)d;
            int32_t l1 = a < b ? a : b, h1 = a < b ? b : a, l2 = c < d ? c : d, h2 = c < d ? d : c;
            l1 = l1 < l2 ? l1 : l2;
            h1 = h1 > h2 ? h1 : h2;
            lo[j] = l1 < lo[j] ? l1 : lo[j];
            hi[j] = h1 > hi[j] ? h1 : hi[j];
        }
        if (!(nx & 1)) return;
    }
    Py_ssize_t from = channels == 1 && w1 ? nx - 1 : 0;
    for (int r = 0; r < 2; r++) {
        const int32_t *w = r ? w1 : w0;
        if (!w) break;
        for (Py_ssize_t x = from; x < nx; x++) {
            for (Py_ssize_t c = 0; c < channels; c++) {
                Py_ssize_t j = (x >> 1) * channels + c;
                int32_t a = w[x * channels + c];
                s1[j] += a;
                s2[j] += (uint32_t)a * (uint32_t)a;
                lo[j] = a < lo[j] ? a : lo[j];
                hi[j] = a > hi[j] ? a : hi[j];
            }
        }
    }
}

/* a finished plane of level-k blocks into level k+1's: 2x2 blocks along y, x into one */
HOT static void add_blocks(Moments *to, const Moments *from, Py_ssize_t channels) {
    for (Py_ssize_t y = 0; y < from->ny; y++) {
        int64_t *s1 = to->sum + (y >> 1) * to->nx * channels;
        uint64_t *s2 = to->squares + (y >> 1) * to->nx * channels;
        int32_t *lo = to->low + (y >> 1) * to->nx * channels, *hi = to->high + (y >> 1) * to->nx * channels;
        const int64_t *f1 = from->sum + y * from->nx * channels;
        const uint64_t *f2 = from->squares + y * from->nx * channels;
        const int32_t *fl = from->low + y * from->nx * channels, *fh = from->high + y * from->nx * channels;
        Py_ssize_t x = 0;
        if (channels == 1) {
            for (; x + 1 < from->nx; x += 2) {
                Py_ssize_t j = x >> 1;
                s1[j] += f1[x] + f1[x + 1];
                s2[j] += f2[x] + f2[x + 1];
                int32_t l = fl[x] < fl[x + 1] ? fl[x] : fl[x + 1], h = fh[x] > fh[x + 1] ? fh[x] : fh[x + 1];
                lo[j] = l < lo[j] ? l : lo[j];
                hi[j] = h > hi[j] ? h : hi[j];
            }
        }
        for (; x < from->nx; x++) {
            for (Py_ssize_t c = 0; c < channels; c++) {
                Py_ssize_t i = x * channels + c, j = (x >> 1) * channels + c;
                s1[j] += f1[i];
                s2[j] += f2[i];
                lo[j] = fl[i] < lo[j] ? fl[i] : lo[j];
                hi[j] = fh[i] > hi[j] ? fh[i] : hi[j];
            }
        }
    }
}

/* level ``lv``'s error over a finished plane ``bz`` of its blocks: per block, the sum of
 * (x - a)**2 over its n voxels is squares - 2 a sum + n a**2 (exact mod 2**64, as the
 * voxel-wise sum wraps), the largest |x - a| is at its least or greatest voxel */
HOT static void add_plane(Level *lv, const Moments *m, Py_ssize_t bz, Py_ssize_t nz, Py_ssize_t ny, Py_ssize_t nx,
                      Py_ssize_t channels, int32_t *row) {
    Py_ssize_t k = lv->shift, z0 = bz << k;
    if (z0 && z0 % lv->step == 0) {  /* a slab ends: its int64 sum joins the double, as in numpy */
        lv->squares += (double)(int64_t)lv->slab;
        lv->slab = 0;
    }
    Py_ssize_t depth = (z0 + ((Py_ssize_t)1 << k) < nz ? z0 + ((Py_ssize_t)1 << k) : nz) - z0;
    Py_ssize_t itemsize = lv->kind == K_U8 || lv->kind == K_I8 ? 1 : 2;
    int32_t m_abs = lv->max_abs;
    uint64_t s = 0;
    for (Py_ssize_t by = 0; by < m->ny; by++) {
        Py_ssize_t y0 = by << k, y1 = y0 + ((Py_ssize_t)1 << k) < ny ? y0 + ((Py_ssize_t)1 << k) : ny;
        widen(lv->data + (bz * lv->ny + by) * lv->nx * channels * itemsize, m->nx * channels, lv->kind, row);
        Py_ssize_t base = by * m->nx * channels, items = m->nx * channels;
        const int64_t *s1 = m->sum + base;
        const uint64_t *s2 = m->squares + base;
        const int32_t *lo = m->low + base, *hi = m->high + base;
        /* every block of the row holds n voxels but the last, which may be narrower */
        uint64_t n = (uint64_t)(depth * (y1 - y0)) << k;
        Py_ssize_t last = m->nx - 1, x0 = last << k;
        uint64_t n_last = (uint64_t)(depth * (y1 - y0) * ((x0 + ((Py_ssize_t)1 << k) < nx ? (Py_ssize_t)1 << k : nx - x0)));
        uint64_t q = 0;
        int32_t row_abs = m_abs;
        for (Py_ssize_t i = 0; i < items; i++) {
            uint64_t count = i / channels == last ? n_last : n;
            int32_t a = row[i];
            uint64_t ua = (uint64_t)(int64_t)a;
            q += s2[i] - 2 * ua * (uint64_t)s1[i] + count * ua * ua;
            int32_t d1 = hi[i] - a, d2 = a - lo[i];
            d1 = d1 < 0 ? -d1 : d1;
            d2 = d2 < 0 ? -d2 : d2;
            d1 = d1 > d2 ? d1 : d2;
            row_abs = d1 > row_abs ? d1 : row_abs;
        }
        s += q;
        m_abs = row_abs;
    }
    lv->max_abs = m_abs;
    lv->slab += s;
}

/* level 0 against an approximation other than the reference: voxel by voxel */
HOT static void add_row(Level *lv, const int32_t *ref, const int32_t *e, Py_ssize_t n) {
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

/* level_sums(reference, approximations, levels) -> (low, high, [(max_abs, squares), ...])
 * reference: C-contiguous (z, y, x[, c]) 8/16-bit integers, at least one voxel;
 * approximations[i]: level levels[i]'s, C-contiguous, 8/16-bit, as many dimensions,
 * at least ceil(n / 2**levels[i]) along each spatial axis.
 * One pass over the reference builds, plane by plane, the moments of the blocks of every
 * level up to the deepest asked for (each level's from the one below), so the cost does
 * not grow with the number of levels. */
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
    Moments planes[31];
    int depth = 0;  /* planes[1..depth] allocated: the deepest level asked for */
    int32_t *widened = NULL, *widened2 = NULL, *scratch = NULL;
    Py_ssize_t got = 0;
    PyObject *result = NULL;
    memset(planes, 0, sizeof(planes));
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
    int has_zero = 0;  /* a level 0 to compare voxel by voxel */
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
        l->same = shift == 0 && v->buf == ref.buf && l->kind == ref_kind && v->shape[1] == ny && v->shape[2] == nx;
        has_zero |= shift == 0 && !l->same;
        depth = (int)shift > depth ? (int)shift : depth;
    }
    for (int k = 1; k <= depth; k++) {
        Py_ssize_t f = (Py_ssize_t)1 << k;
        if (!moments_alloc(&planes[k], (ny + f - 1) / f, (nx + f - 1) / f, channels)) {
            PyErr_NoMemory();
            goto done;
        }
        moments_reset(&planes[k], channels);
    }
    widened = malloc((size_t)(row_items ? row_items : 1) * sizeof(int32_t));
    widened2 = malloc((size_t)(row_items ? row_items : 1) * sizeof(int32_t));
    scratch = malloc((size_t)(row_items ? row_items : 1) * sizeof(int32_t));
    if (!widened || !widened2 || !scratch) {
        PyErr_NoMemory();
        goto done;
    }
    int32_t low = INT32_MAX, high = INT32_MIN;
    Py_BEGIN_ALLOW_THREADS
    Py_ssize_t itemsize = ref.itemsize;
    for (Py_ssize_t z = 0; z < nz; z++) {
        for (Py_ssize_t k = 0; k < levels; k++) {
            if (lv[k].shift == 0 && z && z % 8 == 0) {
                lv[k].squares += (double)(int64_t)lv[k].slab;
                lv[k].slab = 0;
            }
        }
        for (Py_ssize_t y = 0; y < ny; y++) {
            const char *voxels = (const char *)ref.buf + (z * ny + y) * row_items * itemsize;
            int32_t *w = y & 1 ? widened2 : widened;
            widen(voxels, row_items, ref_kind, w);
            if (!depth) {  /* else the least and greatest come from level 1's blocks */
                int32_t l = low, h = high;
                for (Py_ssize_t i = 0; i < row_items; i++) {
                    l = w[i] < l ? w[i] : l;
                    h = w[i] > h ? w[i] : h;
                }
                low = l;
                high = h;
            }
            for (Py_ssize_t k = 0; has_zero && k < levels; k++) {
                if (lv[k].shift || lv[k].same) continue;
                Py_ssize_t size = lv[k].kind == K_U8 || lv[k].kind == K_I8 ? 1 : 2;
                widen(lv[k].data + (z * lv[k].ny + y) * lv[k].nx * channels * size, row_items, lv[k].kind, scratch);
                add_row(&lv[k], w, scratch, row_items);
            }
            if (depth && (y & 1 || y == ny - 1))
                add_voxels(&planes[1], y & ~(Py_ssize_t)1, y & 1 ? widened : w, y & 1 ? widened2 : NULL, nx, channels);
        }
        /* the planes of blocks that end at this voxel plane, finest first */
        for (int k = 1; k <= depth; k++) {
            if ((z + 1) % ((Py_ssize_t)1 << k) && z != nz - 1) break;
            Py_ssize_t bz = z >> k;
            for (Py_ssize_t i = 0; i < levels; i++)
                if (lv[i].shift == k) add_plane(&lv[i], &planes[k], bz, nz, ny, nx, channels, scratch);
            if (k == 1) {
                const Moments *m = &planes[1];
                for (Py_ssize_t i = 0; i < m->ny * m->nx * channels; i++) {
                    low = m->low[i] < low ? m->low[i] : low;
                    high = m->high[i] > high ? m->high[i] : high;
                }
            }
            if (k < depth) add_blocks(&planes[k + 1], &planes[k], channels);
            moments_reset(&planes[k], channels);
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
    for (Py_ssize_t k = 0; k < got; k++) PyBuffer_Release(&views[k]);
    for (int k = 1; k <= depth; k++) moments_free(&planes[k]);
    free(widened);
    free(widened2);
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
