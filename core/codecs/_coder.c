/* haarvol.codecs._coder: the context-adaptive binary range coder of the "haarvol-coef" codec.
 *
 * One call codes one chunk (a C-ordered block of integer coefficients, seen as
 * nz x ny x nx). docs/FORMAT.md ("The haarvol-coef codec") specifies the bit stream;
 * haarvol.codecs.coef holds the chunk header, the fallbacks and the error messages.
 * The decoder trusts nothing in its input: every byte read is bounds-checked, every
 * loop is bounded by the chunk size and the dtype width, and a stream that runs past
 * its end is reported, never read past. */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define N_ACT 32      /* activity classes */
#define N_UNARY 24    /* adaptive bins per class for the bit-length unary code */
#define N_MANT 65     /* per activity group (q >> 2) and bit length: the first mantissa bit */
#define N_MANT2 130   /* ... and bit length and first mantissa bit: the second */
#define N_GROUP (N_ACT / 4)
#define N_NONZERO 4   /* how many of W, N, U are non-zero */
#define N_SIGN 27     /* signs of the W, N and U neighbours */
#define MAG_CAP 65535u
#define ALWAYS_INLINE static inline __attribute__((always_inline))

typedef struct {
    uint16_t fast, slow;
} Prob; /* two estimates of P(bit = 0) in 1/65536, adapted at two rates */

typedef struct {
    Prob unary[N_ACT][N_NONZERO][N_UNARY];
    Prob mant[N_GROUP][N_MANT];
    Prob mant2[N_GROUP][N_MANT2];
    Prob sign[N_SIGN];
    Prob row[2]; /* "every residual of this row is 0", by the previous row's flag */
    int rate_fast, rate_slow;
} Model;

static void model_init(Model *m, int rate_fast, int rate_slow) {
    Prob half = {32768, 32768};
    for (int a = 0; a < N_ACT; a++)
        for (int c = 0; c < N_NONZERO; c++)
            for (int j = 0; j < N_UNARY; j++)
                m->unary[a][c][j] = half;
    for (int a = 0; a < N_GROUP; a++) {
        for (int k = 0; k < N_MANT; k++)
            m->mant[a][k] = half;
        for (int k = 0; k < N_MANT2; k++)
            m->mant2[a][k] = half;
    }
    for (int s = 0; s < N_SIGN; s++)
        m->sign[s] = half;
    m->row[0] = m->row[1] = half;
    m->rate_fast = rate_fast;
    m->rate_slow = rate_slow;
}

ALWAYS_INLINE uint32_t prob_p0(const Prob *p) { return ((uint32_t)p->fast + p->slow) >> 1; }

ALWAYS_INLINE void prob_update(Prob *p, int bit, const Model *m) {
    if (bit) {
        p->fast -= p->fast >> m->rate_fast;
        p->slow -= p->slow >> m->rate_slow;
    } else {
        p->fast += (65536u - p->fast) >> m->rate_fast;
        p->slow += (65536u - p->slow) >> m->rate_slow;
    }
}

/* --- the range coder (LZMA's, with 16-bit probabilities) ---------------------------- */

typedef struct {
    uint64_t low;
    uint32_t range;
    uint8_t cache;
    uint64_t cache_size;
    uint8_t *out;
    size_t pos, cap;
    int oom;
} Encoder;

static void enc_put(Encoder *e, uint8_t byte) {
    if (e->pos == e->cap) {
        size_t cap = e->cap * 2 + 64;
        uint8_t *grown = realloc(e->out, cap);
        if (!grown) {
            e->oom = 1;
            return;
        }
        e->out = grown;
        e->cap = cap;
    }
    e->out[e->pos++] = byte;
}

static void enc_shift_low(Encoder *e) {
    if ((uint32_t)e->low < 0xFF000000u || (e->low >> 32) != 0) {
        uint8_t carry = (uint8_t)(e->low >> 32);
        uint8_t temp = e->cache;
        do {
            enc_put(e, (uint8_t)(temp + carry));
            temp = 0xFF;
        } while (--e->cache_size != 0);
        e->cache = (uint8_t)((uint32_t)e->low >> 24);
    }
    e->cache_size++;
    e->low = (uint64_t)((uint32_t)e->low << 8);
}

