"""Exact Euclidean distance transform with anisotropic spacing (numba, separable).

The squared distance from every voxel centre to the nearest *feature* voxel centre, computed
axis by axis with the lower-envelope-of-parabolas algorithm of Felzenszwalb & Huttenlocher,
"Distance Transforms of Sampled Functions", Theory of Computing 8 (2012), §2 — exact, O(n)
per line. The first pass (along i, the slowest axis, swept plane by plane) is the plain 1-D
nearest-feature distance; the passes along j and k take the lower envelope of parabolas
``h²(x − q)² + f(q)``, on lines that stay inside one contiguous i-plane.
Lines are processed in parallel (``prange``) and the GIL is released.

Units: ``spacing`` in mm per index step along (i, j, k); output in mm².

:func:`lattice_squared_edt` is the same transform from the nodes of a *sheared* lattice (a
gantry-tilted scan) to those of an orthogonal grid, exact in physical space: separable in the
QR frame of the lattice's axes (see the section below).
"""

from __future__ import annotations

import numpy as np
from numba import njit, prange

_INF = np.inf


@njit(cache=True, nogil=True, error_model="numpy")
def _lower_envelope(f, n, h2, v, z, g, inv):
    """Felzenszwalb–Huttenlocher's lower envelope of the parabolas ``h²(x − q)² + f[q]``
    (q = 0..n−1; +inf entries take no part) into ``v`` (vertices), ``z`` (breakpoints) and
    ``g`` (``f_p + h²p²`` per vertex); returns the last vertex's index, −1 if there is none.

    The intersection of parabolas p < q, ``s = ((f_q + h²q²) − (f_p + h²p²)) / (2h²(q − p))``,
    is taken as a product with the precomputed ``inv[q − p] = 1/(2h²(q − p))``
    (:func:`reciprocals`; the division dominated the loop).
    """
    k = -1
    for q in range(n):
        fq = f[q]
        if fq == _INF:
            continue
        gq = fq + h2 * q * q
        if k < 0:
            k = 0
            v[0] = q
            g[0] = gq
            z[0] = -_INF
            z[1] = _INF
            continue
        s = (gq - g[k]) * inv[q - v[k]]
        while s <= z[k]:
            k -= 1
            s = (gq - g[k]) * inv[q - v[k]]
        k += 1
        v[k] = q
        g[k] = gq
        z[k] = s
        z[k + 1] = _INF
    return k


@njit(cache=True, nogil=True, error_model="numpy")
def envelope_at(f, n, h, v, z, g, inv, out, x0, stride, cnt):
    """Lower envelope of parabolas ``h²(x − q)² + f[q]`` (q = 0..n−1), sampled at
    ``x = x0 + stride·t`` for t = 0..cnt−1 into ``out[t]`` (+inf where every ``f`` is).

    ``v`` (int, n), ``z`` (float, n+1) and ``g`` (float, n) are scratch; ``inv`` is
    :func:`reciprocals` (see :func:`_lower_envelope`).
    """
    h2 = h * h
    if _lower_envelope(f, n, h2, v, z, g, inv) < 0:
        for t in range(cnt):
            out[t] = _INF
        return
    j = 0
    for t in range(cnt):
        x = x0 + stride * t
        while z[j + 1] < x:
            j += 1
        d = x - v[j]
        out[t] = h2 * d * d + f[v[j]]


@njit(cache=True, nogil=True, error_model="numpy")
def envelope_arg_at(f, n, h, v, z, g, inv, out, arg, x0, stride, cnt):
    """:func:`envelope_at` that also gives, in ``arg[t]``, the parabola q that wins at each
    sample (the nearest feature's line: a feature transform); −1 where every ``f`` is +inf."""
    h2 = h * h
    if _lower_envelope(f, n, h2, v, z, g, inv) < 0:
        for t in range(cnt):
            out[t] = _INF
            arg[t] = -1
        return
    j = 0
    for t in range(cnt):
        x = x0 + stride * t
        while z[j + 1] < x:
            j += 1
        q = v[j]
        d = x - q
        out[t] = h2 * d * d + f[q]
        arg[t] = q


def reciprocals(h: float, n: int) -> np.ndarray:
    """``inv[d] = 1/(2h²d)`` for d = 1..n (inv[0] unused) for :func:`envelope_at`."""
    d = np.arange(max(int(n), 1) + 1, dtype=np.float64)
    d[0] = 1.0
    return 1.0 / (2.0 * float(h) ** 2 * d)


