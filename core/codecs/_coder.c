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

/* Grow *buf (of *cap bytes) to hold at least need bytes, doubling; -1 when out of memory
 * (the buffer is then unchanged). Shared by the range coder's and the rANS bit writers. */
static int grow_buffer(uint8_t **buf, size_t *cap, size_t need) {
    if (need <= *cap)
        return 0;
    size_t grown_cap = need * 2 + 64;
    uint8_t *grown = realloc(*buf, grown_cap);
    if (!grown)
        return -1;
    *buf = grown;
    *cap = grown_cap;
    return 0;
}

static void enc_put(Encoder *e, uint8_t byte) {
    if (grow_buffer(&e->out, &e->cap, e->pos + 1) < 0) {
        e->oom = 1;
        return;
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
        /* selects, not branches: on noisy data the comparisons are unpredictable */
        int64_t lo = a < b ? a : b, hi = a < b ? b : a;
        uint64_t mid = (uint64_t)a + (uint64_t)b - (uint64_t)c;
        uint64_t v = c >= hi ? (uint64_t)lo : mid;
        v = c <= lo ? (uint64_t)hi : v;
        return v ^ flip;
    }
    if (has_p)
        return (uint64_t)load(buf, i - g->step[p], itemsize, is_signed);
    if (has_q)
        return (uint64_t)load(buf, i - g->step[q], itemsize, is_signed);
    return 0;
}

/* A row whose residuals are all zero: each value is its prediction (zero padding and
 * background without prediction: the common case, a memset). Shared by both decoders. */
