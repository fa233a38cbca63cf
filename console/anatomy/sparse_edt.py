"""Exact Euclidean distance transforms evaluated only where the two-level field needs them.

Both transforms below are the separable algorithm of :mod:`console.anatomy.edt` (1-D
nearest-feature distance along i, then the Felzenszwalb–Huttenlocher lower envelope of
parabolas along j, then along k: its :func:`~console.anatomy.edt.envelope_at`, each line in
float64; between passes the values the full kernel keeps in float32, see below for pass 1), in
the same pass order and arithmetic, so that wherever they produce a value it is the value the
full kernel produces (the same winning parabola, or one of equal value). They differ only in
*where* they evaluate:

* :func:`coarse_squared_edt` — the squared distance at every ``stride``-th voxel along each
  axis (a sub-lattice). Pass 1 sweeps the lines along i through the mask's box (no other line
  holds a feature) but writes only the sub-sampled i-planes; the envelope along j runs only on
  those planes, over the box's j-range, and is sampled only at the sub-sampled j; the envelope
  along k runs only on the remaining (i, j) lines, over the box's k-range. The envelope work is
  about 1/stride of a full transform (pass 2) plus 1/stride² (pass 3).
* :func:`band_signed_distance_into` — the exact signed distance on a sparse set of bricks
  (``BRICK``³ voxels each), each with a radius ``R`` (mm) bounding the distance of its voxels
  to their nearest feature. A voxel's nearest feature lies within its distance, so each pass
  only needs a window of its input around the voxels it serves: along k a window of
  ``ceil(R / h_k)`` voxels each side; the values at a window position k' only have to be exact
  for features within ``sqrt(R² − (gap·h_k)²)`` along the remaining axes (``gap`` the voxel
  gap between the two bricks), and so on back to pass 1. Values outside those windows are
  minima over fewer features (never smaller than the truth), so the minimum at every served
  voxel is exact. The bricks each pass needs (and their radii) are planned backwards from the
  output bricks (:func:`_plan_axis`); the work is proportional to the band, not to the crop.

Between passes 1 and 2 both keep the 1-D distance as a uint16 voxel count (half the memory
of its float32 square; :func:`_squares` gives the same float32 square the full kernel
stores). Passes 2 and 3 only combine values within one i-plane, so the band runs them slab by
slab of brick rows (``SLAB_BRICKS``) through one small pass-2 pool that stays in cache. The
brick kernels hand their columns to the threads round-robin: a static split of a crop in two
halves left one core idle for a third of the time, as the band rarely sits evenly in a crop.

Units: spacing in mm per index step along (i, j, k); squared distances in mm².
"""

from __future__ import annotations

import math

import numpy as np
from numba import get_num_threads, njit, prange

from .edt import BLOCK, envelope_arg_at, envelope_at, reciprocals

BRICK = 8  # voxels per brick edge (a power of two: the query indexes bricks with shifts)
_SHIFT = 3  # log2(BRICK)
_MASK = BRICK - 1
_INF = np.inf
_NONE = -(1 << 40)  # "no feature seen yet" (a position far outside any grid)
U16_NONE = 65535  # a pass-1 count meaning "no feature on this line" (grids are < 65535 long)
#: Pass-2 bricks per slab of brick rows: passes 2 and 3 are local in i, so they run slab by
#: slab through one small pass-2 pool (4 MB; more only where one brick row alone holds more)
#: instead of one pool for the whole field.
SLAB_BRICKS = 2048


class Scratch:
    """Named grow-only brick pools, reused from one anatomy's build to the next (a fresh page
    costs a fault the first time it is written; reused ones are mapped already). A pool
    handed out is valid until the same name is asked for again."""

    def __init__(self) -> None:
        self._bufs: dict[str, np.ndarray] = {}

    def pool(self, name: str, count: int, dtype=np.float32) -> np.ndarray:
        """(max(count, 1), BRICK, BRICK, BRICK) of ``dtype``, contents undefined."""
        count = max(int(count), 1)
        buf = self._bufs.get(name)
        if buf is None or buf.dtype != dtype or len(buf) < count:
            buf = self._bufs[name] = np.empty((count, BRICK, BRICK, BRICK), dtype)
        return buf[:count]