@njit(cache=True, nogil=True, parallel=True)
def _pass_first(feature, hi, out):
    """Squared distance along i to the nearest feature voxel on each i-line.

    Swept plane by plane (rows along k stay contiguous), forward then backward.
    """
    ni, nj, nk = feature.shape
    for j in prange(nj):
        for k in range(nk):
            out[0, j, k] = 0.0 if feature[0, j, k] else _INF
        for i in range(1, ni):
            for k in range(nk):
                out[i, j, k] = 0.0 if feature[i, j, k] else out[i - 1, j, k] + 1.0
        for i in range(ni - 2, -1, -1):
            for k in range(nk):
                b = out[i + 1, j, k] + 1.0
                if b < out[i, j, k]:
                    out[i, j, k] = b
        for i in range(ni):
            for k in range(nk):
                c = out[i, j, k] * hi
                out[i, j, k] = c * c


BLOCK = 32  # lines handled together so that gathers read whole cache lines


@njit(cache=True, nogil=True, parallel=True, error_model="numpy")
def _pass_axis1(g, hj, inv):
    """Envelope pass along j, in place; for each i, blocks of k-lines gathered together."""
    ni, nj, nk = g.shape
    for i in prange(ni):
        f = np.empty((BLOCK, nj))  # scratch allocated once per plane
        out = np.empty(nj)
        v = np.empty(nj, np.int64)
        z = np.empty(nj + 1)
        gs = np.empty(nj)
        for k0 in range(0, nk, BLOCK):
            width = min(BLOCK, nk - k0)
            for j in range(nj):
                for b in range(width):
                    f[b, j] = g[i, j, k0 + b]
            for b in range(width):
                envelope_at(f[b], nj, hj, v, z, gs, inv, out, 0, 1, nj)
                f[b, :nj] = out
            for j in range(nj):
                for b in range(width):
                    g[i, j, k0 + b] = f[b, j]


@njit(cache=True, nogil=True, parallel=True, error_model="numpy")
def _pass_axis2(g, hk, inv):
    """Envelope pass along k (contiguous lines), in place."""
    ni, nj, nk = g.shape
    for i in prange(ni):
        f = np.empty(nk)  # scratch allocated once per plane, not per line
        out = np.empty(nk)
        v = np.empty(nk, np.int64)
        z = np.empty(nk + 1)
        gs = np.empty(nk)
        for j in range(nj):
            for k in range(nk):
                f[k] = g[i, j, k]
            envelope_at(f, nk, hk, v, z, gs, inv, out, 0, 1, nk)
            for k in range(nk):
                g[i, j, k] = out[k]


def squared_edt(feature: np.ndarray, spacing) -> np.ndarray:
    """Squared distance (mm²) from each voxel centre to the nearest ``True`` voxel centre.

    Args:
        feature: boolean array (I, J, K).
        spacing: voxel size along i, j, k in mm.
    Returns:
        float32 array (I, J, K); +inf everywhere if there is no feature voxel. (float32 halves
        the memory traffic; squared distances up to 10⁴ mm² keep ≈10⁻⁶ mm in the distance, and
        each line's envelope is computed in float64.)
    """
    feature = np.ascontiguousarray(feature, dtype=np.bool_)
    if feature.ndim != 3:
        raise ValueError(f"feature must be 3-D, got shape {feature.shape}")
    hi, hj, hk = (float(s) for s in spacing)
    out = np.empty(feature.shape, np.float32)
    # Along i first (plain 1-D distances, plane-wise sweeps), then the envelope passes along
    # j and k, whose lines lie within contiguous i-planes: no strided gathers across planes.
    _pass_first(feature, hi, out)
    _pass_axis1(out, hj, reciprocals(hj, feature.shape[1]))
    _pass_axis2(out, hk, reciprocals(hk, feature.shape[2]))
    return out


@njit(cache=True, nogil=True, parallel=True)
def _signed_combine(d2_out, d2_in, off, half, out):
    """out = sqrt(d2_out) − sqrt(d2_in), |·| reduced by ``half`` keeping the sign.

    ``d2_in`` covers the sub-box starting at ``off`` (it holds every inside voxel).
    """
    ni, nj, nk = out.shape
    for i in prange(ni):
        for j in range(nj):
            for k in range(nk):
                a = d2_out[i, j, k]
                if a > 0.0:
                    out[i, j, k] = np.sqrt(a) - half
                else:
                    out[i, j, k] = half - np.sqrt(d2_in[i - off[0], j - off[1], k - off[2]])