ALWAYS_INLINE void enc_bit(Encoder *e, Prob *p, int bit, const Model *m) {
    uint32_t bound = (e->range >> 16) * prob_p0(p);
    if (bit) {
        e->low += bound;
        e->range -= bound;
    } else {
        e->range = bound;
    }
    prob_update(p, bit, m);
    while (e->range < (1u << 24)) {
        e->range <<= 8;
        enc_shift_low(e);
    }
}

ALWAYS_INLINE void enc_direct(Encoder *e, int bit) {
    e->range >>= 1;
    if (bit)
        e->low += e->range;
    while (e->range < (1u << 24)) {
        e->range <<= 8;
        enc_shift_low(e);
    }
}

typedef struct {
    uint32_t range, code;
    const uint8_t *in;
    size_t pos, len;
    int overrun;
} Decoder;

ALWAYS_INLINE uint8_t dec_byte(Decoder *d) {
    if (d->pos < d->len)
        return d->in[d->pos++];
    d->overrun = 1;
    return 0;
}

ALWAYS_INLINE int dec_bit(Decoder *d, Prob *p, const Model *m) {
    uint32_t bound = (d->range >> 16) * prob_p0(p);
    int bit;
    if (d->code < bound) {
        d->range = bound;
        bit = 0;
    } else {
        d->code -= bound;
        d->range -= bound;
        bit = 1;
    }
    prob_update(p, bit, m);
    while (d->range < (1u << 24)) {
        d->range <<= 8;
        d->code = (d->code << 8) | dec_byte(d);
    }
    return bit;
}

ALWAYS_INLINE int dec_direct(Decoder *d) {
    int bit = 0;
    d->range >>= 1;
    if (d->code >= d->range) {
        d->code -= d->range;
        bit = 1;
    }
    while (d->range < (1u << 24)) {
        d->range <<= 8;
        d->code = (d->code << 8) | dec_byte(d);
    }
    return bit;
}

/* --- coefficients ------------------------------------------------------------------- */

ALWAYS_INLINE int64_t load(const void *buf, size_t i, int itemsize, int is_signed) {
    switch (itemsize) {
    case 1: return is_signed ? (int64_t)((const int8_t *)buf)[i] : (int64_t)((const uint8_t *)buf)[i];
    case 2: return is_signed ? (int64_t)((const int16_t *)buf)[i] : (int64_t)((const uint16_t *)buf)[i];
    case 4: return is_signed ? (int64_t)((const int32_t *)buf)[i] : (int64_t)((const uint32_t *)buf)[i];
    default: return ((const int64_t *)buf)[i];
    }
}

ALWAYS_INLINE void store(void *buf, size_t i, int itemsize, uint64_t v) {
    switch (itemsize) {
    case 1: ((uint8_t *)buf)[i] = (uint8_t)v; break;
    case 2: ((uint16_t *)buf)[i] = (uint16_t)v; break;
    case 4: ((uint32_t *)buf)[i] = (uint32_t)v; break;
    default: ((uint64_t *)buf)[i] = v; break;
    }
}

/* (v mod 2**bits) as a signed bits-wide integer */
ALWAYS_INLINE int64_t wrap(uint64_t v, int bits) {
    if (bits == 64)
        return (int64_t)v;
    uint64_t m = (1ull << bits) - 1, s = 1ull << (bits - 1);
    v &= m;
    return (int64_t)((v ^ s) - s);
}

ALWAYS_INLINE int bit_length(uint64_t u) { return u ? 64 - __builtin_clzll(u) : 0; }

/* The predictors, chosen per chunk: none, JPEG-LS's median edge detector (MED) in one
 * of the three axis planes, or the previous voxel along one axis. A predictor names two
 * causal neighbours P and Q (W = x - 1, N = y - 1, U = z - 1) and uses MED(P, Q, PQ) where
 * both exist, else whichever exists, else 0; wrapping arithmetic, so that every dtype
 * inverts exactly. */