def _squares(h: float) -> np.ndarray:
    """``sq[d]`` = the squared distance (mm², float32-rounded as the full kernel stores it) of a
    pass-1 count d; ``sq[U16_NONE]`` = +inf."""
    sq = (np.arange(U16_NONE + 1, dtype=np.float64) * float(h)) ** 2
    sq = sq.astype(np.float32).astype(np.float64)
    sq[U16_NONE] = np.inf
    return sq


# ====================================================================== coarse lattice
I16_NONE = -32768  # a pass-1 offset meaning "no feature on this line"


@njit(cache=True, nogil=True, parallel=True)
def _c_pass1(mask, o0, k, out):
    """Signed 1-D offset along i (voxels; ``I16_NONE``: no feature on the line) from the
    i-planes k·t (t < out.shape[0]) of a domain, where ``mask`` sits at i-offset ``o0``, to
    the nearest True voxel of ``mask`` on each line: that voxel is at box index
    ``k·t − o0 + offset``, its distance ``|offset|`` voxels (:func:`_squares` gives mm²).

    ``out`` (m0, B1, B2) covers the box's (j, k) footprint only (other lines hold no feature).
    Every mask voxel is read twice (forward, backward) with branch-free updates; planes outside
    the box take the line's first or last feature.
    """
    m0 = out.shape[0]
    b0, b1, b2 = mask.shape
    for j in prange(b1):
        last = np.full(b2, _NONE, np.int64)
        for i in range(b0):
            row = mask[i, j]
            for l in range(b2):
                last[l] = max(last[l], np.int64(row[l]) * (i - _NONE) + _NONE)
            ia = i + o0
            if ia % k == 0 and ia // k < m0:
                t = ia // k
                for l in range(b2):
                    out[t, j, l] = (last[l] - i) if last[l] != _NONE else I16_NONE
        nxt = np.full(b2, -_NONE, np.int64)
        for i in range(b0 - 1, -1, -1):
            row = mask[i, j]
            for l in range(b2):
                nxt[l] = min(nxt[l], np.int64(row[l]) * (i + _NONE) - _NONE)
            ia = i + o0
            if ia % k == 0 and ia // k < m0:
                t = ia // k
                for l in range(b2):
                    c = np.int64(out[t, j, l])
                    if nxt[l] != -_NONE and (c == I16_NONE or nxt[l] - i < -c):
                        out[t, j, l] = nxt[l] - i
        # Planes before the box see the first feature (nxt), planes after it the last.
        for t in range(m0):
            ia = t * k
            if o0 <= ia < o0 + b0:
                continue
            for l in range(b2):
                if last[l] == _NONE:
                    out[t, j, l] = I16_NONE
                else:
                    out[t, j, l] = (nxt[l] + o0 - ia) if ia < o0 else (last[l] + o0 - ia)


@njit(cache=True, nogil=True, parallel=True, error_model="numpy")
def _c_pass2(g, sq0, o0, o1, k, h1, inv, out, want, bits_j, feat):
    """Envelope along j of the pass-1 offsets g (m0, B1, B2) (the box's j-range at offset o1;
    squared through ``sq0``), sampled at the domain's j = k·t into out (m0, m1, B2); with
    ``want``, the nearest feature's box (i, j) packed as ``i << bits_j | j`` into ``feat``."""
    m0, b1, b2 = g.shape
    m1 = out.shape[1]
    for t0 in prange(m0):
        f = np.empty((BLOCK, b1))
        o = np.empty((BLOCK, m1))
        w = np.empty((BLOCK, m1), np.int64)
        v = np.empty(b1, np.int64)
        z = np.empty(b1 + 1)
        gs = np.empty(b1)
        for l0 in range(0, b2, BLOCK):
            width = min(BLOCK, b2 - l0)
            for j in range(b1):
                for b in range(width):
                    c = np.int64(g[t0, j, l0 + b])
                    f[b, j] = _INF if c == I16_NONE else sq0[abs(c)]
            for b in range(width):
                if want:
                    envelope_arg_at(f[b], b1, h1, v, z, gs, inv, o[b], w[b], -o1, k, m1)
                else:
                    envelope_at(f[b], b1, h1, v, z, gs, inv, o[b], -o1, k, m1)
            for t1 in range(m1):
                for b in range(width):
                    out[t0, t1, l0 + b] = o[b, t1]
            if want:
                for t1 in range(m1):
                    for b in range(width):
                        jw = w[b, t1]
                        if jw < 0:
                            feat[t0, t1, l0 + b] = -1
                        else:
                            fi = t0 * k - o0 + np.int64(g[t0, jw, l0 + b])
                            feat[t0, t1, l0 + b] = (fi << bits_j) | jw


