/* One fused 3-D Haar lifting cycle, instantiated per coefficient type pair by
 * _kernel.c, which defines before each inclusion:
 *   AT  approximation type (the input's integer type; int64 for 64-bit inputs)
 *   DT  detail type (wide enough that nothing overflows, or int64 with wrap-around)
 *   UT  the unsigned type of DT: sums and differences are done in it so that the
 *       64-bit case wraps modulo 2**64 with defined behaviour
 *   SFX a suffix for the instantiated function names
 * Layout: C-ordered (Z, Y, X, C), samples of one voxel's channels adjacent. The
 * arithmetic is that of haar.py's numpy reference: high = a - b,
 * low = b + (high >> 1) (arithmetic shift = floor), odd tails carried into low. */

#define CAT_(a, b) a##b
#define CAT(a, b) CAT_(a, b)
#define F(name) CAT(name, SFX)

static inline DT F(sub)(DT a, DT b) { return (DT)((UT)a - (UT)b); }
static inline DT F(add)(DT a, DT b) { return (DT)((UT)a + (UT)b); }

/* Row operations for a sample type T (AT on the approximation branch, DT elsewhere). */
#define ROW_OPS(T, TAG)                                                              \
    static void F(xsplit_##TAG)(const T *row, size_t X, size_t C, T *low, DT *high) \
    {                                                                                \
        size_t pairs = X / 2;                                                        \
        if (C == 1) {                                                                \
            for (size_t i = 0; i < pairs; i++) {                                     \
                DT h = F(sub)((DT)row[2 * i], (DT)row[2 * i + 1]);                   \
                high[i] = h;                                                         \
                low[i] = (T)F(add)((DT)row[2 * i + 1], (DT)(h >> 1));                \
            }                                                                        \
        } else {                                                                     \
            for (size_t i = 0; i < pairs; i++)                                       \
                for (size_t c = 0; c < C; c++) {                                     \
                    DT h = F(sub)((DT)row[2 * i * C + c], (DT)row[(2 * i + 1) * C + c]); \
                    high[i * C + c] = h;                                             \
                    low[i * C + c] = (T)F(add)((DT)row[(2 * i + 1) * C + c], (DT)(h >> 1)); \
                }                                                                    \
        }                                                                            \
        if (X % 2)                                                                   \
            memcpy(low + pairs * C, row + (X - 1) * C, C * sizeof(T));               \
    }                                                                                \
    static void F(pair_##TAG)(const T *a, const T *b, size_t n, T *low, DT *high)   \
    {                                                                                \
        for (size_t i = 0; i < n; i++) {                                             \
            DT h = F(sub)((DT)a[i], (DT)b[i]);                                       \
            high[i] = h;                                                             \
            low[i] = (T)F(add)((DT)b[i], (DT)(h >> 1));                              \
        }                                                                            \
    }                                                                                \
    static void F(xmerge_##TAG)(const T *low, const DT *high, size_t X, size_t C, T *row) \
    {                                                                                \
        size_t pairs = X / 2;                                                        \
        if (C == 1) {                                                                \
            for (size_t i = 0; i < pairs; i++) {                                     \
                DT b = F(sub)((DT)low[i], (DT)(high[i] >> 1));                       \
                row[2 * i] = (T)F(add)(high[i], b);                                  \
                row[2 * i + 1] = (T)b;                                               \
            }                                                                        \
        } else {                                                                     \
            for (size_t i = 0; i < pairs; i++)                                       \
                for (size_t c = 0; c < C; c++) {                                     \
                    DT h = high[i * C + c];                                          \
                    DT b = F(sub)((DT)low[i * C + c], (DT)(h >> 1));                 \
                    row[2 * i * C + c] = (T)F(add)(h, b);                            \
                    row[(2 * i + 1) * C + c] = (T)b;                                 \
                }                                                                    \
        }                                                                            \
        if (X % 2)                                                                   \
            memcpy(row + (X - 1) * C, low + pairs * C, C * sizeof(T));               \
    }                                                                                \
    static void F(unpair_##TAG)(const T *low, const DT *high, size_t n, T *a, T *b) \
    {                                                                                \
        for (size_t i = 0; i < n; i++) {                                             \
            DT odd = F(sub)((DT)low[i], (DT)(high[i] >> 1));                         \
            a[i] = (T)F(add)(high[i], odd);                                          \
            b[i] = (T)odd;                                                           \
        }                                                                            \
    }

ROW_OPS(AT, a)
ROW_OPS(DT, d)
#undef ROW_OPS

/* Band index b = 4*z + 2*y + x with 0 = low, 1 = high per axis; band 0 is the
 * approximation, bands 1..7 are the details in the order aad, ada, add, daa, dad,
 * dda, ddd. (y, x) sub-bands: 0 = aa (AT, low-x length), 1 = ad, 2 = da, 3 = dd. */

static int F(forward)(const size_t dims[4], const AT *src, AT *approx, DT *const det[7])
{
    const size_t Z = dims[0], Y = dims[1], X = dims[2], C = dims[3];
    const size_t Zl = (Z + 1) / 2, Yl = (Y + 1) / 2, Yh = Y / 2;
    const size_t nl = (X + 1) / 2 * C, nh = X / 2 * C; /* row lengths of x-low, x-high */
    const size_t row_len[4] = {nl, nh, nl, nh};
    const size_t ycount[2] = {Yl, Yh};
    AT *L[2][2];
    DT *H[2][2];
    AT *ya[2];       /* y-low of the x-low band, per z */
    DT *yd[2][3];    /* the other (y, x) sub-bands, per z */
    void *block = malloc((4 * nl + 2 * nl) * sizeof(AT) + (4 * nh + 6 * (nl > nh ? nl : nh)) * sizeof(DT) + 64);
    if (!block)
        return -1;
    char *p = (char *)block;
    for (int i = 0; i < 2; i++)
        for (int j = 0; j < 2; j++) {
            L[i][j] = (AT *)p; p += nl * sizeof(AT);
        }
    for (int i = 0; i < 2; i++) {
        ya[i] = (AT *)p; p += nl * sizeof(AT);
    }
    p = (char *)(((uintptr_t)p + 7) & ~(uintptr_t)7);
    for (int i = 0; i < 2; i++)
        for (int j = 0; j < 2; j++) {
            H[i][j] = (DT *)p; p += nh * sizeof(DT);
        }
    for (int i = 0; i < 2; i++)
        for (int j = 0; j < 3; j++) {
            yd[i][j] = (DT *)p; p += (nl > nh ? nl : nh) * sizeof(DT);
        }

    for (size_t zo = 0; zo < Zl; zo++) {
        const int nz = (2 * zo + 1 < Z) ? 2 : 1;
        for (size_t yo = 0; yo < Yl; yo++) {
            const int ny = (2 * yo + 1 < Y) ? 2 : 1;
            const AT *aa[2];
            const DT *other[2][3]; /* ad, da, dd */
            for (int iz = 0; iz < nz; iz++) {
                for (int iy = 0; iy < ny; iy++)
                    F(xsplit_a)(src + (((2 * zo + iz) * Y + 2 * yo + iy) * X) * C, X, C, L[iz][iy], H[iz][iy]);
                if (ny == 2) {
                    F(pair_a)(L[iz][0], L[iz][1], nl, ya[iz], yd[iz][1]);
                    F(pair_d)(H[iz][0], H[iz][1], nh, yd[iz][0], yd[iz][2]);
                    aa[iz] = ya[iz];
                    other[iz][0] = yd[iz][0];
                    other[iz][1] = yd[iz][1];
                    other[iz][2] = yd[iz][2];
                } else {
                    aa[iz] = L[iz][0];
                    other[iz][0] = H[iz][0];
                    other[iz][1] = other[iz][2] = NULL;
                }
            }
            /* z step: sub-band s of (y, x) goes to band s (z low) and 4 + s (z high). */
            for (int s = 0; s < 4; s++) {
                const int ychar = s >> 1;
                if (ychar && ny == 1)
                    continue;
                const size_t n = row_len[s];
                const size_t out_row = (zo * ycount[ychar] + yo) * n;
                if (s == 0) {
                    AT *lo = approx + out_row;
                    if (nz == 2)
                        F(pair_a)(aa[0], aa[1], n, lo, det[3] + out_row);
                    else
                        memcpy(lo, aa[0], n * sizeof(AT));
                } else {
                    DT *lo = det[s - 1] + out_row;
                    if (nz == 2)
                        F(pair_d)(other[0][s - 1], other[1][s - 1], n, lo, det[3 + s] + out_row);
                    else
                        memcpy(lo, other[0][s - 1], n * sizeof(DT));
                }
            }
        }
    }
    free(block);
    return 0;
}

static int F(inverse)(const size_t dims[4], const AT *approx, const DT *const det[7], AT *dst)
{
    const size_t Z = dims[0], Y = dims[1], X = dims[2], C = dims[3];
    const size_t Zl = (Z + 1) / 2, Yl = (Y + 1) / 2, Yh = Y / 2;
    const size_t nl = (X + 1) / 2 * C, nh = X / 2 * C;
    const size_t row_len[4] = {nl, nh, nl, nh};
    const size_t ycount[2] = {Yl, Yh};
    const size_t nmax = nl > nh ? nl : nh;
    AT *L[2][2];
    DT *H[2][2];
    AT *za[2];      /* (y, x) = aa rows after the z step, per z */
    DT *zd[2][3];   /* ad, da, dd rows after the z step, per z */
    void *block = malloc((4 * nl + 2 * nl) * sizeof(AT) + (4 * nh + 6 * nmax) * sizeof(DT) + 64);
    if (!block)
        return -1;
    char *p = (char *)block;
    for (int i = 0; i < 2; i++)
        for (int j = 0; j < 2; j++) {
            L[i][j] = (AT *)p; p += nl * sizeof(AT);
        }
    for (int i = 0; i < 2; i++) {
        za[i] = (AT *)p; p += nl * sizeof(AT);
    }
    p = (char *)(((uintptr_t)p + 7) & ~(uintptr_t)7);
    for (int i = 0; i < 2; i++)
        for (int j = 0; j < 2; j++) {
            H[i][j] = (DT *)p; p += nh * sizeof(DT);
        }
    for (int i = 0; i < 2; i++)
        for (int j = 0; j < 3; j++) {
            zd[i][j] = (DT *)p; p += nmax * sizeof(DT);
        }

    for (size_t zo = 0; zo < Zl; zo++) {
        const int nz = (2 * zo + 1 < Z) ? 2 : 1;
        for (size_t yo = 0; yo < Yl; yo++) {
            const int ny = (2 * yo + 1 < Y) ? 2 : 1;
            const AT *aa[2];
            const DT *other[2][3];
            for (int s = 0; s < 4; s++) {
                const int ychar = s >> 1;
                if (ychar && ny == 1)
                    continue;
                const size_t n = row_len[s];
                const size_t in_row = (zo * ycount[ychar] + yo) * n;
                if (s == 0) {
                    const AT *lo = approx + in_row;
                    if (nz == 2) {
                        F(unpair_a)(lo, det[3] + in_row, n, za[0], za[1]);
                        aa[0] = za[0];
                        aa[1] = za[1];
                    } else {
                        aa[0] = lo;
                    }
                } else {
                    const DT *lo = det[s - 1] + in_row;
                    if (nz == 2) {
                        F(unpair_d)(lo, det[3 + s] + in_row, n, zd[0][s - 1], zd[1][s - 1]);
                        other[0][s - 1] = zd[0][s - 1];
                        other[1][s - 1] = zd[1][s - 1];
                    } else {
                        other[0][s - 1] = lo;
                    }
                }
            }
            for (int iz = 0; iz < nz; iz++) {
                const AT *xl[2];
                const DT *xh[2];
                if (ny == 2) {
                    F(unpair_a)(aa[iz], other[iz][1], nl, L[iz][0], L[iz][1]);
                    F(unpair_d)(other[iz][0], other[iz][2], nh, H[iz][0], H[iz][1]);
                    xl[0] = L[iz][0]; xl[1] = L[iz][1];
                    xh[0] = H[iz][0]; xh[1] = H[iz][1];
                } else {
                    xl[0] = aa[iz];
                    xh[0] = other[iz][0];
                }
                for (int iy = 0; iy < ny; iy++)
                    F(xmerge_a)(xl[iy], xh[iy], X, C, dst + (((2 * zo + iz) * Y + 2 * yo + iy) * X) * C);
            }
        }
    }
    free(block);
    return 0;
}

#undef F
#undef CAT
#undef CAT_
