"""A procedurally generated dental-stone phantom with embedded temporal-bone anatomy.

What it models
--------------
The phantom of the paper (Ishida et al., JHU): a block of dental stone with anatomy embedded
in it, drilled with the cooperative robot. Here the anatomy is schematic, built from analytic
shapes so that tests can check answers against the geometry (``PHANTOM_STRUCTURES``):

* label 1 **Dental stone** (drillable): a 40 × 30 × 25 mm block (x × y × z), filling every
  voxel of the block that no other structure occupies.
* label 2 **Bony Labyrinth**: a vestibule (ellipsoid, semi-axes 2.5 × 2 × 2 mm), three
  mutually orthogonal semicircular canals (full tori of major radius 3 mm and tube radius
  0.45 mm whose circles pass through the vestibule centre, so about 3/4 of each arc lies
  outside the vestibule) and a cochlear spiral (2.5 turns, centreline radius 4 → 1 mm, tube
  radius 0.6 mm, descending 2 mm along its axis) that starts inside the vestibule.
* label 3 **Facial Nerve**: a tube of radius 0.65 mm along a Catmull-Rom spline. It runs
  under the lateral (horizontal) canal, ≈1.7 mm from the labyrinth surface at its closest
  (``PHANTOM_STRUCTURES.nerve_labyrinth_gap_mm``), then descends and exits the block
  through the bottom (−z) face, like the mastoid segment at the stylomastoid foramen.
* label 4 **Sigmoid Sinus**: a curved slab 3 mm thick (a sector of a cylindrical shell with
  a vertical axis) towards the −x (right) face, bulging towards the labyrinth.

Frame and grid
--------------
Everything is in the ``image`` frame, LPS millimetres (+x left, +y posterior, +z superior).
The block centre is at the origin (exactly, when ``spacing_mm`` divides the block sizes, as
0.2 mm does; otherwise within half a voxel); the block spans x ∈ [−20, 20], y ∈ [−15, 15],
z ∈ [−12.5, 12.5] mm. The **top** face, from which the phantom is drilled, is the superior
face z = +12.5 mm (the highest k index): the structures lie below it (the superior canal,
the highest, ≈6 mm deep; the sinus 4.5 mm deep) and stone covers all of them.

The grid is isotropic, ``spacing_mm`` per voxel, and covers the block plus a border of at
least 2 mm of air (label 0) on every side. ``T_image_ijk = diag(s, s, s, 1)`` with the centre
of voxel (0, 0, 0) in its last column; block faces lie on voxel faces. A voxel belongs to a
structure when its centre lies inside the analytic shape (binary masks: expect errors of about
half a voxel at surfaces). Structures are clipped to the block and overwrite the stone; they
do not overlap one another.

Generation is deterministic and takes ≈0.02 s at 0.2 mm (220 × 170 × 145 voxels, one core):
every shape is evaluated only in a sub-box around it, a tube segment by segment.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from console.anatomy.segmentation import Segment, Segmentation, SegmentationError

# ----------------------------------------------------------------------------- parts


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=np.float64)
    a.setflags(write=False)
    return a


def _axis_range(axis: np.ndarray, lo: float, hi: float) -> slice:
    """Indices of the sorted voxel-centre coordinates ``axis`` within [lo, hi]."""
    return slice(int(np.searchsorted(axis, lo, "left")), int(np.searchsorted(axis, hi, "right")))


@dataclass(frozen=True, eq=False)
class Ellipsoid:
    """Solid ellipsoid: ``centre`` (3,) mm, ``semi_axes`` (3,) mm along the rows of ``axes``."""

    name: str
    centre: np.ndarray
    semi_axes: np.ndarray
    axes: np.ndarray  # (3, 3), rows are orthonormal axis directions in the image frame

    @property
    def volume_mm3(self) -> float:
        return 4.0 / 3.0 * math.pi * float(np.prod(self.semi_axes))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        half = np.sqrt(((self.axes * self.semi_axes[:, None]) ** 2).sum(0))
        return self.centre - half, self.centre + half

    def mask_on_axes(self, xs, ys, zs) -> np.ndarray:
        """Inside test on the grid of voxel centres ``xs × ys × zs`` (sorted 1-D, mm)."""
        q = (xs[:, None, None] - self.centre[0], ys[None, :, None] - self.centre[1],
             zs[None, None, :] - self.centre[2])
        s = 0.0
        for row, a in zip(self.axes, self.semi_axes, strict=True):
            s = s + ((row[0] * q[0] + row[1] * q[1] + row[2] * q[2]) / a) ** 2
        return s <= 1.0

    def distance(self, points) -> np.ndarray:
        """Euclidean distance (mm) from each of ``points`` (N, 3) to the solid (0 inside)."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        y = np.abs((p - self.centre) @ self.axes.T)  # local coordinates, first octant
        e2 = self.semi_axes**2
        outside = ((y / self.semi_axes) ** 2).sum(1) > 1.0
        out = np.zeros(len(p))
        if np.any(outside):
            yo = y[outside]
            # Closest point x_i = e_i² y_i / (t + e_i²) with t > 0 the root of
            # sum (e_i y_i / (t + e_i²))² = 1 (decreasing in t): bisection, vectorised.
            lo = np.zeros(len(yo))
            hi = np.full(len(yo), float(self.semi_axes.max())) * np.linalg.norm(yo, axis=1)
            for _ in range(80):
                t = 0.5 * (lo + hi)
                f = ((self.semi_axes * yo / (t[:, None] + e2)) ** 2).sum(1) - 1.0
                lo = np.where(f > 0, t, lo)
                hi = np.where(f > 0, hi, t)
            t = 0.5 * (lo + hi)
            x = e2 * yo / (t[:, None] + e2)
            out[outside] = np.linalg.norm(yo - x, axis=1)
        return out