def _grown_bbox(mask: np.ndarray) -> tuple[slice, ...]:
    """Bounding box of the True voxels grown by one voxel, clipped to the array."""
    box = []
    for axis in range(3):
        other = tuple(a for a in range(3) if a != axis)
        hit = np.flatnonzero(mask.any(axis=other))
        box.append(slice(max(int(hit[0]) - 1, 0), min(int(hit[-1]) + 2, mask.shape[axis])))
    return tuple(box)


def signed_distance(mask: np.ndarray, spacing, inner: tuple[slice, ...] | None = None
                    ) -> np.ndarray:
    """Signed distance (mm) to the boundary of ``mask``: negative inside, positive outside.

    ``raw = EDT(to inside) − EDT(to outside)`` between voxel centres, then half the smallest
    spacing is taken off ``|raw|`` keeping the sign, which puts the zero level on the voxel
    faces (docs/distance-fields.md). Accuracy is bounded by the binary mask: about ±h/2.

    Args:
        mask: boolean (I, J, K), True inside the anatomy; needs inside and outside voxels.
        spacing: voxel size along i, j, k, mm.
        inner: optional sub-box (slices with explicit start/stop) holding every inside voxel
            and at least one outside voxel layer around them; the inside distances are computed
            there only (the anatomy's bounding box is much smaller than its margin crop).
            Default: the mask's bounding box grown by one voxel.
    Returns:
        float32 array (I, J, K), mm.
    """
    mask = np.ascontiguousarray(mask, dtype=np.bool_)
    if not mask.any() or mask.all():
        raise ValueError("signed_distance needs both inside and outside voxels")
    if inner is None:
        inner = _grown_bbox(mask)
    d2_out = squared_edt(mask, spacing)  # outside voxels: distance to the nearest inside
    d2_in = squared_edt(~mask[inner], spacing)
    off = np.array([sl.start for sl in inner], np.int64)
    half = 0.5 * float(min(spacing))
    out = np.empty(d2_out.shape, np.float32)
    _signed_combine(d2_out, d2_in, off, half, out)
    return out


# ====================================================================== sheared lattices
# The squared distance from the nodes of an orthogonal grid to the nearest feature centre of
# a sheared (non-orthogonal) lattice, exact in physical space. In an orthonormal frame whose
# first axis is the lattice's i axis and whose second lies in its i–j plane (the QR frame of
# its direction matrix A = Q·R, R upper triangular), lattice node n sits at R·n + c:
#   x0 = r00·i + r01·j + r02·l + c0,   x1 = r11·j + r12·l + c1,   x2 = r22·l + c2,
# so |y − (R·n + c)|² separates as in the orthogonal case, one axis at a time, with each
# stage's parabolas at the lattice's own positions along its line and sampled at the output
# grid's: along i for each lattice line (j, l) at y0; along j for each (y0, l) at y1; along l
# for each (y0, y1) at y2. Triangular R is what makes this exact: the i-stage's positions
# depend on (j, l), which are still fixed when it runs, and so on.

@njit(cache=True, nogil=True)
def _line_scratch(n, m):
    """One thread's scratch for envelopes of lines of ``n`` parabolas sampled ``m`` times:
    heights, vertices, breakpoints, ``g`` (see :func:`envelope_at`) and the samples."""
    return np.empty(n), np.empty(n, np.int64), np.empty(n + 1), np.empty(n), np.empty(m)


@njit(cache=True, nogil=True, parallel=True, error_model="numpy")
def _lattice_pass0(feature, origin, R, c, g, start0, U, inv, out):
    """out[u, j, l] = min over feature nodes i of line (j, l) of (g·(start0 + u) − x0)², the
    lattice node's x0 = R[0]·(origin + (i, j, l)) + c0 (mm²)."""
    B0, B1, B2 = feature.shape
    h = R[0, 0]
    for j in prange(B1):
        f, v, z, gg, line = _line_scratch(B0, U)
        for l_ in range(B2):
            for i in range(B0):
                f[i] = 0.0 if feature[i, j, l_] else _INF
            shift = (R[0, 0] * origin[0] + R[0, 1] * (origin[1] + j)
                     + R[0, 2] * (origin[2] + l_) + c[0])
            envelope_at(f, B0, h, v, z, gg, inv, line, (g * start0 - shift) / h, g / h, U)
            for u in range(U):
                out[u, j, l_] = line[u]