@njit(cache=True, nogil=True, parallel=True, error_model="numpy")
def _c_pass3(g, o2, k, h2, inv, out, want, bits_l, gfeat, feat):
    """Envelope along k of g (m0, m1, B2) (the box's k-range at offset o2), sampled at the
    domain's k = k·t into out (m0, m1, m2); with ``want``, the nearest feature packed as
    ``(i << bits_j | j) << bits_l | k`` (box indices) into ``feat``, from pass 2's ``gfeat``."""
    m0, m1, b2 = g.shape
    m2 = out.shape[2]
    for t0 in prange(m0):
        f = np.empty(b2)
        o = np.empty(m2)
        w = np.empty(m2, np.int64)
        v = np.empty(b2, np.int64)
        z = np.empty(b2 + 1)
        gs = np.empty(b2)
        for t1 in range(m1):
            for l in range(b2):
                f[l] = g[t0, t1, l]
            if want:
                envelope_arg_at(f, b2, h2, v, z, gs, inv, o, w, -o2, k, m2)
                for t2 in range(m2):
                    lw = w[t2]
                    feat[t0, t1, t2] = -1 if lw < 0 else (gfeat[t0, t1, lw] << bits_l) | lw
            else:
                envelope_at(f, b2, h2, v, z, gs, inv, o, -o2, k, m2)
            for t2 in range(m2):
                out[t0, t1, t2] = o[t2]


def feature_bits(box_shape) -> tuple[int, int, int]:
    """Bits per axis (i, j, k) of a packed feature index ``(i << b_j | j) << b_k | k`` over a
    box of ``box_shape`` voxels; their sum is ≤ 31 (a non-negative int32), else ValueError."""
    bits = tuple(max(int(n) - 1, 1).bit_length() for n in box_shape)
    if sum(bits) > 31:
        raise ValueError(f"box of {tuple(int(n) for n in box_shape)} voxels: too large for a "
                         "packed feature index (needs > 31 bits)")
    return bits  # type: ignore[return-value]


def coarse_squared_edt(mask: np.ndarray, offset, stride: int, shape, spacing,
                       features: np.ndarray | None = None) -> np.ndarray:
    """Squared distance (mm²) from the sub-lattice voxels ``stride·t`` of a domain to the
    nearest True voxel of ``mask`` and, into ``features`` when given, that voxel (a feature
    transform).

    Args:
        mask: C-contiguous bool box (B0, B1, B2) holding every feature voxel (none outside).
        offset: the box's position in the domain (3 ints ≥ 0).
        stride: k; the sampled voxels are k·(t0, t1, t2), t < shape.
        shape: the sub-lattice's shape (m0, m1, m2).
        spacing: voxel size along i, j, k, mm.
        features: None, or a C-contiguous int32 array of ``shape`` that receives each
            sample's nearest feature voxel, its box index packed as by :func:`feature_bits`
            (−1 if there is none; of equally near ones, any).
    Returns:
        float32 (m0, m1, m2): the exact squared distance from each sampled voxel centre to the
        nearest feature voxel centre (+inf if there is none): the values of
        :func:`console.anatomy.edt.squared_edt` at those voxels, whatever the domain's extent.
    """
    o = [int(x) for x in offset]
    m = [int(x) for x in shape]
    k = int(stride)
    h = [float(s) for s in spacing]
    b = mask.shape
    if max(m[0] * k, b[0]) + max(o[0], 0) >= -I16_NONE:
        raise ValueError(f"grid of {m[0] * k} voxels along i: too long (< {-I16_NONE})")
    want = features is not None
    if want and (features.shape != tuple(m) or features.dtype != np.int32
                 or not features.flags.c_contiguous):
        raise ValueError(f"features must be a C-contiguous int32 array of shape {tuple(m)}")
    bits = feature_bits(b) if want else (0, 0, 0)
    g1 = np.empty((m[0], b[1], b[2]), np.int16)
    _c_pass1(mask, o[0], k, g1)
    g2 = np.empty((m[0], m[1], b[2]), np.float32)
    f2 = np.empty((m[0], m[1], b[2]) if want else (1, 1, 1), np.int32)
    _c_pass2(g1, _squares(h[0]), o[0], o[1], k, h[1], reciprocals(h[1], b[1]), g2,
             want, bits[1], f2)
    del g1
    g3 = np.empty((m[0], m[1], m[2]), np.float32)
    f3 = features if want else np.empty((1, 1, 1), np.int32)
    _c_pass3(g2, o[2], k, h[2], reciprocals(h[2], b[2]), g3, want, bits[2], f2, f3)
    return g3


