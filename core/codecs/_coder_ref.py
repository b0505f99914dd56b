"""Pure-Python decoders of the ``haarvol-coef`` payloads (version 1, the binary range
coder: :func:`decode`; version 2, interleaved rANS: :func:`decode_rans`), written from
``docs/FORMAT.md`` alone: they check that the document specifies the bit streams, and they
read stores where the compiled :mod:`haarvol.codecs._coder` is missing (slowly: microseconds
per value). Same interfaces as ``_coder.decode`` and ``_coder.decode_rans``."""

from __future__ import annotations

from typing import Any, Literal

N_ACT, N_NONZERO, N_UNARY, N_MANT, N_MANT2, N_SIGN = 32, 4, 24, 65, 130, 27
MAG_CAP = 65535
# predictor -> the two neighbour axes (0 = x/W, 1 = y/N, 2 = z/U), None where absent
PRED_AXES = ((None, None), (0, 1), (0, 2), (1, 2), (0, None), (1, None), (2, None))
# the coefficients' memoryview format by (itemsize, signed)
_FORMATS: dict[tuple[int, bool], Literal["b", "B", "h", "H", "i", "I", "q", "Q"]] = {
    (1, True): "b", (1, False): "B", (2, True): "h", (2, False): "H",
    (4, True): "i", (4, False): "I", (8, True): "q", (8, False): "Q"}


class _Stream:
    """The range decoder with the two-rate probabilities of every context."""

    def __init__(self, data: memoryview, rate_fast: int, rate_slow: int) -> None:
        if len(data) < 5 or data[0] != 0:
            raise ValueError("the coded stream is shorter than 5 bytes or does not start with 0")
        self.data, self.pos = data, 5
        self.code = int.from_bytes(bytes(data[1:5]), "big")
        self.range = 0xFFFFFFFF
        self.rates = rate_fast, rate_slow
        self.overrun = False

    def _normalise(self) -> None:
        while self.range < 1 << 24:
            self.range = (self.range << 8) & 0xFFFFFFFF
            if self.pos < len(self.data):
                byte = self.data[self.pos]
                self.pos += 1
            else:
                byte, self.overrun = 0, True
            self.code = ((self.code << 8) | byte) & 0xFFFFFFFF

    def bit(self, prob: list[int]) -> int:
        bound = (self.range >> 16) * ((prob[0] + prob[1]) >> 1)
        fast, slow = self.rates
        if self.code < bound:
            self.range = bound
            prob[0] += (65536 - prob[0]) >> fast
            prob[1] += (65536 - prob[1]) >> slow
            bit = 0
        else:
            self.code -= bound
            self.range -= bound
            prob[0] -= prob[0] >> fast
            prob[1] -= prob[1] >> slow
            bit = 1
        self._normalise()
        return bit

    def direct(self) -> int:
        self.range >>= 1
        bit = 0
        if self.code >= self.range:
            self.code -= self.range
            bit = 1
        self._normalise()
        return bit


def _predict(out: memoryview, steps: tuple[int, int, int], predictor: int, i: int, pos: tuple[int, int, int]) -> int:
    """The prediction of value ``i`` at ``pos`` (x, y, z) from the values already decoded."""
    p, q = PRED_AXES[predictor]
    if p is not None and q is not None and pos[p] > 0 and pos[q] > 0:
        a, b, c = out[i - steps[p]], out[i - steps[q]], out[i - steps[p] - steps[q]]
        lo, hi = min(a, b), max(a, b)
        return lo if c >= hi else hi if c <= lo else a + b - c
    if p is not None and pos[p] > 0:
        return out[i - steps[p]]
    if q is not None and pos[q] > 0:
        return out[i - steps[q]]
    return 0


def _put(out: memoryview, i: int, value: int, bits: int, is_signed: int) -> None:
    """Store ``value`` mod 2**bits, as the dtype's integer."""
    value &= (1 << bits) - 1
    out[i] = (value ^ 1 << (bits - 1)) - (1 << (bits - 1)) if is_signed else value


def _contexts(count: int) -> list[list[int]]:
    return [[32768, 32768] for _ in range(count)]