#define N_PRED 7
enum { AX_NONE = -1, AX_X = 0, AX_Y = 1, AX_Z = 2 };
static const int PRED_AXES[N_PRED][2] = {
    {AX_NONE, AX_NONE}, {AX_X, AX_Y}, {AX_X, AX_Z}, {AX_Y, AX_Z}, {AX_X, AX_NONE}, {AX_Y, AX_NONE}, {AX_Z, AX_NONE}};

typedef struct {
    size_t step[3]; /* element offsets of W, N, U */
} Geometry;

ALWAYS_INLINE uint64_t predict(const void *buf, size_t i, const size_t pos[3], const Geometry *g, int pred,
                               int itemsize, int is_signed) {
    int p = PRED_AXES[pred][0], q = PRED_AXES[pred][1];
    int has_p = p != AX_NONE && pos[p] > 0, has_q = q != AX_NONE && pos[q] > 0;
    if (has_p && has_q) {
        /* uint64 compares as unsigned: flipping the top bit maps its order onto int64's */
        uint64_t flip = itemsize == 8 && !is_signed ? 1ull << 63 : 0;
        int64_t a = (int64_t)((uint64_t)load(buf, i - g->step[p], itemsize, is_signed) ^ flip);
        int64_t b = (int64_t)((uint64_t)load(buf, i - g->step[q], itemsize, is_signed) ^ flip);
        int64_t c = (int64_t)((uint64_t)load(buf, i - g->step[p] - g->step[q], itemsize, is_signed) ^ flip);
        int64_t lo = a < b ? a : b, hi = a < b ? b : a;
        if (c >= hi)
            return (uint64_t)lo ^ flip;
        if (c <= lo)
            return (uint64_t)hi ^ flip;
        return ((uint64_t)a + (uint64_t)b - (uint64_t)c) ^ flip;
    }
    if (has_p)
        return (uint64_t)load(buf, i - g->step[p], itemsize, is_signed);
    if (has_q)
        return (uint64_t)load(buf, i - g->step[q], itemsize, is_signed);
    return 0;
}

/* Causal neighbourhood state: saturated residual magnitudes and signs of the current
 * and previous slice, padded by a zero row above and below and a zero column each side. */
typedef struct {
    uint32_t *mag[2];
    int8_t *sgn[2];
    size_t stride;
} Planes;

static int planes_init(Planes *pl, size_t ny, size_t nx) {
    size_t n = (ny + 2) * (nx + 2);
    pl->stride = nx + 2;
    pl->mag[0] = calloc(2 * n, sizeof(uint32_t));
    pl->sgn[0] = calloc(2 * n, 1);
    if (!pl->mag[0] || !pl->sgn[0]) {
        free(pl->mag[0]);
        free(pl->sgn[0]);
        return -1;
    }
    pl->mag[1] = pl->mag[0] + n;
    pl->sgn[1] = pl->sgn[0] + n;
    return 0;
}

static void planes_free(Planes *pl) {
    free(pl->mag[0]);
    free(pl->sgn[0]);
}

/* activity class of a voxel from its causal neighbours' magnitudes */
ALWAYS_INLINE int activity(const uint32_t *cur, const uint32_t *prev, size_t j, size_t stride) {
    uint32_t a = 2 * (cur[j - 1] + cur[j - stride] + prev[j]) + cur[j - stride - 1] + cur[j - stride + 1] +
                 prev[j - 1] + prev[j + 1] + prev[j - stride] + prev[j + stride];
    int b = bit_length(a);
    int q = b < 2 ? (int)a : 2 * b - 2 + (int)((a >> (b - 2)) & 1);
    return q < N_ACT ? q : N_ACT - 1;
}

ALWAYS_INLINE int nonzero_count(const uint32_t *cur, const uint32_t *prev, size_t j, size_t stride) {
    return (cur[j - 1] != 0) + (cur[j - stride] != 0) + (prev[j] != 0);
}