@dataclass(frozen=True, eq=False)
class Torus:
    """Solid torus: centreline circle of radius ``major_radius`` about ``centre`` in the plane
    normal to ``normal``, tube radius ``tube_radius`` (all mm, image frame)."""

    name: str
    centre: np.ndarray
    normal: np.ndarray
    major_radius: float
    tube_radius: float

    @property
    def volume_mm3(self) -> float:
        return 2.0 * math.pi**2 * self.major_radius * self.tube_radius**2

    @property
    def centreline_length_mm(self) -> float:
        return 2.0 * math.pi * self.major_radius

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        half = self.major_radius * np.sqrt(np.clip(1.0 - self.normal**2, 0.0, 1.0))
        half = half + self.tube_radius
        return self.centre - half, self.centre + half

    def _dist2_to_circle(self, q0, q1, q2) -> np.ndarray:
        n = self.normal
        h = n[0] * q0 + n[1] * q1 + n[2] * q2
        rho = np.sqrt(np.maximum(q0 * q0 + q1 * q1 + q2 * q2 - h * h, 0.0))
        return (rho - self.major_radius) ** 2 + h * h

    def mask_on_axes(self, xs, ys, zs) -> np.ndarray:
        d2 = self._dist2_to_circle(xs[:, None, None] - self.centre[0],
                                   ys[None, :, None] - self.centre[1],
                                   zs[None, None, :] - self.centre[2])
        return d2 <= self.tube_radius**2

    def distance(self, points) -> np.ndarray:
        q = np.atleast_2d(np.asarray(points, dtype=np.float64)) - self.centre
        d = np.sqrt(self._dist2_to_circle(q[:, 0], q[:, 1], q[:, 2])) - self.tube_radius
        return np.maximum(d, 0.0)