def unpack_features(packed: np.ndarray, box_shape) -> np.ndarray:
    """(…, 3) int64 box indices of packed features (:func:`feature_bits`); −1 stays −1."""
    _, bj, bk = feature_bits(box_shape)
    packed = np.asarray(packed).astype(np.int64)
    out = np.stack([packed >> (bj + bk), (packed >> bk) & ((1 << bj) - 1),
                    packed & ((1 << bk) - 1)], axis=-1)
    out[packed < 0] = -1
    return out


# ====================================================================== band bricks
@njit(cache=True, nogil=True)
def _window(R, s, e, n, h):
    """Voxel window [lo, hi] along a row that serves the run of bricks s..e of radii R[s..e]."""
    lo = 1 << 62
    hi = -1
    for b in range(s, e + 1):
        r = int(math.ceil(R[b] / h))
        lo = min(lo, b * BRICK - r)
        hi = max(hi, b * BRICK + BRICK - 1 + r)
    return max(lo, 0), min(hi, n - 1)


@njit(cache=True, nogil=True)
def _next_run(R, start):
    """The first run s..e of needed bricks (R ≥ 0) along a line at or after brick ``start``;
    e < s if there is none."""
    n = R.shape[0]
    b = start
    while b < n and R[b] < 0.0:
        b += 1
    s = b
    while b < n and R[b] >= 0.0:
        b += 1
    return s, b - 1


@njit(cache=True, nogil=True)
def _plan_axis(Rin, n, h, Rout):
    """Radii the previous pass must serve, from this pass's bricks (last axis = pass axis).

    A brick of radius R reads positions up to ceil(R/h) voxels either side along the axis;
    a position in a brick ``gap`` voxels away needs exactness over the other axes only within
    sqrt(R² − (gap·h)²). ``Rout`` (−1: not needed) takes the maximum over readers.
    """
    A, B, nb = Rin.shape
    for a in range(A):
        for b in range(B):
            for c in range(nb):
                R = Rin[a, b, c]
                if R < 0.0:
                    continue
                r = int(math.ceil(R / h))
                lo = max(c * BRICK - r, 0) >> _SHIFT
                hi = min(c * BRICK + BRICK - 1 + r, n - 1) >> _SHIFT
                for c2 in range(lo, hi + 1):
                    gap = max(0, abs(c2 - c) * BRICK - (BRICK - 1))
                    q = R * R - (gap * h) ** 2
                    q = math.sqrt(q) if q > 0.0 else 0.0
                    if q > Rout[a, b, c2]:
                        Rout[a, b, c2] = q


@njit(cache=True, nogil=True)
def _is_feature(mask, o0, o1, o2, invert, i, j, l):
    b0, b1, b2 = mask.shape
    if o0 <= i < o0 + b0 and o1 <= j < o1 + b1 and o2 <= l < o2 + b2:
        return mask[i - o0, j - o1, l - o2] != invert
    return invert