ALWAYS_INLINE size_t decode_zero_row(void *buf, size_t i, size_t pos[3], size_t nx, const Geometry *g, int pred,
                                     int itemsize, int is_signed) {
    if (pred == 0) {
        memset((uint8_t *)buf + i * (size_t)itemsize, 0, nx * (size_t)itemsize);
        return i + nx;
    }
    for (pos[0] = 0; pos[0] < nx; pos[0]++, i++)
        store(buf, i, itemsize, predict(buf, i, pos, g, pred, itemsize, is_signed));
    return i;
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
                i = decode_zero_row(buf, i, pos, nx, &g, pred, itemsize, is_signed);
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

/* --- version 2: interleaved rANS over bit-length tokens ---------------------------------
 *
 * The same predictors and activity classes; each residual is one token (its bit length and,
 * from 3 bits on, the bit below the leading one) coded by two interleaved rANS states with
 * static per-chunk frequencies per activity class (its sum without W), and the rest of its bits and its sign
 * raw in a separate bit stream. The decoder's inner loop is one table look-up, one multiply
 * and at most one 16-bit refill per residual instead of one binary decision per bit. */

#define R_BITS 11                      /* frequency precision: every table sums to 2**11 */
#define R_M (1u << R_BITS)
#define R_L (1u << 16)                 /* the state's lower bound; refills are 16-bit words */
#define R_NCTX (N_ACT + 2)             /* activity classes, then the row flag by the previous row's */
#define R_ROW N_ACT
#define R_NTOK 128                     /* tokens of a 64-bit residual: 0..127 */

/* token of a magnitude: u itself below 4, else 2 * k - 2 + (bit k - 2 of u), k = bit length */
ALWAYS_INLINE int token_of(uint64_t u) {
    int k = bit_length(u);
    return u < 4 ? (int)u : 2 * k - 2 + (int)((u >> (k - 2)) & 1);
}

/* raw bits below a token's: 0 below token 4, else k - 2 */
ALWAYS_INLINE int token_raw_bits(int tok) { return tok < 4 ? 0 : (tok >> 1) - 1; }

ALWAYS_INLINE uint64_t token_base(int tok) {
    return tok < 4 ? (uint64_t)tok : (uint64_t)(2 | (tok & 1)) << ((tok >> 1) - 1);
}

/* a residual's m in version 2: its token's least magnitude, capped; the context then
 * waits for no raw bits */
static uint32_t TOKEN_M[R_NTOK];
static uint64_t TOKEN_BASE[R_NTOK];
static int TOKEN_BITS[R_NTOK]; /* raw bits and sign bit after the token: 0 for token 0 */

static void token_tables_init(void) {
    for (int k = 0; k < R_NTOK; k++) {
        TOKEN_BASE[k] = token_base(k);
        TOKEN_M[k] = token_base(k) < MAG_CAP ? (uint32_t)token_base(k) : MAG_CAP;
        TOKEN_BITS[k] = k ? token_raw_bits(k) + 1 : 0;
    }
}

/* the activity class's sum for every x of the current row: version 2 leaves W out (W is
 * the value just decoded; without it the row's contexts wait for nothing, 1.6x faster
 * decoding for 0.5% more bytes on Colin27) */
ALWAYS_INLINE void row_base(uint32_t *restrict base, const uint32_t *restrict cur, const uint32_t *restrict prev,
                            size_t j0, size_t nx, size_t stride) {
    for (size_t x = 0; x < nx; x++) {
        size_t j = j0 + x;
        base[x] = 2 * (cur[j - stride] + prev[j]) + cur[j - stride - 1] + cur[j - stride + 1] + prev[j - 1] +
                  prev[j + 1] + prev[j - stride] + prev[j + stride];
    }
}

ALWAYS_INLINE int activity_class(uint32_t a) {
    int b = bit_length(a);
    int q = b < 2 ? (int)a : 2 * b - 2 + (int)((a >> (b - 2)) & 1);
    return q < N_ACT ? q : N_ACT - 1;
}

typedef struct {
    uint8_t *buf;
    size_t pos, cap;
    uint64_t acc;
    int n;
    int oom;
} BitWriter;

static void bw_reserve(BitWriter *w, size_t extra) {
    if (!w->oom && grow_buffer(&w->buf, &w->cap, w->pos + extra) < 0)
        w->oom = 1;
}

/* n <= 56 bits of v, least significant first */
ALWAYS_INLINE void bw_put(BitWriter *w, uint64_t v, int n) {
    w->acc |= v << w->n;
    w->n += n;
    if (w->n >= 32) {
        bw_reserve(w, 4);
        if (w->oom)
            return;
        for (int s = 0; s < 4; s++)
            w->buf[w->pos++] = (uint8_t)(w->acc >> (8 * s));
        w->acc >>= 32;
        w->n -= 32;
    }
}

ALWAYS_INLINE void bw_put_long(BitWriter *w, uint64_t v, int n) {
    if (n > 32) {
        bw_put(w, v & 0xFFFFFFFFu, 32);
        bw_put(w, v >> 32, n - 32);
    } else {
        bw_put(w, v, n);
    }
}

static void bw_flush(BitWriter *w) {
    bw_reserve(w, 8);
    if (w->oom)
        return;
    while (w->n > 0) {
        w->buf[w->pos++] = (uint8_t)w->acc;
        w->acc >>= 8;
        w->n -= 8;
    }
    w->n = 0;
}

typedef struct {
    const uint8_t *in;
    size_t pos, len;
    uint64_t acc;
    int n;
    int overrun;
} BitReader;

ALWAYS_INLINE void br_refill(BitReader *r) {
    if (r->pos + 8 <= r->len) {
        uint64_t w;
        memcpy(&w, r->in + r->pos, 8);
#if __BYTE_ORDER__ != __ORDER_LITTLE_ENDIAN__
        w = __builtin_bswap64(w);
#endif
        r->acc |= w << r->n;
        r->pos += (size_t)((63 - r->n) >> 3);
        r->n |= 56;
    } else {
        while (r->n <= 56 && r->pos < r->len) {
            r->acc |= (uint64_t)r->in[r->pos++] << r->n;
            r->n += 8;
        }
    }
}

/* n <= 32 bits; past the end of the stream: zeros and the overrun flag. The refill is
 * unconditional (a few instructions; a branch on the fill level mispredicts) */
ALWAYS_INLINE uint64_t br_get(BitReader *r, int n) {
    br_refill(r);
    if (r->n < n) {
        r->overrun = 1;
        r->n = n;
    }
    uint64_t v = r->acc & ((1ull << n) - 1);
    r->acc >>= n;
    r->n -= n;
    return v;
}

ALWAYS_INLINE uint64_t br_get_long(BitReader *r, int n) {
    if (n > 32) {
        uint64_t lo = br_get(r, 32);
        return lo | br_get(r, n - 32) << 32;
    }
    return br_get(r, n);
}

/* Decoding tables: per context the token of every slot (a byte: the tables of a chunk's
 * contexts stay in the first-level cache) and per token frequency << 16 | start. An
 * absent context's tables are all 0: frequency 0, which no present token has. */
typedef struct {
    const uint8_t *tok[R_NCTX];
    const uint32_t *fs[R_NCTX];
    uint8_t *tokmem;
    uint32_t *fsmem;
} Tables;

typedef struct {
    uint32_t x[2];
    const uint8_t *in;
    size_t pos, len;
    int overrun;
} RansDecoder;

/* one symbol of context c from state x0 (then the states swap: symbol s is state s % 2's);
 * missing collects "the context is absent" */
#define RANS_GET(TOK, C)                                                                                     \
    do {                                                                                                     \
        uint32_t slot_ = x0 & (R_M - 1);                                                                     \
        (TOK) = t->tok[C][slot_];                                                                            \
        uint32_t e_ = t->fs[C][TOK];                                                                         \
        missing |= e_ == 0;                                                                                  \
        uint32_t x_ = (e_ >> 16) * (x0 >> R_BITS) + slot_ - (e_ & 0xFFFFu);                                  \
        if (x_ < R_L) {                                                                                      \
            if (rpos + 2 <= rlen) {                                                                          \
                x_ = (x_ << 16) | rin[rpos] | (uint32_t)rin[rpos + 1] << 8;                                  \
                rpos += 2;                                                                                   \
            } else {                                                                                         \
                d->overrun = 1;                                                                              \
                x_ = R_L;                                                                                    \
            }                                                                                                \
        }                                                                                                    \
        x0 = x1;                                                                                             \
        x1 = x_;                                                                                             \
    } while (0)

/* 0, -1 no memory, -2 the streams run past their ends, -3 a context absent from the tables.
 * The coder's state lives in locals here (the stores into buf could alias it otherwise). */
ALWAYS_INLINE int decode2_loop(RansDecoder *d, BitReader *br, const Tables *t, void *buf, size_t nz, size_t ny,
                               size_t nx, int itemsize, int is_signed, int pred) {
    Planes pl;
    Geometry g = {{1, nx, nx * ny}};
    int bits = itemsize * 8;
    size_t i = 0, pos[3];
    int zero_row = 0;
    uint32_t missing = 0, x0 = d->x[0], x1 = d->x[1];
    const uint8_t *rin = d->in;
    size_t rpos = d->pos, rlen = d->len;
    BitReader r = *br;
    uint32_t *base = malloc(nx * sizeof(uint32_t));
    if (!base || planes_init(&pl, ny, nx) < 0) {
        free(base);
        return -1;
    }
    for (pos[2] = 0; pos[2] < nz && !(d->overrun | r.overrun | missing); pos[2]++) {
        uint32_t *restrict cur = pl.mag[pos[2] & 1], *restrict prev = pl.mag[(pos[2] & 1) ^ 1];
        for (pos[1] = 0; pos[1] < ny; pos[1]++) {
            size_t j0 = (pos[1] + 1) * pl.stride + 1;
            int flag;
            RANS_GET(flag, R_ROW + zero_row);
            zero_row = flag;
            if (zero_row) {
                memset(cur + j0, 0, nx * sizeof(uint32_t));
                i = decode_zero_row(buf, i, pos, nx, &g, pred, itemsize, is_signed);
                continue;
            }
            row_base(base, cur, prev, j0, nx, pl.stride);
            for (pos[0] = 0; pos[0] < nx; pos[0]++, i++) {
                int tok;
                RANS_GET(tok, activity_class(base[pos[0]]));
                cur[j0 + pos[0]] = TOKEN_M[tok];
                /* no branch on tok != 0: token 0 reads 0 bits and makes r = 0 */
                int nbits = TOKEN_BITS[tok];
                uint64_t v = itemsize == 8 ? br_get_long(&r, nbits) : br_get(&r, nbits);
                uint64_t u = TOKEN_BASE[tok] | v >> 1;
                uint64_t res = (uint64_t)wrap(v & 1 ? 0 - u : u, bits);
                store(buf, i, itemsize, pred ? predict(buf, i, pos, &g, pred, itemsize, is_signed) + res : res);
            }
            if (missing)
                break;
        }
    }
    d->x[0] = x0;
    d->x[1] = x1;
    d->pos = rpos;
    *br = r;
    planes_free(&pl);
    free(base);
    if (missing)
        return -3;
    return d->overrun | br->overrun ? -2 : 0;
}

static int decode2_chunk(RansDecoder *d, BitReader *br, const Tables *t, void *buf, size_t nz, size_t ny, size_t nx,
                         int itemsize, int is_signed, int pred) {
    switch (itemsize * 2 + (is_signed != 0)) {
    case 2: return pred ? decode2_loop(d, br, t, buf, nz, ny, nx, 1, 0, pred) : decode2_loop(d, br, t, buf, nz, ny, nx, 1, 0, 0);
    case 3: return pred ? decode2_loop(d, br, t, buf, nz, ny, nx, 1, 1, pred) : decode2_loop(d, br, t, buf, nz, ny, nx, 1, 1, 0);
    case 4: return pred ? decode2_loop(d, br, t, buf, nz, ny, nx, 2, 0, pred) : decode2_loop(d, br, t, buf, nz, ny, nx, 2, 0, 0);
    case 5: return pred ? decode2_loop(d, br, t, buf, nz, ny, nx, 2, 1, pred) : decode2_loop(d, br, t, buf, nz, ny, nx, 2, 1, 0);
    case 8: return pred ? decode2_loop(d, br, t, buf, nz, ny, nx, 4, 0, pred) : decode2_loop(d, br, t, buf, nz, ny, nx, 4, 0, 0);
    case 9: return pred ? decode2_loop(d, br, t, buf, nz, ny, nx, 4, 1, pred) : decode2_loop(d, br, t, buf, nz, ny, nx, 4, 1, 0);
    case 16: return pred ? decode2_loop(d, br, t, buf, nz, ny, nx, 8, 0, pred) : decode2_loop(d, br, t, buf, nz, ny, nx, 8, 0, 0);
    default: return pred ? decode2_loop(d, br, t, buf, nz, ny, nx, 8, 1, pred) : decode2_loop(d, br, t, buf, nz, ny, nx, 8, 1, 0);
    }
}

/* Pass 1 of the encoder: every symbol (context << 8 | token, in coding order) and the raw bits. */
ALWAYS_INLINE int tokenise_loop(uint16_t *restrict syms, size_t *count, BitWriter *bw, const void *buf, size_t nz,
                                size_t ny, size_t nx, int itemsize, int is_signed, int pred) {
    Planes pl;
    Geometry g = {{1, nx, nx * ny}};
    int bits = itemsize * 8;
    size_t i = 0, s = 0, pos[3];
    int zero_row = 0;
    uint32_t *base = malloc(nx * sizeof(uint32_t));
    if (!base || planes_init(&pl, ny, nx) < 0) {
        free(base);
        return -1;
    }
    for (pos[2] = 0; pos[2] < nz; pos[2]++) {
        uint32_t *restrict cur = pl.mag[pos[2] & 1], *restrict prev = pl.mag[(pos[2] & 1) ^ 1];
        for (pos[1] = 0; pos[1] < ny; pos[1]++) {
            size_t j0 = (pos[1] + 1) * pl.stride + 1;
            int flag = 1;
            for (pos[0] = 0; pos[0] < nx && flag; pos[0]++)
                flag = wrap((uint64_t)load(buf, i + pos[0], itemsize, is_signed) -
                                predict(buf, i + pos[0], pos, &g, pred, itemsize, is_signed), bits) == 0;
            syms[s++] = (uint16_t)((R_ROW + zero_row) << 8 | flag);
            zero_row = flag;
            if (flag) {
                memset(cur + j0, 0, nx * sizeof(uint32_t));
                i += nx;
                continue;
            }
            row_base(base, cur, prev, j0, nx, pl.stride);
            for (pos[0] = 0; pos[0] < nx; pos[0]++, i++) {
                int64_t r = wrap((uint64_t)load(buf, i, itemsize, is_signed) -
                                     predict(buf, i, pos, &g, pred, itemsize, is_signed), bits);
                uint64_t u = r < 0 ? 0 - (uint64_t)r : (uint64_t)r;
                int tok = token_of(u);
                syms[s++] = (uint16_t)(activity_class(base[pos[0]]) << 8 | tok);
                if (tok) {
                    int nraw = token_raw_bits(tok);
                    uint64_t v = (u & ((1ull << nraw) - 1)) << 1 | (uint64_t)(r < 0);
                    if (itemsize == 8)
                        bw_put_long(bw, v, nraw + 1);
                    else
                        bw_put(bw, v, nraw + 1);
                }
                cur[j0 + pos[0]] = TOKEN_M[tok];
            }
        }
    }
    *count = s;
    planes_free(&pl);
    free(base);
    return bw->oom ? -1 : 0;
}

static int tokenise(uint16_t *syms, size_t *count, BitWriter *bw, const void *buf, size_t nz, size_t ny, size_t nx,
                    int itemsize, int is_signed, int pred) {
    switch (itemsize * 2 + (is_signed != 0)) {
    case 2: return tokenise_loop(syms, count, bw, buf, nz, ny, nx, 1, 0, pred);
    case 3: return tokenise_loop(syms, count, bw, buf, nz, ny, nx, 1, 1, pred);
    case 4: return tokenise_loop(syms, count, bw, buf, nz, ny, nx, 2, 0, pred);
    case 5: return tokenise_loop(syms, count, bw, buf, nz, ny, nx, 2, 1, pred);
    case 8: return tokenise_loop(syms, count, bw, buf, nz, ny, nx, 4, 0, pred);
    case 9: return tokenise_loop(syms, count, bw, buf, nz, ny, nx, 4, 1, pred);
    case 16: return tokenise_loop(syms, count, bw, buf, nz, ny, nx, 8, 0, pred);
    default: return tokenise_loop(syms, count, bw, buf, nz, ny, nx, 8, 1, pred);
    }
}

/* counts of one context -> frequencies summing to R_M, every counted token at least 1 */
static void normalise(const uint32_t *count, uint32_t *freq, int ntok) {
    uint64_t total = 0;
    int64_t sum = 0;
    for (int k = 0; k < ntok; k++)
        total += count[k];
    for (int k = 0; k < ntok; k++) {
        freq[k] = count[k] ? (uint32_t)((uint64_t)count[k] * R_M / total) : 0;
        if (count[k] && freq[k] == 0)
            freq[k] = 1;
        sum += freq[k];
    }
    while (sum != R_M) { /* the rounding goes to (or comes from) the most frequent token */
        int top = 0;
        for (int k = 1; k < ntok; k++)
            if (freq[k] > freq[top])
                top = k;
        int64_t change = R_M - sum;
        if ((int64_t)freq[top] + change < 1)
            change = 1 - (int64_t)freq[top];
        freq[top] = (uint32_t)((int64_t)freq[top] + change);
        sum += change;
    }
}

ALWAYS_INLINE void put_varint(uint8_t *out, size_t *pos, uint32_t v) {
    while (v >= 128) {
        out[(*pos)++] = (uint8_t)(v | 128);
        v >>= 7;
    }
    out[(*pos)++] = (uint8_t)v;
}

/* The version-2 payload: tables, the rANS stream's length and words, the raw bits. NULL: no memory. */
static uint8_t *encode2(const void *buf, size_t nz, size_t ny, size_t nx, int itemsize, int is_signed, int pred,
                        size_t *out_len) {
    size_t n = nz * ny * nx, nsym = 0;
    uint16_t *syms = malloc((n + nz * ny) * sizeof(uint16_t));
    uint32_t(*count)[R_NTOK] = calloc(R_NCTX, sizeof *count);
    uint32_t(*freq)[R_NTOK] = calloc(R_NCTX, sizeof *freq);
    uint32_t(*start)[R_NTOK] = calloc(R_NCTX, sizeof *start);
    BitWriter bw = {NULL, 0, 0, 0, 0, 0};
    uint8_t *out = NULL, *words = NULL;
    if (!syms || !count || !freq || !start || tokenise(syms, &nsym, &bw, buf, nz, ny, nx, itemsize, is_signed, pred) < 0)
        goto done;
    bw_flush(&bw);
    if (bw.oom)
        goto done;
    for (size_t s = 0; s < nsym; s++)
        count[syms[s] >> 8][syms[s] & 0xFF]++;
    /* tables: a 64-bit mask of the present contexts, then per present context its token
     * count and the frequencies as LEB128 varints */
    size_t table_cap = 8 + R_NCTX * (1 + R_NTOK * 2), tpos = 8;
    uint64_t mask = 0;
    /* words: at most one per symbol, plus the two final states */
    size_t wcap = 2 * nsym + 8, wpos = wcap;
    out = malloc(table_cap + 4 + wcap + bw.pos);
    words = malloc(wcap);
    if (!out || !words) {
        free(out);
        out = NULL;
        goto done;
    }
    for (int c = 0; c < R_NCTX; c++) {
        int ntok = 0;
        for (int k = 0; k < R_NTOK; k++)
            if (count[c][k])
                ntok = k + 1;
        if (!ntok)
            continue;
        mask |= 1ull << c;
        normalise(count[c], freq[c], ntok);
        out[tpos++] = (uint8_t)ntok;
        for (int k = 0, cum = 0; k < ntok; cum += (int)freq[c][k], k++) {
            start[c][k] = (uint32_t)cum;
            put_varint(out, &tpos, freq[c][k]);
        }
    }
    for (int s = 0; s < 8; s++)
        out[s] = (uint8_t)(mask >> (8 * s));
    {
        /* symbol s is coded by state s % 2; rANS codes in reverse, words pushed back to front */
        uint32_t x[2] = {R_L, R_L};
        for (size_t s = nsym; s-- > 0;) {
            int c = syms[s] >> 8, k = syms[s] & 0xFF;
            uint32_t f = freq[c][k], *st = &x[s & 1];
            if ((uint64_t)*st >= (uint64_t)f << (32 - R_BITS)) {
                words[--wpos] = (uint8_t)(*st >> 8);
                words[--wpos] = (uint8_t)*st;
                *st >>= 16;
            }
            *st = ((*st / f) << R_BITS) + (*st % f) + start[c][k];
        }
        for (int b = 1; b >= 0; b--) {
            wpos -= 4;
            for (int q = 0; q < 4; q++)
                words[wpos + q] = (uint8_t)(x[b] >> (8 * q));
        }
    }
    {
        size_t wlen = wcap - wpos, o = tpos;
        for (int q = 0; q < 4; q++)
            out[o++] = (uint8_t)(wlen >> (8 * q));
        memcpy(out + o, words + wpos, wlen);
        o += wlen;
        memcpy(out + o, bw.buf, bw.pos);
        *out_len = o + bw.pos;
    }
done:
    free(syms);
    free(count);
    free(freq);
    free(start);
    free(bw.buf);
    free(words);
    return out;
}

ALWAYS_INLINE uint32_t get_varint(const uint8_t *in, size_t *pos, size_t len, int *bad) {
    uint32_t v = 0;
    for (int shift = 0; shift < 21; shift += 7) {
        if (*pos >= len) {
            *bad = 1;
            return 0;
        }
        uint8_t b = in[(*pos)++];
        v |= (uint32_t)(b & 127) << shift;
        if (!(b & 128))
            return v;
    }
    *bad = 1;
    return 0;
}

static void tables_free(Tables *t) {
    free(t->tokmem);
    free(t->fsmem);
}

/* Parse the tables; 0, or a message for a malformed stream (then nothing is allocated). */
static const char *read_tables(Tables *t, const uint8_t *in, size_t len, size_t *pos, int bits) {
    uint64_t mask = 0;
    int present = 0, bad = 0;
    memset(t, 0, sizeof *t);
    if (len < 8)
        return "the stream is shorter than its context mask";
    for (int s = 0; s < 8; s++)
        mask |= (uint64_t)in[s] << (8 * s);
    if (mask >> R_NCTX)
        return "the context mask names contexts beyond the last";
    for (int c = 0; c < R_NCTX; c++)
        present += (int)((mask >> c) & 1);
    t->tokmem = calloc((size_t)(present + 1) * R_M, 1);
    t->fsmem = calloc((size_t)(present + 1) * R_NTOK, sizeof(uint32_t));
    if (!t->tokmem || !t->fsmem) {
        tables_free(t);
        return "";
    }
    for (int c = 0; c < R_NCTX; c++) {
        t->tok[c] = t->tokmem + (size_t)present * R_M;
        t->fs[c] = t->fsmem + (size_t)present * R_NTOK;
    }
    *pos = 8;
    for (int c = 0, slot = 0; c < R_NCTX; c++, slot += (int)((mask >> c) & 1)) {
        if (!((mask >> c) & 1))
            continue;
        uint8_t *tok = t->tokmem + (size_t)slot * R_M;
        uint32_t *fs = t->fsmem + (size_t)slot * R_NTOK, cum = 0;
        int ntok = *pos < len ? in[(*pos)++] : (bad = 1, 0);
        int most = c >= R_ROW ? 2 : 2 * bits;
        if (bad || ntok < 1 || ntok > most) {
            tables_free(t);
            return bad ? "the stream ends inside its tables" : "a table has more tokens than its context can code";
        }
        for (int k = 0; k < ntok; k++) {
            uint32_t f = get_varint(in, pos, len, &bad);
            if (bad || f > R_M - cum) {
                tables_free(t);
                return bad ? "the stream ends inside its tables" : "a table's frequencies sum to more than 2048";
            }
            memset(tok + cum, k, f);
            fs[k] = f ? f << 16 | cum : 0;
            cum += f;
        }
        if (cum != R_M) {
            tables_free(t);
            return "a table's frequencies do not sum to 2048";
        }
        t->tok[c] = tok;
        t->fs[c] = fs;
    }
    return NULL;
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

static PyObject *py_encode_rans(PyObject *self, PyObject *args) {
    Py_buffer src;
    Py_ssize_t nz, ny, nx;
    int itemsize, is_signed, pred = -1;
    uint8_t *coded = NULL;
    size_t len = 0;
    PyObject *out;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*(nnn)ii|i", &src, &nz, &ny, &nx, &itemsize, &is_signed, &pred))
        return NULL;
    if (check_args(itemsize, 1, 1, nz, ny, nx, src.len) < 0 || pred < -1 || pred >= N_PRED) {
        if (!PyErr_Occurred())
            PyErr_Format(PyExc_ValueError, "predictor %d is not in -1..%d", pred, N_PRED - 1);
        PyBuffer_Release(&src);
        return NULL;
    }
    Py_BEGIN_ALLOW_THREADS
    if (pred < 0)
        pred = choose_predictor(src.buf, nz, ny, nx, itemsize, is_signed);
    coded = encode2(src.buf, nz, ny, nx, itemsize, is_signed, pred, &len);
    Py_END_ALLOW_THREADS
    PyBuffer_Release(&src);
    if (!coded)
        return PyErr_NoMemory();
    out = Py_BuildValue("iy#", pred, (const char *)coded, (Py_ssize_t)len);
    free(coded);
    return out;
}

/* the version-2 payload's parts checked and decoded; NULL, or a message (and rc: 1 corrupt, -1 no memory) */
static const char *decode_rans(const uint8_t *in, size_t len, void *dst, size_t nz, size_t ny, size_t nx,
                               int itemsize, int is_signed, int pred, int *rc) {
    Tables t;
    size_t pos = 0, wlen = 0;
    const char *why = read_tables(&t, in, len, &pos, itemsize * 8);
    *rc = 1;
    if (why) {
        if (!*why)
            *rc = -1;
        return why;
    }
    if (len - pos < 4) {
        tables_free(&t);
        return "the stream ends before the length of its rANS words";
    }
    for (int q = 0; q < 4; q++)
        wlen |= (size_t)in[pos + q] << (8 * q);
    pos += 4;
    if (wlen < 8 || wlen % 2 || wlen > len - pos) {
        tables_free(&t);
        return "the rANS words' length is odd, under 8 or past the stream's end";
    }
    RansDecoder d = {{0, 0}, in + pos, 8, wlen, 0};
    BitReader br = {in + pos + wlen, 0, len - pos - wlen, 0, 0, 0};
    for (int b = 0; b < 2; b++)
        for (int q = 0; q < 4; q++)
            d.x[b] |= (uint32_t)d.in[4 * b + q] << (8 * q);
    if (d.x[0] < R_L || d.x[1] < R_L) {
        tables_free(&t);
        return "a rANS state starts below 2**16";
    }
    int r;
    Py_BEGIN_ALLOW_THREADS
    r = decode2_chunk(&d, &br, &t, dst, nz, ny, nx, itemsize, is_signed, pred);
    Py_END_ALLOW_THREADS
    tables_free(&t);
    if (r == -1) {
        *rc = -1;
        return "";
    }
    if (r == -3)
        return "a value's context has no table";
    if (r == -2)
        return "the stream ends before its last coefficient";
    size_t used = br.pos * 8 - (size_t)br.n; /* raw bits consumed */
    if (d.pos != d.len || (d.x[0] != R_L || d.x[1] != R_L))
        return "the rANS words do not end where the last coefficient does";
    if ((used + 7) / 8 != br.len)
        return "it has bytes after its last coefficient (its raw bits end earlier)";
    *rc = 0;
    return NULL;
}

static PyObject *py_decode_rans(PyObject *self, PyObject *args) {
    Py_buffer src, dst;
    Py_ssize_t nz, ny, nx;
    int itemsize, is_signed, pred, rc = 1;
    const char *why = NULL;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*w*(nnn)iii", &src, &dst, &nz, &ny, &nx, &itemsize, &is_signed, &pred))
        return NULL;
    if (check_args(itemsize, 1, 1, nz, ny, nx, dst.len) < 0) {
        rc = 1;
    } else if (pred < 0 || pred >= N_PRED) {
        PyErr_Format(PyExc_ValueError, "predictor %d is not in 0..%d", pred, N_PRED - 1);
    } else {
        why = decode_rans(src.buf, (size_t)src.len, dst.buf, nz, ny, nx, itemsize, is_signed, pred, &rc);
        if (rc == -1)
            PyErr_NoMemory();
        else if (rc == 1)
            PyErr_Format(PyExc_ValueError, "the coded stream of %zd bytes: %s", src.len, why);
    }
    PyBuffer_Release(&src);
    PyBuffer_Release(&dst);
    if (rc != 0)
        return NULL;
    Py_RETURN_NONE;
}

static PyMethodDef METHODS[] = {
    {"encode_rans", py_encode_rans, METH_VARARGS,
     "encode_rans(src, (nz, ny, nx), itemsize, signed, predictor=-1) -> (predictor, bytes): a version-2 payload; "
     "-1 chooses the predictor"},
    {"decode_rans", py_decode_rans, METH_VARARGS,
     "decode_rans(coded, dst, (nz, ny, nx), itemsize, signed, predictor): fill dst from a version-2 payload"},
    {"encode", py_encode, METH_VARARGS,
     "encode(src, (nz, ny, nx), itemsize, signed, rate_fast, rate_slow, predictor=-1) -> (predictor, bytes); "
     "-1 chooses the predictor"},
    {"decode", py_decode, METH_VARARGS,
     "decode(coded, dst, (nz, ny, nx), itemsize, signed, predictor, rate_fast, rate_slow): fill dst"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef MODULE = {PyModuleDef_HEAD_INIT, "_coder", "Context-adaptive range coding of coefficients.",
                                    -1, METHODS};

PyMODINIT_FUNC PyInit__coder(void) {
    token_tables_init();
    return PyModule_Create(&MODULE);
}