@dataclass(frozen=True, eq=False)
class Tube:
    """Solid tube: every point within ``radius`` of the polyline ``points`` (N, 3) mm.

    The ends are rounded (hemispherical caps). ``points`` is dense (≤ 0.25 mm steps) along
    a smooth curve, so the polyline is the curve to within a few µm.
    """

    name: str
    points: np.ndarray
    radius: float

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())

    def length_inside_mm(self, lo, hi) -> float:
        """Centreline length inside the axis-aligned box [lo, hi] (mm), sampled finely."""
        a, b = self.points[:-1], self.points[1:]
        t = (np.arange(16) + 0.5) / 16
        mid = a[:, None, :] + t[None, :, None] * (b - a)[:, None, :]
        inside = np.all((mid >= np.asarray(lo)) & (mid <= np.asarray(hi)), axis=2).mean(1)
        return float((np.linalg.norm(b - a, axis=1) * inside).sum())

    @property
    def volume_mm3(self) -> float:
        """Analytic volume π r² L + 4/3 π r³ (both caps), ignoring self-overlap (none here)."""
        return math.pi * self.radius**2 * self.length_mm + 4.0 / 3.0 * math.pi * self.radius**3

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return self.points.min(0) - self.radius, self.points.max(0) + self.radius

    def mask_on_axes(self, xs, ys, zs) -> np.ndarray:
        """Inside test, segment by segment, each in its own bounding sub-box."""
        d2 = np.full((len(xs), len(ys), len(zs)), np.inf)
        r = self.radius
        for a, b in zip(self.points[:-1], self.points[1:], strict=True):
            lo = np.minimum(a, b) - r
            hi = np.maximum(a, b) + r
            sl = (_axis_range(xs, lo[0], hi[0]), _axis_range(ys, lo[1], hi[1]),
                  _axis_range(zs, lo[2], hi[2]))
            if any(s.start >= s.stop for s in sl):
                continue
            px = xs[sl[0], None, None] - a[0]
            py = ys[None, sl[1], None] - a[1]
            pz = zs[None, None, sl[2]] - a[2]
            ab = b - a
            L2 = float(ab @ ab)
            t = (px * ab[0] + py * ab[1] + pz * ab[2]) / L2 if L2 > 0 else 0.0 * px
            t = np.clip(t, 0.0, 1.0)
            seg = (px - t * ab[0]) ** 2 + (py - t * ab[1]) ** 2 + (pz - t * ab[2]) ** 2
            np.minimum(d2[sl], seg, out=d2[sl])
        return d2 <= r * r

    def centreline_distance(self, points) -> np.ndarray:
        """Distance (mm) from each of ``points`` (M, 3) to the centreline polyline."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        a, b = self.points[:-1], self.points[1:]
        ab = b - a
        L2 = np.maximum((ab * ab).sum(1), 1e-300)
        best = np.full(len(p), np.inf)
        for start in range(0, len(p), 256):
            q = p[start:start + 256, None, :] - a[None]
            t = np.clip((q * ab[None]).sum(2) / L2, 0.0, 1.0)
            d2 = ((q - t[..., None] * ab[None]) ** 2).sum(2)
            best[start:start + 256] = np.sqrt(d2.min(1))
        return best

    def distance(self, points) -> np.ndarray:
        """Distance (mm) from each of ``points`` (M, 3) to the solid tube (0 inside)."""
        return np.maximum(self.centreline_distance(points) - self.radius, 0.0)


@dataclass(frozen=True, eq=False)
class CylindricalSlab:
    """Sector of a thick cylindrical shell with a vertical (z) axis through ``axis_xy``:
    radius in [``inner_radius``, ``outer_radius``], azimuth (about +z, from +x) within
    ``half_angle_rad`` of ``mid_angle_rad``, z in [``z_min``, ``z_max``] (mm)."""

    name: str
    axis_xy: np.ndarray
    inner_radius: float
    outer_radius: float
    mid_angle_rad: float
    half_angle_rad: float
    z_min: float
    z_max: float

    @property
    def thickness_mm(self) -> float:
        return self.outer_radius - self.inner_radius

    @property
    def volume_mm3(self) -> float:
        return (self.half_angle_rad * (self.outer_radius**2 - self.inner_radius**2)
                * (self.z_max - self.z_min))

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        ang = self.mid_angle_rad + np.linspace(-self.half_angle_rad, self.half_angle_rad, 721)
        rad = np.array([self.inner_radius, self.outer_radius])
        x = self.axis_xy[0] + np.outer(rad, np.cos(ang))
        y = self.axis_xy[1] + np.outer(rad, np.sin(ang))
        pad = 1e-3 * self.outer_radius  # the sampled arc may miss the extreme by a hair
        return (np.array([x.min() - pad, y.min() - pad, self.z_min]),
                np.array([x.max() + pad, y.max() + pad, self.z_max]))

    def mask_on_axes(self, xs, ys, zs) -> np.ndarray:
        dx = xs[:, None] - self.axis_xy[0]
        dy = ys[None, :] - self.axis_xy[1]
        rad = np.hypot(dx, dy)
        # Azimuth relative to the sector's middle, wrapped to (-pi, pi].
        rel = np.angle(np.exp(1j * (np.arctan2(dy, dx) - self.mid_angle_rad)))
        inside_xy = ((rad >= self.inner_radius) & (rad <= self.outer_radius)
                     & (np.abs(rel) <= self.half_angle_rad))
        inside_z = (zs >= self.z_min) & (zs <= self.z_max)
        return inside_xy[:, :, None] & inside_z[None, None, :]

    def radial_distance(self, points) -> np.ndarray:
        """Distance (mm) of each point's projection from the vertical axis."""
        p = np.atleast_2d(np.asarray(points, dtype=np.float64))
        return np.hypot(p[:, 0] - self.axis_xy[0], p[:, 1] - self.axis_xy[1])