ALWAYS_INLINE int sign_context(const int8_t *cur, const int8_t *prev, size_t j, size_t stride) {
    return 9 * (prev[j] + 1) + 3 * (cur[j - 1] + 1) + (cur[j - stride] + 1);
}

/* the predictor with the smallest summed bit length of its residuals (first on ties),
 * estimated on the rows with (y + z) % 4 == 0 to keep encoding fast */
static int choose_predictor(const void *buf, size_t nz, size_t ny, size_t nx, int itemsize, int is_signed) {
    uint64_t cost[N_PRED] = {0};
    Geometry g = {{1, nx, nx * ny}};
    int bits = itemsize * 8, best = 0;
    size_t i = 0, pos[3];
    for (pos[2] = 0; pos[2] < nz; pos[2]++)
        for (pos[1] = 0; pos[1] < ny; pos[1]++)
            for (pos[0] = 0; pos[0] < nx; pos[0]++, i++) {
                if ((pos[1] + pos[2]) % 4)
                    continue;
                uint64_t v = (uint64_t)load(buf, i, itemsize, is_signed);
                for (int p = 0; p < N_PRED; p++) {
                    int64_t r = wrap(v - predict(buf, i, pos, &g, p, itemsize, is_signed), bits);
                    cost[p] += (uint64_t)bit_length(r < 0 ? 0 - (uint64_t)r : (uint64_t)r);
                }
            }
    for (int p = 1; p < N_PRED; p++)
        if (cost[p] < cost[best])
            best = p;
    return best;
}

/* The coding loops are inlined into specialisations per dtype and for "no predictor"
 * (SPECIALISE): a constant itemsize and predictor take the branches out of the inner loop. */
ALWAYS_INLINE int encode_loop(Encoder *e, const void *buf, size_t nz, size_t ny, size_t nx, int itemsize,
                              int is_signed, int pred, Model *m) {
    Planes pl;
    Geometry g = {{1, nx, nx * ny}};
    int bits = itemsize * 8;
    size_t i = 0, pos[3];
    int zero_row = 0;
    if (planes_init(&pl, ny, nx) < 0)
        return -1;
    for (pos[2] = 0; pos[2] < nz; pos[2]++) {
        uint32_t *cur = pl.mag[pos[2] & 1], *prev = pl.mag[(pos[2] & 1) ^ 1];
        int8_t *scur = pl.sgn[pos[2] & 1], *sprev = pl.sgn[(pos[2] & 1) ^ 1];
        for (pos[1] = 0; pos[1] < ny; pos[1]++) {
            int flag = 1;
            for (pos[0] = 0; pos[0] < nx && flag; pos[0]++)
                flag = wrap((uint64_t)load(buf, i + pos[0], itemsize, is_signed) -
                                predict(buf, i + pos[0], pos, &g, pred, itemsize, is_signed), bits) == 0;
            enc_bit(e, &m->row[zero_row], flag, m);
            zero_row = flag;
            if (flag) {
                size_t j = (pos[1] + 1) * pl.stride + 1;
                memset(cur + j, 0, nx * sizeof(uint32_t));
                memset(scur + j, 0, nx);
                i += nx;
                continue;
            }
            for (pos[0] = 0; pos[0] < nx; pos[0]++, i++) {
                size_t j = (pos[1] + 1) * pl.stride + pos[0] + 1;
                int64_t r = wrap((uint64_t)load(buf, i, itemsize, is_signed) -
                                     predict(buf, i, pos, &g, pred, itemsize, is_signed), bits);
                uint64_t u = r < 0 ? 0 - (uint64_t)r : (uint64_t)r;
                int k = bit_length(u), q = activity(cur, prev, j, pl.stride);
                Prob *bins = m->unary[q][nonzero_count(cur, prev, j, pl.stride)];
                for (int b = 0; b < k; b++)
                    enc_bit(e, &bins[b < N_UNARY ? b : N_UNARY - 1], 1, m);
                if (k < bits)
                    enc_bit(e, &bins[k < N_UNARY ? k : N_UNARY - 1], 0, m);
                if (k >= 2) {
                    int first = (int)((u >> (k - 2)) & 1);
                    enc_bit(e, &m->mant[q >> 2][k], first, m);
                    if (k >= 3)
                        enc_bit(e, &m->mant2[q >> 2][2 * k + first], (int)((u >> (k - 3)) & 1), m);
                    for (int b = k - 4; b >= 0; b--)
                        enc_direct(e, (int)((u >> b) & 1));
                }
                if (u)
                    enc_bit(e, &m->sign[sign_context(scur, sprev, j, pl.stride)], r < 0, m);
                cur[j] = u < MAG_CAP ? (uint32_t)u : MAG_CAP;
                scur[j] = (int8_t)(r > 0) - (int8_t)(r < 0);
            }
        }
    }
    for (int s = 0; s < 5; s++)
        enc_shift_low(e);
    planes_free(&pl);
    return e->oom ? -1 : 0;
}

