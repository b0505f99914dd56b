/* haarvol.volume._paged: the copies and the file gather of haarvol.volume.paged in C.
 *
 * gather_page: the bytes of a set of runs (a 3-D box of a C-ordered file, in bytes) that
 *   lie in one cached page, copied into the box's file-order buffer;
 * gather_file: the same runs read from a file descriptor into that buffer, one pread per
 *   range of runs (POSIX only);
 * copy: a strided array into another of the same shape, cache-blocked where the two
 *   have different fastest axes (a transposed view into a C-order array).
 * Python side: haarvol.volume.paged, which checks the arguments and keeps the numpy
 * versions these are tested against, bit for bit. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <string.h>
#ifdef __SSE2__
#include <emmintrin.h>
#endif
#if defined(__unix__) || defined(__APPLE__)
#include <errno.h>
#include <stdlib.h>
#include <unistd.h>
#define HAVE_GATHER_FILE 1
#endif

static Py_ssize_t floor_div(Py_ssize_t a, Py_ssize_t b) /* b > 0 */
{
    Py_ssize_t q = a / b;
    return (a % b != 0 && a < 0) ? q - 1 : q;
}

static Py_ssize_t ceil_div(Py_ssize_t a, Py_ssize_t b) /* b > 0 */
{
    return -floor_div(-a, b);
}

/* gather_page(page, page_start, base, planes, rows, run, plane_stride, row_stride, out)
 * Run (i, j) starts at file offset base + i*plane_stride + j*row_stride and is `run` bytes
 * long; its bytes go to out[(i*rows + j)*run ...]. Only the part inside the page
 * [page_start, page_start + len(page)) is copied. */
static PyObject *gather_page(PyObject *self, PyObject *args)
{
    Py_buffer page, out;
    Py_ssize_t page_start, base, planes, rows, run, ps, rs;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*nnnnnnnw*", &page, &page_start, &base, &planes, &rows, &run, &ps, &rs, &out))
        return NULL;
    if (planes < 0 || rows < 0 || run <= 0 || ps <= 0 || rs <= 0 || out.len < planes * rows * run) {
        PyBuffer_Release(&page);
        PyBuffer_Release(&out);
        PyErr_SetString(PyExc_ValueError, "gather_page: bad geometry or output too small");
        return NULL;
    }
    const Py_ssize_t lo = page_start, hi = page_start + page.len;
    const Py_ssize_t span = (rows - 1) * rs + run;
    const char *src = (const char *)page.buf;
    char *dst = (char *)out.buf;
    Py_BEGIN_ALLOW_THREADS
    /* planes whose span [base + i*ps, + span) meets the page */
    Py_ssize_t i0 = floor_div(lo - base - span, ps) + 1, i1 = ceil_div(hi - base, ps);
    if (i0 < 0) i0 = 0;
    if (i1 > planes) i1 = planes;
    for (Py_ssize_t i = i0; i < i1; i++) {
        const Py_ssize_t plane = base + i * ps;
        Py_ssize_t j0 = floor_div(lo - plane - run, rs) + 1, j1 = ceil_div(hi - plane, rs);
        if (j0 < 0) j0 = 0;
        if (j1 > rows) j1 = rows;
        for (Py_ssize_t j = j0; j < j1; j++) {
            const Py_ssize_t start = plane + j * rs;
            const Py_ssize_t a = start > lo ? start : lo;
            const Py_ssize_t b = start + run < hi ? start + run : hi;
            if (b > a)
                memcpy(dst + (i * rows + j) * run + (a - start), src + (a - lo), (size_t)(b - a));
        }
    }
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&page);
    PyBuffer_Release(&out);
    Py_RETURN_NONE;
}

#ifdef HAVE_GATHER_FILE
/* --- gather_file --------------------------------------------------------------------- */

/* a gap of up to this many bytes between two runs is read with them, in the same pread: the
 * kernel copies that many bytes out of its cache in about the time a further system call costs */
#define MAX_GAP 16384
/* runs read together go through a scratch buffer of this size (it stays in L2) and are copied
 * out of it: one long contiguous copy by the kernel is faster than a preadv scattering them
 * (one iovec per run and per gap) */
#define SCRATCH (1 << 18)

/* pread until `length` bytes are in `into` or the file ends: the bytes read, or -1 (errno set) */
static Py_ssize_t read_fully(int fd, char *into, size_t length, off_t at)
{
    size_t done = 0;
    while (done < length) {
        ssize_t got = pread(fd, into + done, length - done, at + (off_t)done);
        if (got < 0 && errno == EINTR) continue;
        if (got < 0) return -1;
        if (got == 0) break;
        done += (size_t)got;
    }
    return (Py_ssize_t)done;
}