# ----------------------------------------------------------------------------- geometry


def _catmull_rom(control: np.ndarray, step_mm: float = 0.2) -> np.ndarray:
    """Centripetal Catmull-Rom spline through ``control`` (K, 3), sampled every ≈``step_mm``."""
    P = np.asarray(control, dtype=np.float64)
    P = np.vstack([2 * P[0] - P[1], P, 2 * P[-1] - P[-2]])  # reflected end points
    out = [P[1][None]]
    for i in range(1, len(P) - 2):
        p0, p1, p2, p3 = P[i - 1], P[i], P[i + 1], P[i + 2]
        t0 = 0.0
        t1 = t0 + np.linalg.norm(p1 - p0) ** 0.5
        t2 = t1 + np.linalg.norm(p2 - p1) ** 0.5
        t3 = t2 + np.linalg.norm(p3 - p2) ** 0.5
        n = max(2, int(math.ceil(np.linalg.norm(p2 - p1) / step_mm)) * 2)
        t = np.linspace(t1, t2, n + 1)[1:, None]
        a1 = (t1 - t) / (t1 - t0) * p0 + (t - t0) / (t1 - t0) * p1
        a2 = (t2 - t) / (t2 - t1) * p1 + (t - t1) / (t2 - t1) * p2
        a3 = (t3 - t) / (t3 - t2) * p2 + (t - t2) / (t3 - t2) * p3
        b1 = (t2 - t) / (t2 - t0) * a1 + (t - t0) / (t2 - t0) * a2
        b2 = (t3 - t) / (t3 - t1) * a2 + (t - t1) / (t3 - t1) * a3
        out.append((t2 - t) / (t2 - t1) * b1 + (t - t1) / (t2 - t1) * b2)
    return np.vstack(out)


def _spiral(centre, p, q, axis, r0, r1, turns, rise, step_mm=0.2) -> np.ndarray:
    """Planar-ish spiral: centre + r(φ)(cos φ p + sin φ q) + h(φ) axis, r and h linear in φ."""
    phi_max = 2.0 * math.pi * turns
    # Uniform in angle, at most ``step_mm`` apart on the widest turn.
    phi = np.linspace(0.0, phi_max, int(math.ceil(phi_max * max(r0, r1) / step_mm)) + 1)
    r = r0 + (r1 - r0) * phi / phi_max
    h = rise * phi / phi_max
    return (centre + (r * np.cos(phi))[:, None] * p + (r * np.sin(phi))[:, None] * q
            + h[:, None] * axis)


@dataclass(frozen=True, eq=False)
class Spiral:
    """Parameters of the cochlear centreline: about the line through ``centre`` along the unit
    ``axis``, radius ``r_start`` → ``r_end`` and height 0 → ``rise`` along ``axis``, both
    linear in the angle, over ``turns`` turns, starting in direction ``start_dir`` (mm)."""

    centre: np.ndarray
    axis: np.ndarray
    start_dir: np.ndarray
    r_start: float
    r_end: float
    turns: float
    rise: float

    def points(self, step_mm: float = 0.2) -> np.ndarray:
        return _spiral(self.centre, self.start_dir, np.cross(self.axis, self.start_dir),
                       self.axis, self.r_start, self.r_end, self.turns, self.rise, step_mm)