@njit(cache=True, nogil=True, parallel=True, error_model="numpy")
def _lattice_pass1(G, origin, R, c, g, start1, V, inv, out):
    """out[u, v, l] = min over j of (g·(start1 + v) − x1)² + G[u, j, l], the lattice node's
    x1 = r11·(origin1 + j) + r12·(origin2 + l) + c1 (mm²)."""
    U, B1, B2 = G.shape
    h = R[1, 1]
    for u in prange(U):
        f, v, z, gg, line = _line_scratch(B1, V)
        for l_ in range(B2):
            for j in range(B1):
                f[j] = G[u, j, l_]
            shift = R[1, 1] * origin[1] + R[1, 2] * (origin[2] + l_) + c[1]
            envelope_at(f, B1, h, v, z, gg, inv, line, (g * start1 - shift) / h, g / h, V)
            for t in range(V):
                out[u, t, l_] = line[t]


@njit(cache=True, nogil=True, parallel=True, error_model="numpy")
def _lattice_pass2(G, origin, R, c, g, start2, W, inv, out):
    """out[u, v, w] = min over l of (g·(start2 + w) − x2)² + G[u, v, l], the lattice node's
    x2 = r22·(origin2 + l) + c2 (mm²)."""
    U, V, B2 = G.shape
    h = R[2, 2]
    shift = R[2, 2] * origin[2] + c[2]
    for u in prange(U):
        _, v, z, gg, _ = _line_scratch(B2, 0)
        for t in range(V):
            envelope_at(G[u, t], B2, h, v, z, gg, inv, out[u, t], (g * start2 - shift) / h,
                        g / h, W)


def lattice_squared_edt(feature: np.ndarray, origin, R, c, g: float, start, stop
                        ) -> np.ndarray:
    """Squared distance (mm²) from each node of an orthogonal grid to the nearest ``True``
    node of a (sheared) lattice, exact in physical space.

    Frames: an orthonormal frame (mm) in which lattice index n (3,) sits at ``R @ n + c`` and
    output node (u, v, w) at ``g·(u, v, w)``; for a segmentation's grid ``T_image_src`` and an
    orthogonal grid ``T_image_new = [Q·g | o]`` whose Q is the QR frame of the source's
    direction matrix, ``R = Qᵀ·A`` and ``c = Qᵀ·(o_src − o)``.

    Args:
        feature: boolean (B0, B1, B2): the lattice block whose node (0, 0, 0) is lattice index
            ``origin`` (3,); nodes beyond it are not features.
        R: 3×3 upper triangular, positive diagonal (mm per lattice index step).
        c: (3,) mm.
        g: the output grid's spacing (mm).
        start, stop: the output nodes [start, stop) (3,) each, output grid indices.
    Returns:
        float64 (stop − start) array, mm²; +inf everywhere if there is no feature node.
    """
    feature = np.ascontiguousarray(feature, dtype=np.bool_)
    R = np.ascontiguousarray(R, np.float64)
    if feature.ndim != 3 or R.shape != (3, 3):
        raise ValueError(f"feature must be 3-D and R 3×3, got {feature.shape}, {R.shape}")
    scale = float(np.abs(R).max())
    if (abs(R[1, 0]) + abs(R[2, 0]) + abs(R[2, 1]) > 1e-9 * scale
            or not np.all(np.diag(R) > 0)):
        raise ValueError(f"R must be upper triangular with a positive diagonal, got {R}")
    origin = np.asarray(origin, np.float64)
    c = np.asarray(c, np.float64)
    start = np.asarray(start, np.int64)
    n = np.asarray(stop, np.int64) - start
    U, V, W = (int(x) for x in n)
    B0, B1, B2 = feature.shape
    g = float(g)
    G0 = np.empty((U, B1, B2))
    _lattice_pass0(feature, origin, R, c, g, int(start[0]), U, reciprocals(R[0, 0], B0), G0)
    G1 = np.empty((U, V, B2))
    _lattice_pass1(G0, origin, R, c, g, int(start[1]), V, reciprocals(R[1, 1], B1), G1)
    del G0
    out = np.empty((U, V, W))
    _lattice_pass2(G1, origin, R, c, g, int(start[2]), W, reciprocals(R[2, 2], B2), out)
    return out