def decode(coded: Any, dst: Any, shape: tuple[int, int, int], itemsize: int, is_signed: int, predictor: int,
           rate_fast: int, rate_slow: int) -> None:
    """Fill ``dst`` (a writable buffer of ``nz * ny * nx`` items) from ``coded``."""
    nz, ny, nx = shape
    bits = itemsize * 8
    if itemsize not in (1, 2, 4, 8):
        raise ValueError("itemsize must be 1, 2, 4 or 8")
    out = memoryview(dst).cast("B").cast(_FORMATS[itemsize, bool(is_signed)])
    if len(out) != nz * ny * nx:
        raise ValueError("the buffer does not hold nz * ny * nx items")
    if not 0 <= predictor < len(PRED_AXES):
        raise ValueError(f"predictor {predictor} is not in 0..{len(PRED_AXES) - 1}")
    stream = _Stream(memoryview(coded).cast("B"), rate_fast, rate_slow)
    unary = [[_contexts(N_UNARY) for _ in range(N_NONZERO)] for _ in range(N_ACT)]
    mant = [_contexts(N_MANT) for _ in range(N_ACT // 4)]
    mant2 = [_contexts(N_MANT2) for _ in range(N_ACT // 4)]
    sign, row = _contexts(N_SIGN), _contexts(2)
    steps = (1, nx, nx * ny)
    mask, half = (1 << bits) - 1, 1 << (bits - 1)
    mags: dict[tuple[int, int, int], int] = {}  # m of coded positions (absent: 0)
    signs: dict[tuple[int, int, int], int] = {}

    def m(z: int, y: int, x: int) -> int:
        return mags.get((z, y, x), 0) if 0 <= x < nx and 0 <= y < ny else 0

    def s(z: int, y: int, x: int) -> int:
        return signs.get((z, y, x), 0)

    def predict(i: int, pos: tuple[int, int, int]) -> int:
        return _predict(out, steps, predictor, i, pos)

    def put(i: int, value: int) -> None:
        _put(out, i, value, bits, is_signed)

    zero_row = 0
    i = 0
    for z in range(nz):
        for y in range(ny):
            zero_row = stream.bit(row[zero_row])
            for x in range(nx):
                pos = (x, y, z)
                if zero_row:
                    put(i, predict(i, pos))
                    i += 1
                    continue
                a = (2 * (m(z, y, x - 1) + m(z, y - 1, x) + m(z - 1, y, x)) + m(z, y - 1, x - 1) + m(z, y - 1, x + 1)
                     + m(z - 1, y, x - 1) + m(z - 1, y, x + 1) + m(z - 1, y - 1, x) + m(z - 1, y + 1, x))
                b = a.bit_length()
                q = a if a < 2 else min(N_ACT - 1, 2 * b - 2 + ((a >> (b - 2)) & 1))
                bins = unary[q][(m(z, y, x - 1) != 0) + (m(z, y - 1, x) != 0) + (m(z - 1, y, x) != 0)]
                k = 0
                while k < bits and stream.bit(bins[min(k, N_UNARY - 1)]):
                    k += 1
                u = 0
                if k >= 1:
                    u = 1
                    if k >= 2:
                        u = (u << 1) | stream.bit(mant[q >> 2][k])
                        if k >= 3:
                            u = (u << 1) | stream.bit(mant2[q >> 2][2 * k + (u & 1)])
                        for _ in range(k - 3):
                            u = (u << 1) | stream.direct()
                r = u
                if u and stream.bit(sign[9 * (s(z - 1, y, x) + 1) + 3 * (s(z, y, x - 1) + 1) + (s(z, y - 1, x) + 1)]):
                    r = -u
                r = ((r & mask) ^ half) - half
                put(i, predict(i, pos) + r)
                mags[(z, y, x)] = min(abs(r), MAG_CAP)
                signs[(z, y, x)] = (r > 0) - (r < 0)
                i += 1
        if stream.overrun:
            break
    if stream.overrun:
        raise ValueError(f"the coded stream of {len(stream.data)} bytes ends before its last coefficient")
    if stream.pos != len(stream.data):
        raise ValueError(f"the coded stream has {len(stream.data) - stream.pos} bytes after its last coefficient")


R_BITS, R_NCTX, R_ROW = 11, N_ACT + 2, N_ACT


def _token_base(token: int) -> int:
    return token if token < 4 else (2 | (token & 1)) << ((token >> 1) - 1)


def _tables(data: memoryview, bits: int) -> tuple[dict[int, tuple[list[int], list[int]]], int]:
    """Each present context's (token of every slot, frequency << 16 | start of every token),
    and the offset after the tables."""
    if len(data) < 8:
        raise ValueError("the stream is shorter than its context mask")
    mask, pos = int.from_bytes(bytes(data[:8]), "little"), 8
    if mask >> R_NCTX:
        raise ValueError("the context mask names contexts beyond the last")
    tables = {}
    for c in range(R_NCTX):
        if not mask >> c & 1:
            continue
        if pos >= len(data):
            raise ValueError("the stream ends inside its tables")
        ntok, pos = data[pos], pos + 1
        if not 1 <= ntok <= (2 if c >= R_ROW else 2 * bits):
            raise ValueError("a table has more tokens than its context can code")
        slots: list[int] = []
        fs = []
        for k in range(ntok):
            f = shift = 0
            while True:  # LEB128, at most 3 bytes
                if pos >= len(data) or shift > 14:
                    raise ValueError("the stream ends inside its tables")
                byte, pos = data[pos], pos + 1
                f |= (byte & 127) << shift
                shift += 7
                if byte < 128:
                    break
            if f > (1 << R_BITS) - len(slots):
                raise ValueError(f"a table's frequencies sum to more than {1 << R_BITS}")
            fs.append(f << 16 | len(slots) if f else 0)
            slots += [k] * f
        if len(slots) != 1 << R_BITS:
            raise ValueError(f"a table's frequencies do not sum to {1 << R_BITS}")
        tables[c] = slots, fs
    return tables, pos


def decode_rans(coded: Any, dst: Any, shape: tuple[int, int, int], itemsize: int, is_signed: int,
                predictor: int) -> None:
    """Fill ``dst`` (a writable buffer of ``nz * ny * nx`` items) from a version-2 payload."""
    nz, ny, nx = shape
    if itemsize not in (1, 2, 4, 8):
        raise ValueError("itemsize must be 1, 2, 4 or 8")
    bits = itemsize * 8
    out = memoryview(dst).cast("B").cast(_FORMATS[itemsize, bool(is_signed)])
    if len(out) != nz * ny * nx:
        raise ValueError("the buffer does not hold nz * ny * nx items")
    if not 0 <= predictor < len(PRED_AXES):
        raise ValueError(f"predictor {predictor} is not in 0..{len(PRED_AXES) - 1}")
    data = memoryview(coded).cast("B")
    try:
        _decode_rans(data, out, shape, bits, is_signed, predictor)
    except ValueError as exc:
        if str(exc).startswith("the coded stream"):
            raise
        raise ValueError(f"the coded stream of {len(data)} bytes: {exc}") from None


def _decode_rans(data: memoryview, out: memoryview, shape: tuple[int, int, int], bits: int, is_signed: int,
                 predictor: int) -> None:
    nz, ny, nx = shape
    tables, pos = _tables(data, bits)
    if len(data) - pos < 4:
        raise ValueError("the stream ends before the length of its rANS words")
    wlen, pos = int.from_bytes(bytes(data[pos:pos + 4]), "little"), pos + 4
    if wlen < 8 or wlen % 2 or wlen > len(data) - pos:
        raise ValueError("the rANS words' length is odd, under 8 or past the stream's end")
    words, raw = bytes(data[pos:pos + wlen]), bytes(data[pos + wlen:])
    state = [int.from_bytes(words[0:4], "little"), int.from_bytes(words[4:8], "little")]
    if min(state) < 1 << 16:
        raise ValueError("a rANS state starts below 2**16")
    wpos, raw_value, raw_used = 8, int.from_bytes(raw, "little"), 0
    nsym = 0

    def symbol(context: int) -> int:
        nonlocal wpos, nsym
        if context not in tables:
            raise ValueError("a value's context has no table")
        slots, fs = tables[context]
        x = state[nsym & 1]
        slot = x & ((1 << R_BITS) - 1)
        token = slots[slot]
        x = (fs[token] >> 16) * (x >> R_BITS) + slot - (fs[token] & 0xFFFF)
        if x < 1 << 16:
            if wpos + 2 > len(words):
                raise ValueError("the stream ends before its last coefficient")
            x, wpos = x << 16 | int.from_bytes(words[wpos:wpos + 2], "little"), wpos + 2
        state[nsym & 1] = x
        nsym += 1
        return token

    def take(n: int) -> int:
        nonlocal raw_used
        if raw_used + n > 8 * len(raw):
            raise ValueError("the stream ends before its last coefficient")
        value = raw_value >> raw_used & ((1 << n) - 1)
        raw_used += n
        return value

    steps, mask, half = (1, nx, nx * ny), (1 << bits) - 1, 1 << (bits - 1)
    mags: dict[tuple[int, int, int], int] = {}

    def m(z: int, y: int, x: int) -> int:
        return mags.get((z, y, x), 0) if 0 <= x < nx and 0 <= y < ny else 0

    def predict(i: int, position: tuple[int, int, int]) -> int:
        return _predict(out, steps, predictor, i, position)

    def put(i: int, value: int) -> None:
        _put(out, i, value, bits, is_signed)

    zero_row, i = 0, 0
    for z in range(nz):
        for y in range(ny):
            zero_row = symbol(R_ROW + zero_row)
            for x in range(nx):
                r = 0
                if not zero_row:
                    a = (2 * (m(z, y - 1, x) + m(z - 1, y, x)) + m(z, y - 1, x - 1) + m(z, y - 1, x + 1)
                         + m(z - 1, y, x - 1) + m(z - 1, y, x + 1) + m(z - 1, y - 1, x) + m(z - 1, y + 1, x))
                    b = a.bit_length()
                    token = symbol(a if a < 2 else min(N_ACT - 1, 2 * b - 2 + ((a >> (b - 2)) & 1)))
                    mags[(z, y, x)] = min(_token_base(token), MAG_CAP)
                    if token:
                        v = take(1 + (0 if token < 4 else (token >> 1) - 1))
                        u = _token_base(token) | v >> 1
                        r = ((-u if v & 1 else u) & mask ^ half) - half
                put(i, predict(i, (x, y, z)) + r)
                i += 1
    if wpos != len(words) or state != [1 << 16, 1 << 16]:
        raise ValueError("the rANS words do not end where the last coefficient does")
    if (raw_used + 7) // 8 != len(raw):
        raise ValueError(f"the coded stream of {len(data)} bytes: it has bytes after its last coefficient "
                         "(its raw bits end earlier)")