@dataclass(frozen=True, eq=False)
class SegmentInfo:
    """Name, label value, display colour (RGB 0..1) and drillable flag of one phantom segment."""

    name: str
    label: int
    color: tuple[float, float, float]
    drillable: bool = False


@dataclass(frozen=True, eq=False)
class PhantomGeometry:
    """The analytic geometry of the phantom (image frame, LPS mm). See the module docstring.

    ``labyrinth_parts`` are the shapes whose union is the Bony Labyrinth;
    ``nerve_labyrinth_gap_mm`` is the analytic closest distance between the surfaces of the
    facial nerve and of the labyrinth (the minimum, over the densely sampled nerve centreline,
    of the exact distance to each labyrinth part, minus the nerve radius).
    """

    block_size_mm: tuple[float, float, float]
    block_centre_mm: tuple[float, float, float]
    border_mm: float
    top_face: str
    segments: tuple[SegmentInfo, ...]
    vestibule: Ellipsoid
    canals: tuple[Torus, Torus, Torus]
    cochlea: Tube
    cochlea_spiral: Spiral
    facial_nerve: Tube
    sigmoid_sinus: CylindricalSlab
    nerve_labyrinth_gap_mm: float = field(default=float("nan"))

    @property
    def labyrinth_parts(self) -> tuple:
        return (self.vestibule, *self.canals, self.cochlea)

    @property
    def block_bounds_mm(self) -> tuple[np.ndarray, np.ndarray]:
        """Analytic block box ``(lo, hi)`` (mm); the grid's block may differ by < 1 voxel."""
        c = np.asarray(self.block_centre_mm)
        h = 0.5 * np.asarray(self.block_size_mm)
        return c - h, c + h

    def parts_by_label(self) -> dict[int, tuple]:
        """Analytic parts of each structure label (2, 3, 4); label 1 is the rest of the block."""
        return {2: self.labyrinth_parts, 3: (self.facial_nerve,), 4: (self.sigmoid_sinus,)}

    def labyrinth_distance(self, points) -> np.ndarray:
        """Exact distance (mm) from ``points`` (N, 3) to the labyrinth (union of its parts)."""
        return np.min([part.distance(points) for part in self.labyrinth_parts], axis=0)