/* gather_file(fd, base, planes, rows, run, plane_stride, row_stride, out, page_size)
 *   -> (bytes_read, pages, short)
 * Run (i, j), `run` bytes at base + i*plane_stride + j*row_stride, goes to out[(i*rows + j)*run
 * ...], as in gather_page; the runs must be in file order and not overlap. Runs at most MAX_GAP
 * apart, within SCRATCH bytes, are one range, read by one pread into the scratch buffer; a run
 * alone is read straight into out. bytes_read counts the gaps too; pages: the pages of page_size
 * bytes the ranges touch; short: None, or (offset, expected, found) of the range the file ended
 * in. */
static PyObject *gather_file(PyObject *self, PyObject *args)
{
    Py_buffer out;
    int fd;
    Py_ssize_t base, planes, rows, run, ps, rs, page_size;
    (void)self;
    if (!PyArg_ParseTuple(args, "innnnnnw*n", &fd, &base, &planes, &rows, &run, &ps, &rs, &out, &page_size))
        return NULL;
    if (base < 0 || planes < 0 || rows < 0 || run <= 0 || rs < run || ps < (rows - 1) * rs + run || page_size <= 0
        || out.len < planes * rows * run) {
        PyBuffer_Release(&out);
        PyErr_SetString(PyExc_ValueError, "gather_file: bad geometry (runs out of order or overlapping) or output "
                                          "too small");
        return NULL;
    }
    char *scratch = malloc(SCRATCH);
    if (scratch == NULL) {
        PyBuffer_Release(&out);
        return PyErr_NoMemory();
    }
    const Py_ssize_t total = planes * rows;
    char *dst = (char *)out.buf;
    Py_ssize_t bytes = 0, pages = 0, last_page = -1, k = 0, start = 0, end = 0;
    Py_ssize_t found = -1; /* where the file ended: the bytes of the range it held */
    int failed = 0;
    Py_BEGIN_ALLOW_THREADS
    while (k < total) {
        const Py_ssize_t first_run = k;
        start = base + (k / rows) * ps + (k % rows) * rs;
        end = start + run;
        for (k++; k < total; k++) {
            const Py_ssize_t next = base + (k / rows) * ps + (k % rows) * rs;
            if (next - end > MAX_GAP || next + run - start > SCRATCH) break;
            end = next + run;
        }
        const int alone = k - first_run == 1;
        const Py_ssize_t got = read_fully(fd, alone ? dst + first_run * run : scratch, (size_t)(end - start),
                                          (off_t)start);
        if (got < 0) {
            failed = errno;
            break;
        }
        bytes += got;
        if (got < end - start) {
            found = got;
            break;
        }
        for (Py_ssize_t q = first_run; q < k && !alone; q++) {
            const Py_ssize_t at = base + (q / rows) * ps + (q % rows) * rs;
            memcpy(dst + q * run, scratch + (at - start), (size_t)run);
        }
        const Py_ssize_t first_page = start / page_size, last = (end - 1) / page_size;
        pages += last - first_page + 1 - (first_page == last_page);
        last_page = last;
    }
    Py_END_ALLOW_THREADS
    free(scratch);
    PyBuffer_Release(&out);
    if (failed) {
        errno = failed;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    if (found >= 0)
        return Py_BuildValue("nn(nnn)", bytes, pages, start, end - start, found);
    return Py_BuildValue("nnO", bytes, pages, Py_None);
}
#endif

/* --- copy ------------------------------------------------------------------------------ */

#define MAX_AXES 4

typedef struct {
    int ndim;
    Py_ssize_t shape[MAX_AXES], src[MAX_AXES], dst[MAX_AXES];
    Py_ssize_t item;
} Geometry;

/* One element of `item` bytes; the common sizes become single moves. */
#define MOVE(d, s, item)                                              \
    switch (item) {                                                   \
    case 1: *(d) = *(s); break;                                       \
    case 2: memcpy((d), (s), 2); break;                               \
    case 4: memcpy((d), (s), 4); break;                               \
    case 8: memcpy((d), (s), 8); break;                               \
    default: memcpy((d), (s), (size_t)(item));                        \
    }

/* a square tile of this many bytes a side, so that one tile of the source and one of the
 * destination stay in L1 while they are transposed (larger tiles of rows a power of two apart
 * fall into the same cache sets); a multiple of 8 for transpose8 */
#define TILE_BYTES 32

#ifdef __SSE2__
/* 8 rows of 8 bytes (ss apart) -> 8 rows of 8 bytes (ds apart), transposed: the byte
 * transpose in registers that a scalar loop cannot match (one store per 8 bytes) */
static void transpose8(const char *s, Py_ssize_t ss, char *d, Py_ssize_t ds)
{
    __m128i a0 = _mm_loadl_epi64((const __m128i *)(s)), a1 = _mm_loadl_epi64((const __m128i *)(s + ss));
    __m128i a2 = _mm_loadl_epi64((const __m128i *)(s + 2 * ss)), a3 = _mm_loadl_epi64((const __m128i *)(s + 3 * ss));
    __m128i a4 = _mm_loadl_epi64((const __m128i *)(s + 4 * ss)), a5 = _mm_loadl_epi64((const __m128i *)(s + 5 * ss));
    __m128i a6 = _mm_loadl_epi64((const __m128i *)(s + 6 * ss)), a7 = _mm_loadl_epi64((const __m128i *)(s + 7 * ss));
    __m128i b0 = _mm_unpacklo_epi8(a0, a1), b1 = _mm_unpacklo_epi8(a2, a3);  /* 16-bit lane k: rows' byte k */
    __m128i b2 = _mm_unpacklo_epi8(a4, a5), b3 = _mm_unpacklo_epi8(a6, a7);
    __m128i c0 = _mm_unpacklo_epi16(b0, b1), c1 = _mm_unpackhi_epi16(b0, b1); /* 32-bit lanes: rows 0-3 */
    __m128i c2 = _mm_unpacklo_epi16(b2, b3), c3 = _mm_unpackhi_epi16(b2, b3); /* rows 4-7 */
    __m128i e[4] = {_mm_unpacklo_epi32(c0, c2), _mm_unpackhi_epi32(c0, c2), _mm_unpacklo_epi32(c1, c3),
                    _mm_unpackhi_epi32(c1, c3)};                              /* 64-bit lanes: columns */
    for (int k = 0; k < 4; k++) {
        _mm_storel_epi64((__m128i *)(d + 2 * k * ds), e[k]);
        _mm_storel_epi64((__m128i *)(d + (2 * k + 1) * ds), _mm_srli_si128(e[k], 8));
    }
}
#endif

static void copy_2d(const Geometry *g, int a, int b, const char *s, char *d)
{
    /* a: the destination's fastest axis, b: the source's; both loops tiled */
    const Py_ssize_t item = g->item, na = g->shape[a], nb = g->shape[b];
    const Py_ssize_t sa = g->src[a], sb = g->src[b], da = g->dst[a], db = g->dst[b];
    Py_ssize_t tile = TILE_BYTES / item;
    if (tile < 4) tile = 4;
    for (Py_ssize_t b0 = 0; b0 < nb; b0 += tile) {
        const Py_ssize_t b1 = b0 + tile < nb ? b0 + tile : nb;
        for (Py_ssize_t a0 = 0; a0 < na; a0 += tile) {
            const Py_ssize_t a1 = a0 + tile < na ? a0 + tile : na;
#ifdef __SSE2__
            if (item == 1 && sb == 1 && da == 1 && b1 - b0 == tile && a1 - a0 == tile) {
                for (Py_ssize_t jb = b0; jb < b1; jb += 8)
                    for (Py_ssize_t ja = a0; ja < a1; ja += 8)
                        transpose8(s + ja * sa + jb, sa, d + jb * db + ja, db);
                continue;
            }
#endif
            for (Py_ssize_t ib = b0; ib < b1; ib++) {
                const char *sp = s + ib * sb + a0 * sa;
                char *dp = d + ib * db + a0 * da;
                switch (item) {
                case 1:
                    for (Py_ssize_t ia = a0; ia < a1; ia++, sp += sa, dp += da) *dp = *sp;
                    break;
                case 2:
                    for (Py_ssize_t ia = a0; ia < a1; ia++, sp += sa, dp += da) memcpy(dp, sp, 2);
                    break;
                case 4:
                    for (Py_ssize_t ia = a0; ia < a1; ia++, sp += sa, dp += da) memcpy(dp, sp, 4);
                    break;
                case 8:
                    for (Py_ssize_t ia = a0; ia < a1; ia++, sp += sa, dp += da) memcpy(dp, sp, 8);
                    break;
                default:
                    for (Py_ssize_t ia = a0; ia < a1; ia++, sp += sa, dp += da) memcpy(dp, sp, (size_t)item);
                }
            }
        }
    }
}

static void copy_1d(const Geometry *g, int a, const char *s, char *d)
{
    const Py_ssize_t item = g->item, n = g->shape[a], sa = g->src[a], da = g->dst[a];
    if (sa == item && da == item) {
        memcpy(d, s, (size_t)(n * item));
        return;
    }
    for (Py_ssize_t i = 0; i < n; i++, s += sa, d += da) MOVE(d, s, item);
}

/* every axis but a and b (b = -1: a alone) looped over; a and b done by copy_2d, or a by copy_1d */
static void copy_nd(const Geometry *g, int axis, int a, int b, const char *s, char *d)
{
    while (axis < g->ndim && (axis == a || axis == b)) axis++;
    if (axis == g->ndim) {
        if (b < 0) copy_1d(g, a, s, d);
        else copy_2d(g, a, b, s, d);
        return;
    }
    for (Py_ssize_t i = 0; i < g->shape[axis]; i++)
        copy_nd(g, axis + 1, a, b, s + i * g->src[axis], d + i * g->dst[axis]);
}

static Py_ssize_t magnitude(Py_ssize_t v) { return v < 0 ? -v : v; }

/* copy(src, dst): equal shapes and item sizes (up to 4 axes), any strides */
static PyObject *copy(PyObject *self, PyObject *args)
{
    PyObject *src_obj, *dst_obj;
    Py_buffer sv, dv;
    (void)self;
    if (!PyArg_ParseTuple(args, "OO", &src_obj, &dst_obj)) return NULL;
    if (PyObject_GetBuffer(src_obj, &sv, PyBUF_STRIDED_RO) < 0) return NULL;
    if (PyObject_GetBuffer(dst_obj, &dv, PyBUF_STRIDED) < 0) {
        PyBuffer_Release(&sv);
        return NULL;
    }
    int ok = sv.ndim == dv.ndim && sv.ndim <= MAX_AXES && sv.itemsize == dv.itemsize && sv.itemsize > 0;
    for (int k = 0; ok && k < sv.ndim; k++) ok = sv.shape[k] == dv.shape[k];
    if (!ok) {
        PyBuffer_Release(&sv);
        PyBuffer_Release(&dv);
        PyErr_SetString(PyExc_ValueError, "copy: arrays of different shapes or item sizes (or over 4 axes)");
        return NULL;
    }
    Geometry g = {0, {0}, {0}, {0}, sv.itemsize};
    int empty = 0;
    for (int k = 0; k < sv.ndim; k++) {
        if (sv.shape[k] == 0) empty = 1;
        if (sv.shape[k] <= 1) continue; /* an axis of one element moves nothing */
        g.shape[g.ndim] = sv.shape[k];
        g.src[g.ndim] = sv.strides[k];
        g.dst[g.ndim] = dv.strides[k];
        g.ndim++;
    }
    /* trailing axes contiguous in both arrays are part of one element (channels, samples) */
    while (g.ndim > 0 && g.src[g.ndim - 1] == g.item && g.dst[g.ndim - 1] == g.item) {
        g.item *= g.shape[g.ndim - 1];
        g.ndim--;
    }
    if (!empty) {
        Py_BEGIN_ALLOW_THREADS
        if (g.ndim == 0) {
            memcpy(dv.buf, sv.buf, (size_t)g.item);
        } else {
            int a = 0, b = 0;
            for (int k = 1; k < g.ndim; k++) {
                if (magnitude(g.dst[k]) < magnitude(g.dst[a])) a = k;
                if (magnitude(g.src[k]) < magnitude(g.src[b])) b = k;
            }
            copy_nd(&g, 0, a, a == b ? -1 : b, (const char *)sv.buf, (char *)dv.buf);
        }
        Py_END_ALLOW_THREADS
    }
    PyBuffer_Release(&sv);
    PyBuffer_Release(&dv);
    Py_RETURN_NONE;
}

static PyMethodDef methods[] = {
    {"gather_page", gather_page, METH_VARARGS, "Copy the parts of a box's runs that lie in one page."},
    {"copy", copy, METH_VARARGS, "Copy a strided array into another of the same shape (cache-blocked)."},
#ifdef HAVE_GATHER_FILE
    {"gather_file", gather_file, METH_VARARGS, "Read a box's runs from a file descriptor into its buffer."},
#endif
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_paged", NULL, -1, methods, NULL, NULL, NULL, NULL};

PyMODINIT_FUNC PyInit__paged(void) { return PyModule_Create(&module); }