/* 0 on success, -1 no memory, -2 stream runs past its end */
ALWAYS_INLINE int decode_loop(Decoder *d, void *buf, size_t nz, size_t ny, size_t nx, int itemsize, int is_signed,
                              int pred, Model *m) {
    Planes pl;
    Geometry g = {{1, nx, nx * ny}};
    int bits = itemsize * 8;
    size_t i = 0, pos[3];
    int zero_row = 0;
    if (planes_init(&pl, ny, nx) < 0)
        return -1;
    for (pos[2] = 0; pos[2] < nz && !d->overrun; pos[2]++) {
        uint32_t *cur = pl.mag[pos[2] & 1], *prev = pl.mag[(pos[2] & 1) ^ 1];
        int8_t *scur = pl.sgn[pos[2] & 1], *sprev = pl.sgn[(pos[2] & 1) ^ 1];
        for (pos[1] = 0; pos[1] < ny; pos[1]++) {
            zero_row = dec_bit(d, &m->row[zero_row], m);
            if (zero_row) {
                size_t j = (pos[1] + 1) * pl.stride + 1;
                memset(cur + j, 0, nx * sizeof(uint32_t));
                memset(scur + j, 0, nx);
                if (pred == 0) { /* zero padding and background: the common case */
                    memset((uint8_t *)buf + i * (size_t)itemsize, 0, nx * (size_t)itemsize);
                    i += nx;
                } else {
                    for (pos[0] = 0; pos[0] < nx; pos[0]++, i++)
                        store(buf, i, itemsize, predict(buf, i, pos, &g, pred, itemsize, is_signed));
                }
                continue;
            }
            for (pos[0] = 0; pos[0] < nx; pos[0]++, i++) {
                size_t j = (pos[1] + 1) * pl.stride + pos[0] + 1;
                int q = activity(cur, prev, j, pl.stride), k = 0;
                Prob *bins = m->unary[q][nonzero_count(cur, prev, j, pl.stride)];
                uint64_t u = 0;
                int64_t r;
                while (k < bits && dec_bit(d, &bins[k < N_UNARY ? k : N_UNARY - 1], m))
                    k++;
                if (k >= 1) {
                    u = 1;
                    if (k >= 2) {
                        u = (u << 1) | (uint64_t)dec_bit(d, &m->mant[q >> 2][k], m);
                        if (k >= 3)
                            u = (u << 1) | (uint64_t)dec_bit(d, &m->mant2[q >> 2][2 * k + (int)(u & 1)], m);
                        for (int b = k - 4; b >= 0; b--)
                            u = (u << 1) | (uint64_t)dec_direct(d);
                    }
                }
                r = (int64_t)u;
                if (u && dec_bit(d, &m->sign[sign_context(scur, sprev, j, pl.stride)], m))
                    r = (int64_t)(0 - u);
                r = wrap((uint64_t)r, bits); /* a corrupt stream may code 2**(bits-1) as positive */
                store(buf, i, itemsize, predict(buf, i, pos, &g, pred, itemsize, is_signed) + (uint64_t)r);
                u = r < 0 ? 0 - (uint64_t)r : (uint64_t)r;
                cur[j] = u < MAG_CAP ? (uint32_t)u : MAG_CAP;
                scur[j] = (int8_t)(r > 0) - (int8_t)(r < 0);
            }
        }
    }
    planes_free(&pl);
    return d->overrun ? -2 : 0;
}