def _build_geometry() -> PhantomGeometry:
    alpha = math.radians(45.0)  # the vertical canals' planes are at 45° to the sagittal plane
    e1 = np.array([math.cos(alpha), math.sin(alpha), 0.0])   # +x +y: left-posterior
    e2 = np.array([-math.sin(alpha), math.cos(alpha), 0.0])  # -x +y: right-posterior
    ez = np.array([0.0, 0.0, 1.0])
    V = np.array([1.0, -3.0, 0.0])  # vestibule centre
    R, r = 3.0, 0.45
    vestibule = Ellipsoid("vestibule", _frozen(V), _frozen([2.5, 2.0, 2.0]),
                          _frozen([e1, e2, ez]))
    # Each canal's centreline circle passes through the vestibule centre; the three tangents
    # there are mutually orthogonal and the circles meet only at V.
    canals = (
        Torus("superior canal", _frozen(V + R * ez), _frozen(e2), R, r),   # bulges up
        Torus("posterior canal", _frozen(V + R * e2), _frozen(e1), R, r),  # bulges along e2
        Torus("lateral canal", _frozen(V + R * e1), _frozen(ez), R, r),    # horizontal
    )
    # Cochlea: starts 1 mm below V inside the vestibule and spirals inwards and down about a
    # vertical axis 4 mm from the start along -e1 (right-anterior of V, away from the
    # lateral canal).
    start = V - 1.0 * ez
    spiral = Spiral(centre=_frozen(start - 4.0 * e1), axis=_frozen(-ez), start_dir=_frozen(e1),
                    r_start=4.0, r_end=1.0, turns=2.5, rise=2.0)
    cochlea = Tube("cochlea", _frozen(spiral.points()), 0.6)
    # Facial nerve: from an internal end in the stone (+x, -y of the lateral canal), along e2
    # under the canal's outer rim (closest there), then posteriorly and down, leaving the
    # block through the bottom face (z = -12.5) at about (3.8, 8.7).
    under = V + (2 * R + 2.45) * e1 - 1.55 * ez  # below-lateral of the rim: ≈1.74 mm gap
    knee = under + 4.5 * e2 - 1.5 * ez
    control = np.array([
        under - 5.0 * e2,
        under - 2.0 * e2,
        under + 2.0 * e2,
        knee,
        [knee[0], knee[1] + 2.3, -7.0],
        [knee[0], knee[1] + 2.5, -14.0],  # 1.5 mm beyond the bottom face
    ])
    nerve = Tube("facial nerve", _frozen(_catmull_rom(control)), 0.65)
    sinus = CylindricalSlab("sigmoid sinus", _frozen([-45.0, 0.0]), inner_radius=32.0,
                            outer_radius=35.0, mid_angle_rad=0.0,
                            half_angle_rad=math.radians(20.0), z_min=-9.0, z_max=8.0)
    segments = (
        SegmentInfo("Dental stone", 1, (0.945098, 0.929412, 0.862745), drillable=True),
        SegmentInfo("Bony Labyrinth", 2, (0.356863, 0.482353, 0.356863)),
        SegmentInfo("Facial Nerve", 3, (0.956863, 0.839216, 0.192157)),
        SegmentInfo("Sigmoid Sinus", 4, (0.0, 0.592157, 0.807843)),
    )
    geo = PhantomGeometry(
        block_size_mm=(40.0, 30.0, 25.0), block_centre_mm=(0.0, 0.0, 0.0), border_mm=2.0,
        top_face="+z (superior, z = +12.5 mm, highest k)", segments=segments,
        vestibule=vestibule, canals=canals, cochlea=cochlea, cochlea_spiral=spiral,
        facial_nerve=nerve,
        sigmoid_sinus=sinus,
    )
    gap = float(geo.labyrinth_distance(nerve.points).min() - nerve.radius)
    return replace(geo, nerve_labyrinth_gap_mm=gap)


#: The analytic geometry the phantom is rasterised from (image frame, LPS mm).
PHANTOM_STRUCTURES: PhantomGeometry = _build_geometry()


# ----------------------------------------------------------------------------- raster


@dataclass(frozen=True)
class PhantomGrid:
    """The voxel grid of ``make_phantom(spacing_mm)``: shape, ``T_image_ijk`` and the block.

    ``block`` is the ijk slice triple of the block; ``axes`` the voxel-centre coordinates
    (mm) along x, y, z.
    """

    spacing_mm: float
    shape: tuple[int, int, int]
    T_image_ijk: np.ndarray
    block: tuple[slice, slice, slice]
    axes: tuple[np.ndarray, np.ndarray, np.ndarray]


def phantom_grid(spacing_mm: float = 0.2) -> PhantomGrid:
    """The grid ``make_phantom(spacing_mm)`` uses (no voxels are computed)."""
    s = float(spacing_mm)
    if not (math.isfinite(s) and 0.01 <= s <= 2.0):
        raise SegmentationError(f"phantom: spacing_mm must be in [0.01, 2] mm, got {spacing_mm!r}")
    geo = PHANTOM_STRUCTURES
    size = np.asarray(geo.block_size_mm)
    n_block = np.maximum(np.rint(size / s).astype(int), 1)
    n_border = int(math.ceil(geo.border_mm / s - 1e-9))
    shape = tuple(int(n) for n in n_block + 2 * n_border)
    # Block centre at the analytic centre: block lower face at centre - n_block*s/2.
    lower = np.asarray(geo.block_centre_mm) - 0.5 * n_block * s
    origin = lower - n_border * s + 0.5 * s
    T = np.eye(4)
    T[:3, :3] *= s
    T[:3, 3] = origin
    block = tuple(slice(n_border, n_border + int(n)) for n in n_block)
    axes = tuple(origin[d] + s * np.arange(shape[d]) for d in range(3))
    return PhantomGrid(s, shape, T, block, axes)  # type: ignore[arg-type]