@njit(cache=True, nogil=True, parallel=True)
def _b_pass1(mask, o0, o1, o2, invert, n0, n1, n2, h0, R1, idx1, P1, threads):
    """Windowed 1-D distance along i, in voxels (``U16_NONE``: no feature on the line), on the
    bricks of R1 (into the uint16 pool P1; :func:`_squares` turns a count into mm²)."""
    nb0, nb1, nb2 = R1.shape
    bm0, bm1, bm2 = mask.shape
    const = np.uint16(0 if invert else U16_NONE)
    flip = np.uint8(1 if invert else 0)
    nt = min(threads, nb1 * nb2)
    for th in prange(nt):  # columns interleaved over the threads: balanced work
        last = np.empty((BRICK, BRICK), np.int64)
        nxt = np.empty((BRICK, BRICK), np.int64)
        for q in range(th, nb1 * nb2, nt):
            b1 = q // nb2
            b2 = q % nb2
            j_lo, j_hi = b1 * BRICK, min(b1 * BRICK + BRICK, n1)
            l_lo, l_hi = b2 * BRICK, min(b2 * BRICK + BRICK, n2)
            # The lines of this brick column that cross the mask's box; the others hold no
            # feature (outside transform) or nothing but features (inside transform).
            jb_lo, jb_hi = max(j_lo, o1), min(j_hi, o1 + bm1)
            lb_lo, lb_hi = max(l_lo, o2), min(l_hi, o2 + bm2)
            line = R1[:, b1, b2]
            after = 0
            while True:  # each run s..e of needed bricks along the line
                s, e = _next_run(line, after)
                if e < s:
                    break
                after = e + 1
                w_lo, w_hi = _window(line, s, e, n0, h0)
                o_lo = s * BRICK
                o_hi = min(e * BRICK + BRICK, n0) - 1
                for i in range(o_lo, o_hi + 1):
                    p = idx1[i >> _SHIFT, b1, b2]
                    for jj in range(BRICK):
                        for ll in range(BRICK):
                            P1[p, i & _MASK, jj, ll] = const
                if jb_lo >= jb_hi or lb_lo >= lb_hi:
                    continue
                for jj in range(BRICK):
                    for ll in range(BRICK):
                        last[jj, ll] = _NONE
                        nxt[jj, ll] = -_NONE
                # Forward: the last feature at or before i (branch-free update).
                for i in range(w_lo, o_hi + 1):
                    if o0 <= i < o0 + bm0:
                        for j in range(jb_lo, jb_hi):
                            row = mask[i - o0, j - o1]
                            for l_ in range(lb_lo, lb_hi):
                                f = np.int64(np.uint8(row[l_ - o2]) ^ flip)
                                last[j - j_lo, l_ - l_lo] = max(last[j - j_lo, l_ - l_lo],
                                                                 f * (i - _NONE) + _NONE)
                    elif invert:
                        for j in range(jb_lo, jb_hi):
                            for l_ in range(lb_lo, lb_hi):
                                last[j - j_lo, l_ - l_lo] = i
                    if i >= o_lo:
                        p = idx1[i >> _SHIFT, b1, b2]
                        ii = i & _MASK
                        for j in range(jb_lo, jb_hi):
                            for l_ in range(lb_lo, lb_hi):
                                lf = last[j - j_lo, l_ - l_lo]
                                P1[p, ii, j - j_lo, l_ - l_lo] = ((i - lf) if lf != _NONE
                                                                  else U16_NONE)
                # Backward: the next feature at or after i; keep the nearer count.
                for i in range(w_hi, o_lo - 1, -1):
                    if o0 <= i < o0 + bm0:
                        for j in range(jb_lo, jb_hi):
                            row = mask[i - o0, j - o1]
                            for l_ in range(lb_lo, lb_hi):
                                f = np.int64(np.uint8(row[l_ - o2]) ^ flip)
                                nxt[j - j_lo, l_ - l_lo] = min(nxt[j - j_lo, l_ - l_lo],
                                                                f * (i + _NONE) - _NONE)
                    elif invert:
                        for j in range(jb_lo, jb_hi):
                            for l_ in range(lb_lo, lb_hi):
                                nxt[j - j_lo, l_ - l_lo] = i
                    if i <= o_hi:
                        p = idx1[i >> _SHIFT, b1, b2]
                        ii = i & _MASK
                        for j in range(jb_lo, jb_hi):
                            for l_ in range(lb_lo, lb_hi):
                                c = np.int64(P1[p, ii, j - j_lo, l_ - l_lo])
                                nf = nxt[j - j_lo, l_ - l_lo]
                                if nf != -_NONE and nf - i < c:
                                    P1[p, ii, j - j_lo, l_ - l_lo] = nf - i