#define SPECIALISE(LOOP, CODER, BUF)                                                                         \
    switch (itemsize * 2 + (is_signed != 0)) {                                                               \
    case 2: return pred ? LOOP(CODER, BUF, nz, ny, nx, 1, 0, pred, m) : LOOP(CODER, BUF, nz, ny, nx, 1, 0, 0, m); \
    case 3: return pred ? LOOP(CODER, BUF, nz, ny, nx, 1, 1, pred, m) : LOOP(CODER, BUF, nz, ny, nx, 1, 1, 0, m); \
    case 4: return pred ? LOOP(CODER, BUF, nz, ny, nx, 2, 0, pred, m) : LOOP(CODER, BUF, nz, ny, nx, 2, 0, 0, m); \
    case 5: return pred ? LOOP(CODER, BUF, nz, ny, nx, 2, 1, pred, m) : LOOP(CODER, BUF, nz, ny, nx, 2, 1, 0, m); \
    case 8: return pred ? LOOP(CODER, BUF, nz, ny, nx, 4, 0, pred, m) : LOOP(CODER, BUF, nz, ny, nx, 4, 0, 0, m); \
    case 9: return pred ? LOOP(CODER, BUF, nz, ny, nx, 4, 1, pred, m) : LOOP(CODER, BUF, nz, ny, nx, 4, 1, 0, m); \
    case 16: return pred ? LOOP(CODER, BUF, nz, ny, nx, 8, 0, pred, m) : LOOP(CODER, BUF, nz, ny, nx, 8, 0, 0, m); \
    default: return pred ? LOOP(CODER, BUF, nz, ny, nx, 8, 1, pred, m) : LOOP(CODER, BUF, nz, ny, nx, 8, 1, 0, m); \
    }

static int encode_chunk(Encoder *e, const void *buf, size_t nz, size_t ny, size_t nx, int itemsize, int is_signed,
                        int pred, Model *m) {
    SPECIALISE(encode_loop, e, buf)
}

static int decode_chunk(Decoder *d, void *buf, size_t nz, size_t ny, size_t nx, int itemsize, int is_signed,
                        int pred, Model *m) {
    SPECIALISE(decode_loop, d, buf)
}

/* --- Python ------------------------------------------------------------------------- */

static int check_args(int itemsize, int rate_fast, int rate_slow, Py_ssize_t nz, Py_ssize_t ny, Py_ssize_t nx,
                      Py_ssize_t len) {
    if (itemsize != 1 && itemsize != 2 && itemsize != 4 && itemsize != 8) {
        PyErr_SetString(PyExc_ValueError, "itemsize must be 1, 2, 4 or 8");
        return -1;
    }
    if (rate_fast < 1 || rate_fast > 15 || rate_slow < 1 || rate_slow > 15) {
        PyErr_SetString(PyExc_ValueError, "adaptation rates must be in 1..15");
        return -1;
    }
    if (nz < 1 || ny < 1 || nx < 1 || len != nz * ny * nx * itemsize) {
        PyErr_SetString(PyExc_ValueError, "the buffer does not hold nz * ny * nx items");
        return -1;
    }
    return 0;
}