def rasterize_part(part, grid: PhantomGrid) -> tuple[tuple[slice, slice, slice], np.ndarray]:
    """Voxels of one analytic ``part`` on ``grid``, clipped to the block.

    Returns ``(box, mask)``: ``box`` an ijk slice triple inside ``grid.block`` and ``mask`` a
    boolean array of the box's shape, true where the voxel centre lies inside the part.
    """
    lo, hi = part.bounds()
    box = []
    for d in range(3):
        sl = _axis_range(grid.axes[d], lo[d], hi[d])
        start = max(sl.start, grid.block[d].start)
        box.append(slice(start, max(start, min(sl.stop, grid.block[d].stop))))
    box = tuple(box)
    mask = part.mask_on_axes(*(grid.axes[d][box[d]] for d in range(3)))
    return box, mask  # type: ignore[return-value]


#: Peak memory per phantom voxel of building its fields (bytes): ``vfconsole sdf build phantom
#: --spacing 0.1`` (43 M voxels) peaked at 467 MB resident (≈11 B/voxel), with room for the
#: drill volume and the meshes a console builds beside them.
BYTES_PER_VOXEL = 16


def available_memory_bytes() -> int | None:
    """Memory the kernel says can be allocated without swapping (``MemAvailable`` of
    ``/proc/meminfo``), or None where that is not known."""
    try:
        with open("/proc/meminfo") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_phantom_fits(grid: PhantomGrid, available: int | None = None) -> None:
    """SegmentationError when the phantom on ``grid`` needs more memory than is available
    (``available`` bytes; None: :func:`available_memory_bytes`), naming its grid, the need and
    the finest spacing that fits — rather than a MemoryError, or the kernel's OOM killer."""
    available = available_memory_bytes() if available is None else available
    voxels = math.prod(grid.shape)
    need = voxels * BYTES_PER_VOXEL
    if available is None or need <= available:
        return
    finest = math.ceil(grid.spacing_mm * (need / available) ** (1 / 3) * 100 - 1e-9) / 100
    raise SegmentationError(
        f"phantom at spacing {grid.spacing_mm:g} mm: {voxels / 1e6:.0f} M voxels "
        f"({' x '.join(map(str, grid.shape))}) need about {need / 1e9:.1f} GB to build, this "
        f"machine has {available / 1e9:.1f} GB available: use a spacing of at least "
        f"{finest:g} mm (--spacing)")


def make_phantom(spacing_mm: float = 0.2) -> Segmentation:
    """The dental-stone phantom on an isotropic ``spacing_mm`` grid (see the module docstring).

    One uint8 label layer: 0 air, 1 Dental stone (drillable), 2 Bony Labyrinth, 3 Facial
    Nerve, 4 Sigmoid Sinus. ``T_image_ijk = diag(s, s, s, 1)`` plus the origin that centres
    the block on (0, 0, 0) mm; the top (drilled) face is +z. Deterministic; ≈0.02 s at 0.2 mm.
    SegmentationError when the grid would not fit in memory (:func:`check_phantom_fits`).
    """
    grid = phantom_grid(spacing_mm)
    check_phantom_fits(grid)
    geo = PHANTOM_STRUCTURES
    labels = np.zeros(grid.shape, dtype=np.uint8)
    labels[grid.block] = 1
    for label in (4, 2, 3):
        for part in geo.parts_by_label()[label]:
            box, mask = rasterize_part(part, grid)
            labels[box][mask] = label
    segments = [
        Segment(name=s.name, label=s.label, layers=(0,), color=s.color,
                segment_id=s.name.lower().replace(" ", "_"), drillable=s.drillable)
        for s in geo.segments
    ]
    return Segmentation(layers=[labels], segments=segments, T_image_ijk=grid.T_image_ijk,
                        source="phantom", source_space="LPS")


__all__ = [
    "PHANTOM_STRUCTURES", "PhantomGeometry", "PhantomGrid", "SegmentInfo",
    "Ellipsoid", "Torus", "Tube", "CylindricalSlab", "Spiral",
    "make_phantom", "phantom_grid", "rasterize_part",
]