@njit(cache=True, nogil=True, parallel=True, error_model="numpy")
def _b_pass2(row_lo, row_hi, base2, n0, n1, n2, h1, inv, R2, idx1, P1, sq1, idx2, P2,
             threads):
    """Windowed envelope along j from pool P1 (counts, squared through ``sq1``) into the
    bricks of R2 in brick rows [row_lo, row_hi) (pool P2, slot ``idx2 − base2``)."""
    nb0, nb1, nb2 = R2.shape
    nt = min(threads, (row_hi - row_lo) * nb2)
    for th in prange(nt):  # columns interleaved over the threads: balanced work
        f = np.empty((BRICK, n1))
        o = np.empty((BRICK, n1))
        v = np.empty(n1, np.int64)
        z = np.empty(n1 + 1)
        gs = np.empty(n1)
        for q in range(th, (row_hi - row_lo) * nb2, nt):
            b0 = row_lo + q // nb2
            b2 = q % nb2
            lw = min(BRICK, n2 - b2 * BRICK)
            line = R2[b0, :, b2]
            after = 0
            while True:  # each run s..e of needed bricks along the line
                s, e = _next_run(line, after)
                if e < s:
                    break
                after = e + 1
                w_lo, w_hi = _window(line, s, e, n1, h1)
                L = w_hi - w_lo + 1
                o_lo = s * BRICK
                cnt = min(e * BRICK + BRICK, n1) - o_lo
                for i in range(b0 * BRICK, min(b0 * BRICK + BRICK, n0)):
                    ii = i & _MASK
                    for j in range(w_lo, w_hi + 1):
                        p = idx1[b0, j >> _SHIFT, b2]
                        jj = j & _MASK
                        for ll in range(lw):
                            f[ll, j - w_lo] = sq1[P1[p, ii, jj, ll]]
                    for ll in range(lw):
                        envelope_at(f[ll], L, h1, v, z, gs, inv, o[ll], o_lo - w_lo, 1, cnt)
                    for t in range(cnt):
                        j = o_lo + t
                        p = idx2[b0, j >> _SHIFT, b2] - base2
                        jj = j & _MASK
                        for ll in range(lw):
                            P2[p, ii, jj, ll] = o[ll, t]


@njit(cache=True, nogil=True, parallel=True, error_model="numpy")
def _b_pass3(row_lo, row_hi, base2, n0, n1, n2, h2, inv, R3, idx2, P2, mask, o0, o1, o2,
             invert, half, inv_step, idxF, pool, threads):
    """Windowed envelope along k from pool P2; the signed distance of the voxels that are not
    features (outside voxels of the outside transform, inside voxels of the inside one),
    quantised into ``pool`` (int16 bricks, ``idxF``); brick rows [row_lo, row_hi), their pass-2
    bricks at slot ``idx2 − base2`` of P2."""
    nb0, nb1, nb2 = R3.shape
    sign = -1.0 if invert else 1.0
    nt = min(threads, (row_hi - row_lo) * nb1)
    for th in prange(nt):  # columns interleaved over the threads: balanced work
        f = np.empty(n2)
        o = np.empty(n2)
        v = np.empty(n2, np.int64)
        z = np.empty(n2 + 1)
        gs = np.empty(n2)
        for q in range(th, (row_hi - row_lo) * nb1, nt):
            b0 = row_lo + q // nb1
            b1 = q % nb1
            line = R3[b0, b1, :]
            after = 0
            while True:  # each run s..e of needed bricks along the line
                s, e = _next_run(line, after)
                if e < s:
                    break
                after = e + 1
                w_lo, w_hi = _window(line, s, e, n2, h2)
                L = w_hi - w_lo + 1
                o_lo = s * BRICK
                cnt = min(e * BRICK + BRICK, n2) - o_lo
                for i in range(b0 * BRICK, min(b0 * BRICK + BRICK, n0)):
                    ii = i & _MASK
                    for j in range(b1 * BRICK, min(b1 * BRICK + BRICK, n1)):
                        jj = j & _MASK
                        for l_ in range(w_lo, w_hi + 1):
                            f[l_ - w_lo] = P2[idx2[b0, b1, l_ >> _SHIFT] - base2, ii, jj,
                                              l_ & _MASK]
                        envelope_at(f, L, h2, v, z, gs, inv, o, o_lo - w_lo, 1, cnt)
                        for t in range(cnt):
                            l_ = o_lo + t
                            if _is_feature(mask, o0, o1, o2, invert, i, j, l_):
                                continue
                            val = sign * (math.sqrt(o[t]) - half)
                            pool[idxF[b0, b1, l_ >> _SHIFT], ii, jj, l_ & _MASK] = np.int16(
                                np.rint(val * inv_step))