static PyObject *py_encode(PyObject *self, PyObject *args) {
    Py_buffer src;
    Py_ssize_t nz, ny, nx;
    int itemsize, is_signed, rate_fast, rate_slow, pred = -1, rc;
    Encoder e = {0, 0xFFFFFFFFu, 0, 1, NULL, 0, 0, 0};
    Model m;
    PyObject *out;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*(nnn)iiii|i", &src, &nz, &ny, &nx, &itemsize, &is_signed, &rate_fast, &rate_slow,
                          &pred))
        return NULL;
    if (check_args(itemsize, rate_fast, rate_slow, nz, ny, nx, src.len) < 0 || pred < -1 || pred >= N_PRED) {
        if (!PyErr_Occurred())
            PyErr_Format(PyExc_ValueError, "predictor %d is not in -1..%d", pred, N_PRED - 1);
        PyBuffer_Release(&src);
        return NULL;
    }
    model_init(&m, rate_fast, rate_slow);
    Py_BEGIN_ALLOW_THREADS
    if (pred < 0)
        pred = choose_predictor(src.buf, nz, ny, nx, itemsize, is_signed);
    rc = encode_chunk(&e, src.buf, nz, ny, nx, itemsize, is_signed, pred, &m);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&src);
    if (rc < 0) {
        free(e.out);
        return PyErr_NoMemory();
    }
    out = Py_BuildValue("iy#", pred, (const char *)e.out, (Py_ssize_t)e.pos);
    free(e.out);
    return out;
}

static PyObject *py_decode(PyObject *self, PyObject *args) {
    Py_buffer src, dst;
    Py_ssize_t nz, ny, nx;
    int itemsize, is_signed, rate_fast, rate_slow, pred, rc;
    Decoder d;
    Model m;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*w*(nnn)iiiii", &src, &dst, &nz, &ny, &nx, &itemsize, &is_signed, &pred,
                          &rate_fast, &rate_slow))
        return NULL;
    if (check_args(itemsize, rate_fast, rate_slow, nz, ny, nx, dst.len) < 0) {
        rc = 1;
    } else if (pred < 0 || pred >= N_PRED) {
        PyErr_Format(PyExc_ValueError, "predictor %d is not in 0..%d", pred, N_PRED - 1);
        rc = 1;
    } else if (src.len < 5 || ((const uint8_t *)src.buf)[0] != 0) {
        PyErr_SetString(PyExc_ValueError, "the coded stream is shorter than 5 bytes or does not start with 0");
        rc = 1;
    } else {
        d.in = src.buf;
        d.len = (size_t)src.len;
        d.pos = 1;
        d.overrun = 0;
        d.range = 0xFFFFFFFFu;
        d.code = 0;
        for (int s = 0; s < 4; s++)
            d.code = (d.code << 8) | d.in[d.pos++];
        model_init(&m, rate_fast, rate_slow);
        Py_BEGIN_ALLOW_THREADS
        rc = decode_chunk(&d, dst.buf, nz, ny, nx, itemsize, is_signed, pred, &m);
        Py_END_ALLOW_THREADS
        if (rc == -1)
            PyErr_NoMemory();
        else if (rc == -2)
            PyErr_Format(PyExc_ValueError, "the coded stream of %zd bytes ends before its last coefficient",
                         src.len);
        else if (d.pos != d.len) {
            PyErr_Format(PyExc_ValueError, "the coded stream has %zd bytes after its last coefficient",
                         (Py_ssize_t)(d.len - d.pos));
            rc = 1;
        }
    }
    PyBuffer_Release(&src);
    PyBuffer_Release(&dst);
    if (rc != 0)
        return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef METHODS[] = {
    {"encode", py_encode, METH_VARARGS,
     "encode(src, (nz, ny, nx), itemsize, signed, rate_fast, rate_slow, predictor=-1) -> (predictor, bytes); "
     "-1 chooses the predictor"},
    {"decode", py_decode, METH_VARARGS,
     "decode(coded, dst, (nz, ny, nx), itemsize, signed, predictor, rate_fast, rate_slow): fill dst"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef MODULE = {PyModuleDef_HEAD_INIT, "_coder", "Context-adaptive range coding of coefficients.",
                                    -1, METHODS};

PyMODINIT_FUNC PyInit__coder(void) { return PyModule_Create(&MODULE); }