def pool_index(need: np.ndarray) -> tuple[np.ndarray, int]:
    """(int32 index of each needed brick (``need`` True) into a pool, in C order, −1 elsewhere;
    number of bricks)."""
    need = np.asarray(need, dtype=np.bool_)
    idx = np.full(need.shape, -1, np.int32)
    count = int(need.sum())
    idx[need] = np.arange(count, dtype=np.int32)
    return idx, count


def _slabs(R: np.ndarray, limit: int) -> list[tuple[int, int, int, int]]:
    """Consecutive brick-row ranges [lo, hi) holding every needed brick of ``R`` (≥ 0), at most
    ``limit`` of them per range unless one row holds more: (lo, hi, base, count), ``base`` the
    pool index (C order, :func:`pool_index`) of the range's first needed brick."""
    per_row = (R >= 0.0).reshape(R.shape[0], -1).sum(axis=1)
    out, lo, count, base = [], 0, 0, 0
    for row, c in enumerate(per_row.tolist()):
        if count and count + c > limit:
            out.append((lo, row, base, count))
            lo, base, count = row, base + count, 0
        count += c
    if count:
        out.append((lo, len(per_row), base, count))
    return out


def band_signed_distance_into(mask: np.ndarray, offset, invert: bool, domain, spacing,
                              R3: np.ndarray, half: float, step: float, idxF: np.ndarray,
                              pool: np.ndarray, scratch: Scratch | None = None) -> dict:
    """Exact signed distance of one class of voxels in a set of bricks, quantised into ``pool``.

    Args:
        mask: C-contiguous bool box holding every inside voxel, at ``offset`` in the domain.
        invert: False: the outside transform (features: inside voxels; writes the outside
            voxels of the bricks, ``sqrt(d²) − half``); True: the inside transform (features:
            outside voxels, including everything outside the box; writes the inside voxels,
            ``half − sqrt(d²)``).
        domain: the crop's shape (n0, n1, n2); the brick grid is ``ceil(n / BRICK)``.
        R3: float64 (nb0, nb1, nb2): per brick an upper bound (mm) on the distance of its voxels
            of this class to their nearest feature; −1 for bricks not to compute.
        half: h_min/2 (docs/distance-fields.md); step: quantisation step (mm); idxF, pool: the
        output bricks
            (int32 index over the brick grid, int16 (count, BRICK, BRICK, BRICK)).
    Returns:
        Work counts (bricks per pass), for the build report.
    """
    scratch = scratch or Scratch()
    n = [int(x) for x in domain]
    if max(n) >= U16_NONE:
        raise ValueError(f"grid {n} too long for the band transform (< {U16_NONE} voxels)")
    if np.isnan(R3).any():  # a NaN radius would silently leave its brick unwritten (0 mm)
        raise ValueError("band radii hold NaN")
    h = [float(s) for s in spacing]
    o = [int(x) for x in offset]
    R2 = np.full(R3.shape, -1.0)
    _plan_axis(R3, n[2], h[2], R2)
    R1 = np.full(R3.shape, -1.0)
    _plan_axis(R2.transpose(0, 2, 1), n[1], h[1], R1.transpose(0, 2, 1))
    idx1, c1 = pool_index(R1 >= 0.0)
    idx2, c2 = pool_index(R2 >= 0.0)
    P1 = scratch.pool("P1", c1, np.uint16)
    threads = get_num_threads()  # the kernels hand brick columns to threads round-robin
    _b_pass1(mask, o[0], o[1], o[2], invert, n[0], n[1], n[2], h[0], R1, idx1, P1, threads)
    slabs = _slabs(R2, SLAB_BRICKS)
    P2 = scratch.pool("P2", max((c for *_, c in slabs), default=0))
    sq1, inv1, inv2 = _squares(h[0]), reciprocals(h[1], n[1]), reciprocals(h[2], n[2])
    for lo, hi, base, _ in slabs:
        _b_pass2(lo, hi, base, n[0], n[1], n[2], h[1], inv1, R2, idx1, P1, sq1, idx2, P2,
                 threads)
        _b_pass3(lo, hi, base, n[0], n[1], n[2], h[2], inv2, R3, idx2, P2, mask, o[0], o[1],
                 o[2], invert, float(half), 1.0 / float(step), idxF, pool, threads)
    return {"pass1_bricks": c1, "pass2_bricks": c2, "pass3_bricks": int((R3 >= 0).sum()),
            "slabs": len(slabs)}
