"""The console's 3D scene: anatomy, robot and drill, forces, proximity, the virtual hand.

World frame of the viewer = the **image** frame (LPS, mm; +z superior is "up"). The scene tree
mirrors the frame tree (docs/architecture.md):

- ``/anatomy/<name>``: the critical anatomies (one mesh each, Slicer colour), sent once;
  ``/anatomy/bone/<chunk>`` the remaining drillable material (semi-transparent, one mesh
  per display chunk, re-meshed where drilled) and ``/anatomy/damage/<chunk>`` damaged
  critical voxels (red);
- ``/robot`` at the loop's ``T_image_robot``; ``/robot/ee`` at the snapshot's ``T_robot_ee``
  (hidden where the loop could not place the burr in the image);
  ``/robot/ee/drill`` with its ``shaft`` and ``burr`` (burr centre at the loop's
  ``p_ee_tip`` in the ee frame, live burr radius);
- ``/forces/{hand,fixture,compliance}``: ``F_H``, ``F_SDF``, ``F_C`` from the burr's surface,
  :data:`FORCE_SCALE_MM_PER_N` mm per N, rotated from the robot into the image frame;
- ``/proximity/lines``: burr centre → nearest point of every anatomy within τf (amber
  between τ0 and τf, red inside τ0); ``/proximity/label``: the nearest anatomy and distance;
- ``/hand``: the virtual hand, a translation gizmo the operator drags (image mm).

:meth:`Scene.update` runs at ≈30 Hz on the app's UI thread, beside the 1 kHz loop that
shares the GIL: it only assigns a few small arrays (viser sends only what changed), all in
one ``server.atomic()`` block.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import viser

from ..frames import matrix_to_quat, perpendiculars
from ..surface.access import Client

#: Force arrows: mm of arrow per N of force (a 1 N push reads as a 4 mm arrow beside a 1 mm
#: burr; the whole phantom is ≈60 mm).
FORCE_SCALE_MM_PER_N = 4.0
#: Arrow geometry (mm): thick enough to read at the framed distance.
ARROW_SHAFT_MM = 0.35
ARROW_HEAD_RADIUS_MM = 0.9
ARROW_HEAD_LENGTH_MM = 1.6
#: Proximity lines: width on screen (px), drawn over the meshes.
LINE_WIDTH_PX = 5.0
#: Sideways shift (mm) of an arrow's start, by force key (others 0): F_C often equals F_SDF
#: (the fixture's push is then all the compliance command holds), and two coincident arrows
#: showed one colour, or flickered between the two. F_C is drawn beside F_SDF instead.
ARROW_SIDE_MM = {"compliance": 2.0 * ARROW_HEAD_RADIUS_MM}
#: Arrows shorter than this (mm) are hidden rather than drawn as a stub.
MIN_ARROW_MM = 0.05
#: (key, label, Snapshot attribute, colour RGB 0..255) of the force arrows: hues far apart
#: (blue, magenta, teal) and far from the lines' amber and red, so that shading, which lifts
#: a lit face towards white, keeps each one told apart.
FORCES = (
    ("hand", "F_H (hand)", "f_hand", (30, 90, 220)),
    ("fixture", "F_SDF (fixture)", "f_sdf", (200, 30, 200)),
    ("compliance", "F_C (compliance)", "f_c", (0, 160, 150)),
)
#: Proximity line colours by zone (beyond τf: not drawn).
ZONE_AMBER = (255, 170, 0)
ZONE_RED = (220, 20, 20)
ZONE_GREEN = (40, 170, 60)  # beyond τf (legend only: such lines are not drawn)
#: Colours of the drillable bone and of damaged critical voxels.
BONE_OPACITY = 0.35
DAMAGE_COLOR = (230, 0, 0)
#: Clipping planes (mm).
CAMERA_NEAR_MM = 1.0
CAMERA_FAR_MM = 2000.0
#: The viewer's vertical field of view (viser's default, 75°).
CAMERA_FOV_RAD = math.radians(75.0)
#: The framed anatomy's largest side fills this fraction of the view's height.
FRAME_FILL = 0.8
#: Camera direction from the anatomy centre for the oblique start view (image frame:
#: left, anterior, superior).
CAMERA_DIRECTION = np.array([0.45, -0.6, 0.65])
#: The close view along the drill: the camera this far behind the burr (mm).
DRILL_VIEW_MM = 45.0
#: The views the operator can pick (:meth:`Scene.view`), the first is the start view.
VIEWS = ("Oblique", "Top", "Lateral", "Along the drill")
#: Burr and shaft look (the halo is a wireframe shell that shows through the hand gizmo).
BURR_COLOR = (225, 228, 238)  # steel: no hue of the arrows' or lines'
BURR_HALO_COLOR = (70, 70, 80)  # dark grey: no hue of the arrows' or lines' either
BURR_HALO_MM = 0.8
SHAFT_COLOR = (150, 150, 160)
SHAFT_RADIUS_MM = 0.6
#: The shaft is see-through: the fixture's push on a burr resting on an anatomy's top points
#: up the shaft, and an opaque shaft hid that arrow inside it.
SHAFT_OPACITY = 0.35
HAND_SCALE_MM = 10.0


@dataclasses.dataclass(frozen=True)
class SceneDetail:
    """How much the 3D scene asks of the page's renderer (docs/architecture.md, the web
    console: a page without a GPU draws with software WebGL, and the browser's main thread
    waits for each frame, so the panels, the banner included, follow only as fast as frames).

    Attributes:
        name: ``"full"`` or ``"light"`` (what start-up prints).
        environment_map: image-based lighting (viser's default HDRI); off, the default
            lights alone light the meshes (the costliest per-pixel term in software WebGL).
        bone_step: the drillable bone's display blocks (``BoneMesher(step=…)``): about
            ``step``² fewer faces, surfaces up to ``step − 1`` voxels outwards.
        anatomy_faces: faces of all critical anatomy meshes together (decimated to it);
            None: the mesher's own budget (``meshes.DEFAULT_MAX_FACES_TOTAL``).
        page_pixel_ratio: the canvas's pixel ratio forced on every page (viser's
            ``fixedDpr``), or None for the browser's own (adaptive) one.
    """

    name: str
    environment_map: bool
    bone_step: int
    anatomy_faces: int | None
    page_pixel_ratio: float | None

    def mesh_budget(self) -> dict:
        """Keyword arguments of ``meshes.anatomy_meshes`` for this detail's face budget."""
        return {} if self.anatomy_faces is None else {"max_faces_total": self.anatomy_faces}


#: The scene as built for a page with a GPU.
FULL_DETAIL = SceneDetail("full", environment_map=True, bone_step=1, anatomy_faces=None,
                          page_pixel_ratio=None)
#: The scene for a page drawn without a GPU (software WebGL on a 2-core machine: a frame of
#: the full scene took 1.5–5 s of the page's main thread, one of this ≈0.3 s;
#: bench/page_frames.py measures both).
LIGHT_DETAIL = SceneDetail("light", environment_map=False, bone_step=4, anatomy_faces=30_000,
                           page_pixel_ratio=0.5)
SCENE_DETAILS = {d.name: d for d in (FULL_DETAIL, LIGHT_DETAIL)}


def force_legend_html() -> str:
    """HTML legend of the force arrows (with their scale) and of the proximity lines."""
    def swatch(rgb) -> str:
        return f"<span style='color:{_css(rgb)};font-size:1.2em'>&#9632;</span>"

    rows = "".join(f"<div>{swatch(c)} {label}</div>" for _, label, _, c in FORCES)
    return (f"<div style='font-size:0.9em'><b>Forces</b> from the burr, "
            f"{FORCE_SCALE_MM_PER_N:g} mm per N{rows}"
            f"<div style='margin-top:4px'><b>Proximity</b> burr &rarr; nearest point</div>"
            f"<div>{swatch(ZONE_AMBER)} &tau;0 &le; d &lt; &tau;f &nbsp; {swatch(ZONE_RED)} "
            f"d &lt; &tau;0 &nbsp; (none beyond &tau;f)</div></div>")


def _css(rgb) -> str:
    return "#{:02x}{:02x}{:02x}".format(*rgb)


def _rgb255(color) -> tuple[int, int, int]:
    """A 0..1 RGB colour (Slicer) as 0..255 ints."""
    return tuple(int(min(255, max(0, round(float(c) * 255)))) for c in color[:3])


def anatomy_box(stats) -> tuple[np.ndarray, float]:
    """Centre (3,) image mm and largest side (mm) of the box around every segment
    (``stats``: ``SegmentStats`` of the segmentation)."""
    boxes = [st.bbox_mm for st in stats if st.bbox_mm is not None]
    if not boxes:
        return np.zeros(3), 50.0
    lo = np.min([b[0] for b in boxes], axis=0)
    hi = np.max([b[1] for b in boxes], axis=0)
    return (lo + hi) / 2.0, float(np.max(hi - lo))


def framing_distance(extent_mm: float) -> float:
    """Camera distance (mm) at which a box of largest side ``extent_mm`` fits the view: its
    bounding sphere (radius ``extent·√3/2``) spans :data:`FRAME_FILL` of the vertical field
    of view."""
    r = max(float(extent_mm), 1.0) * math.sqrt(3.0) / 2.0
    return r / (FRAME_FILL * math.sin(CAMERA_FOV_RAD / 2.0))


def camera_pose(center_mm: np.ndarray, extent_mm: float,
                direction=CAMERA_DIRECTION) -> tuple[np.ndarray, np.ndarray]:
    """Camera (position, look_at), image mm, framing a box of largest side ``extent_mm``
    around ``center_mm`` from ``direction`` (image frame; the oblique start view by default),
    +z up."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    c = np.asarray(center_mm, dtype=float)
    return c + framing_distance(extent_mm) * d, c.copy()


def cylinder_mesh(radius_mm: float, p0, p1, sections: int = 16) -> tuple[np.ndarray, np.ndarray]:
    """A closed cylinder of ``radius_mm`` round the segment ``p0`` → ``p1`` ((3,) each, mm,
    any frame): vertices (2·sections + 2, 3) float32 in that frame, faces (4·sections, 3)
    int32 wound outward. (trimesh's own cost the console 0.7 s of imports at start-up.)"""
    p0, p1 = np.asarray(p0, np.float64), np.asarray(p1, np.float64)
    e1, e2 = perpendiculars(p1 - p0)
    a = 2.0 * np.pi * np.arange(sections) / sections
    ring = radius_mm * (np.cos(a)[:, None] * e1 + np.sin(a)[:, None] * e2)
    vertices = np.vstack([p0 + ring, p1 + ring, p0, p1]).astype(np.float32)
    n, i = sections, np.arange(sections)
    j = (i + 1) % n
    # perpendiculars() is right-handed with p1 − p0: the rings run counter-clockwise seen
    # from p1, so (i, j, n + j) faces outward, the p1 cap (2n + 1) is (n + i, n + j, cap).
    side = np.concatenate([np.stack([i, j, n + j], 1), np.stack([i, n + j, n + i], 1)])
    caps = np.concatenate([np.stack([np.full(n, 2 * n), j, i], 1),
                           np.stack([np.full(n, 2 * n + 1), n + i, n + j], 1)])
    return vertices, np.concatenate([side, caps]).astype(np.int32)


def _same_mesh(handle, mesh) -> bool:
    """Whether a mesh node already shows exactly ``mesh``."""
    v, f = handle.vertices, handle.faces
    return (v.shape == mesh.vertices.shape and f.shape == mesh.faces.shape
            and np.array_equal(v, mesh.vertices) and np.array_equal(f, mesh.faces))


def _pose(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position) of a rigid 4×4 transform (viser's pose of a child in its parent)."""
    return matrix_to_quat(T[:3, :3], tol=1e-3), np.asarray(T[:3, 3], dtype=np.float64)


class Scene:
    """The 3D scene of one :class:`~console.surface.Console` on a viser server.

    Args:
        server: the running viser server (:func:`console.ui.server.open_server`).
        console: the console; read: ``seg``, ``fields``, ``T_image_robot``,
            ``loop.config.p_ee_tip``, ``params.current``, ``rig.drill``; called:
            ``set_hand_image``, ``reset_hand``, ``hand_target_image``, ``tip_image``.
        meshes: build anatomy and bone meshes (False: robot, forces and hand only).
        detail: :data:`FULL_DETAIL` or :data:`LIGHT_DETAIL` (see :class:`SceneDetail`).
    """

    def __init__(self, server: viser.ViserServer, console, *, meshes: bool = True,
                 detail: SceneDetail = FULL_DETAIL) -> None:
        self.server = server
        self.console = console
        self.detail = detail
        #: event → who sent it (set by the panels to their page control; "ui" until then).
        self.source_of = lambda event: "ui"
        self.updates_sent = 0
        self.mesh_updates = 0
        self._last_tick = -1
        self._params = None
        self._tau0 = self._tauf = None
        self._burr_r = float(console.params.current.burr_radius_mm)
        self._T_image_robot_shown = self._loop_T_image_robot()
        self._R_image_robot = np.array(self._T_image_robot_shown[:3, :3], dtype=np.float64)
        self._p_ee_tip = np.array(console.loop.config.p_ee_tip, dtype=np.float64)
        self._arrow_pts = {k: np.zeros((1, 2, 3), np.float32) for k, *_ in FORCES}
        self._label_text = ""
        self.dragging = False  # the operator holds the hand gizmo
        self._names_on = True  # the "Anatomy names" switch
        self._names_near: frozenset = frozenset()  # anatomies within τf (their names hidden)
        self.center_mm, self.extent_mm = self._anatomy_box()

        scene = server.scene
        scene.set_up_direction("+z")
        if not detail.environment_map:
            scene.configure_environment_map(hdri=None)
        self.anatomy: dict[str, viser.MeshHandle] = {}
        self.bone: dict[tuple, viser.MeshHandle] = {}
        self.damage: dict[tuple, viser.MeshHandle] = {}
        self._mesher = None
        self._retake = np.zeros((0, 3), np.int64)
        self.last_mesh_s = 0.0
        self._add_grid()
        if meshes:
            self._add_critical_meshes()
            self._add_bone()
        self._add_robot()
        self._add_forces()
        self._add_proximity()
        self._add_hand()
        self._set_initial_camera()
        server.on_client_connect(self._on_connect)

    # ------------------------------------------------------------------ building
    def _anatomy_box(self) -> tuple[np.ndarray, float]:
        return anatomy_box(self.console.stats.values())

    def _add_grid(self) -> None:
        """100 mm grid, 10 mm cells, in the axial plane under the anatomy."""
        boxes = [st.bbox_mm for st in self.console.stats.values() if st.bbox_mm is not None]
        z = min(b[0][2] for b in boxes) if boxes else 0.0
        self.grid = self.server.scene.add_grid(
            "/grid", width=100.0, height=100.0, plane="xy", cell_size=10.0, section_size=50.0,
            fade_distance=600.0, position=(self.center_mm[0], self.center_mm[1], z))

    def _add_critical_meshes(self) -> None:
        """``/anatomy/<name>``: every critical anatomy once, with its Slicer colour."""
        from ..anatomy import meshes

        names = list(self.console.fields.names)
        for m in meshes.anatomy_meshes(self.console.seg, names=names,
                                       **self.detail.mesh_budget()):
            self.anatomy[m.name] = self.server.scene.add_mesh_simple(
                f"/anatomy/{m.name}", vertices=m.vertices, faces=m.faces,
                color=_rgb255(m.color), side="double")
        self._add_name_labels(names)

    def _add_name_labels(self, names) -> None:
        """``/labels/<name>``: each critical anatomy's name above the top of its box (drawn
        over the meshes, so a name is never hidden)."""
        self.name_labels: dict[str, viser.LabelHandle] = {}
        for name in names:
            st = self.console.stats.get(name)
            if st is None or st.bbox_mm is None:
                continue
            lo, hi = (np.asarray(v, dtype=float) for v in st.bbox_mm)
            top = np.array([(lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2, hi[2] + 1.0])
            self.name_labels[name] = self.server.scene.add_label(
                f"/labels/{name}", text=name, position=top, anchor="bottom-center",
                font_screen_scale=0.8)

    def show_name_labels(self, on: bool) -> None:
        """The operator's "Anatomy names" switch (the anatomies the burr is within τf of stay
        without theirs: :meth:`_sync_name_labels`)."""
        self._names_on = bool(on)
        self._sync_name_labels(self._names_near)

    def _sync_name_labels(self, near: frozenset) -> None:
        """Name labels shown where switched on, except over the anatomies in ``near`` (within
        τf of the burr): the proximity label names those, and a name drawn over the burr
        hid the fixture's arrows and distance lines at surgical scale."""
        self._names_near = near
        for name, h in getattr(self, "name_labels", {}).items():
            h.visible = self._names_on and name not in near

    def _add_bone(self) -> None:
        """``/anatomy/bone/*`` and ``/anatomy/damage/*``: the drill volume's display chunks."""
        from ..anatomy import meshes

        self._bone_rgb = _rgb255(meshes.bone_color(self.console.seg))
        self._mesher = meshes.BoneMesher(self.console.rig.drill, step=self.detail.bone_step)
        self._apply_chunks(self._mesher.initial())

    def _add_robot(self) -> None:
        """``/robot`` (image ← robot), ``/robot/ee`` (robot ← ee), ``/robot/ee/drill``."""
        scene = self.server.scene
        q, t = _pose(self._loop_T_image_robot())
        self.robot = scene.add_frame("/robot", axes_length=10.0, axes_radius=0.5, wxyz=q,
                                     position=t)
        self.ee = scene.add_frame("/robot/ee", axes_length=8.0, axes_radius=0.4)
        self.drill = scene.add_frame("/robot/ee/drill", show_axes=False)
        tip = self._p_ee_tip
        if np.linalg.norm(tip) > 1e-6:
            vertices, faces = cylinder_mesh(SHAFT_RADIUS_MM, tip, np.zeros(3), sections=16)
            self.shaft = scene.add_mesh_simple(
                "/robot/ee/drill/shaft", vertices=vertices, faces=faces, color=SHAFT_COLOR,
                opacity=SHAFT_OPACITY, cast_shadow=False)
        self.burr = scene.add_icosphere("/robot/ee/drill/burr", radius=self._burr_r,
                                        color=BURR_COLOR, subdivisions=3, position=tip)
        # A wireframe shell round the burr: it shows through the hand gizmo and the bone.
        self.burr_halo = scene.add_icosphere(
            "/robot/ee/drill/burr_halo", radius=self._burr_r + BURR_HALO_MM,
            color=BURR_HALO_COLOR, subdivisions=1, wireframe=True, position=tip,
            cast_shadow=False, receive_shadow=False)
        self.tip_axes = scene.add_frame("/robot/ee/drill/burr/axes", axes_length=5.0,
                                        axes_radius=0.2)

    def _add_forces(self) -> None:
        """One arrow node per force (hidden until the first valid snapshot)."""
        self.arrows: dict[str, viser.ArrowsHandle] = {}
        for key, _, _, color in FORCES:
            self.arrows[key] = self.server.scene.add_arrows(
                f"/forces/{key}", points=self._arrow_pts[key], colors=color,
                shaft_radius=ARROW_SHAFT_MM, head_radius=ARROW_HEAD_RADIUS_MM,
                head_length=ARROW_HEAD_LENGTH_MM, visible=False)

    def _add_proximity(self) -> None:
        self.lines = self.server.scene.add_line_segments(
            "/proximity/lines", points=np.zeros((1, 2, 3), np.float32), colors=ZONE_AMBER,
            thickness=LINE_WIDTH_PX, thickness_units="screen", visible=False)
        self.label = self.server.scene.add_label(
            # Hanging below and right of the burr: the fixture's push on a burr at the top of
            # an anatomy points up, and a label above the burr covered its arrow.
            "/proximity/label", text="", visible=False, anchor="top-left",
            font_screen_scale=1.0)

    def _add_hand(self) -> None:
        """``/hand``: translation-only gizmo; dragging pulls the burr toward it."""
        # No plane sliders (their squares sit on the burr) and see-through, so the burr and
        # its halo stay visible under the gizmo.
        self.hand = self.server.scene.add_transform_controls(
            "/hand", scale=HAND_SCALE_MM, disable_rotations=True, disable_sliders=True,
            depth_test=False, opacity=0.6, position=self.console.tip_image())
        self.hand.on_update(self._on_hand)

    def _set_initial_camera(self) -> None:
        pos, look = self.camera_pose()
        cam = self.server.initial_camera
        cam.position, cam.look_at = pos, look
        cam.up = (0.0, 0.0, 1.0)
        cam.near, cam.far = CAMERA_NEAR_MM, CAMERA_FAR_MM

    def camera_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The start view: oblique, framed on the whole segmentation."""
        return camera_pose(self.center_mm, self.extent_mm)

    def view(self, name: str, snap=None) -> tuple[np.ndarray, np.ndarray]:
        """Camera (position, look_at), image mm, of the view ``name`` (:data:`VIEWS`).

        ``Top``: from superior (+z), framed on the anatomy. ``Lateral``: from the side of the
        image x axis on which the drill starts (the approach side), framed. ``Along the
        drill``: :data:`DRILL_VIEW_MM` behind the burr along the drill's shaft, looking at the
        burr (``snap``: the latest snapshot; without a valid pose, the start view).
        """
        if name == "Top":
            return camera_pose(self.center_mm, self.extent_mm, (0.0, -0.05, 1.0))
        if name == "Lateral":
            start = self.console.tip_image()
            side = 1.0 if not np.isfinite(start[0]) or start[0] >= self.center_mm[0] else -1.0
            return camera_pose(self.center_mm, self.extent_mm, (side, 0.0, 0.15))
        if name == "Along the drill":
            axis = self._shaft_axis_image(snap)
            if axis is not None:
                tip = np.asarray(snap.p_image_tip, dtype=float)
                # Slightly off the axis, so the shaft does not hide the burr.
                side = np.cross(axis, [0.0, 0.0, 1.0])
                if np.linalg.norm(side) < 1e-6:
                    side = np.array([1.0, 0.0, 0.0])
                d = axis + 0.35 * side / np.linalg.norm(side)
                return tip + DRILL_VIEW_MM * d / np.linalg.norm(d), tip
        return self.camera_pose()

    def _shaft_axis_image(self, snap) -> np.ndarray | None:
        """Unit vector (image frame) from the burr up the shaft towards the flange, or None
        without a valid pose."""
        if snap is None or not (np.all(np.isfinite(snap.p_image_tip))
                                and np.all(np.isfinite(snap.T_robot_ee))):
            return None
        n = float(np.linalg.norm(self._p_ee_tip))
        if n < 1e-6:
            return None
        R = self._R_image_robot @ np.asarray(snap.T_robot_ee)[:3, :3]
        return R @ (-self._p_ee_tip / n)

    def apply_view(self, name: str, clients=None) -> None:
        """Move the camera of ``clients`` (every connected browser by default) to ``view``."""
        pos, look = self.view(name, self.console.snapshot)
        targets = self.server.get_clients().values() if clients is None else clients
        for client in targets:
            with client.atomic():
                client.camera.position = pos
                client.camera.look_at = look
                client.camera.up_direction = (0.0, 0.0, 1.0)

    def _on_connect(self, client: viser.ClientHandle) -> None:
        """Surgical-scale camera, framed on the anatomy, for every new browser tab."""
        pos, look = self.camera_pose()
        with client.atomic():
            client.camera.near = CAMERA_NEAR_MM
            client.camera.far = CAMERA_FAR_MM
            client.camera.position = pos
            client.camera.look_at = look

    # ------------------------------------------------------------------ hand
    def _on_hand(self, event) -> None:
        """Gizmo moved by the operator: the hand target follows it (image mm)."""
        phase = getattr(event, "phase", "update")
        if phase == "start":
            self.dragging = True
        elif phase == "end":
            self.dragging = False
        p = np.asarray(event.target.position, dtype=np.float64)
        if phase != "start" and np.all(np.isfinite(p)):
            # Only the holder's page pulls the hand, checked when the drag is applied (not
            # recorded per update: a drag sends tens a second).
            source = self.source_of(event)
            if isinstance(source, Client) and not self.console.operator.holds(source):
                return
            self.console.set_hand_image(p)

    def reset_hand(self) -> None:
        """Let go of the burr (no pull) and put the gizmo back on it."""
        self.console.reset_hand()
        self.dragging = False
        self.hand.position = self.console.tip_image()

    # ------------------------------------------------------------------ 30 Hz
    def update(self, snap) -> bool:
        """Push one snapshot: ee pose, burr radius, arrows, proximity lines and label, hand.

        Returns False (nothing sent) when ``snap`` is None or the same tick as last time.
        """
        if snap is None or snap.tick == self._last_tick:
            return False
        self._last_tick = snap.tick
        self._sync_params()
        with self.server.atomic():
            self._sync_robot_frame()
            self._update_ee(snap)
            self._update_forces(snap)
            self._update_proximity(snap)
            self._update_hand(snap)
        self.updates_sent += 1
        return True

    def _sync_robot_frame(self) -> None:
        """``/robot`` follows the ``T_image_robot`` the loop uses (a calibration applied
        while running re-places the robot in the image frame; a followed reference marker
        moves it every tick; the force arrows rotate with it)."""
        T = self._loop_T_image_robot()
        if T is self._T_image_robot_shown:
            return
        self._T_image_robot_shown = T
        self._R_image_robot = np.array(T[:3, :3], dtype=np.float64)
        q, t = _pose(T)
        self.robot.wxyz, self.robot.position = q, t

    def _sync_params(self) -> None:
        """τ0/τf arrays and burr radius when the live parameters changed (rare)."""
        p = self.console.params.current
        if p is self._params:
            return
        self._params = p
        self._tau0 = np.array([f.tau0_mm for f in p.fixture])
        self._tauf = np.array([f.tauf_mm for f in p.fixture])
        if p.burr_radius_mm != self._burr_r:
            self._burr_r = float(p.burr_radius_mm)
            self.burr.radius = self._burr_r
            self.burr_halo.radius = self._burr_r + BURR_HALO_MM

    def _loop_T_image_robot(self) -> np.ndarray:
        loop = getattr(self.console, "loop", None)
        cfg = getattr(loop, "config", None)
        return cfg.T_image_robot if cfg is not None else self.console.T_image_robot

    def _update_ee(self, snap) -> None:
        # Where the loop could not place the burr in the image (no calibration yet, the
        # reference marker lost) the drill is not drawn: a drill at the last place would lie.
        self.ee.visible = bool(np.all(np.isfinite(snap.p_image_tip)))
        T = snap.T_robot_ee
        if not np.all(np.isfinite(T)):
            return  # an invalid pose: leave the drill where it was last seen
        try:
            q, t = _pose(T)
        except ValueError:
            return
        self.ee.wxyz = q
        self.ee.position = t

    def _update_forces(self, snap) -> None:
        tip = snap.p_image_tip
        tip_ok = bool(np.all(np.isfinite(tip)))
        for key, _, attr, _ in FORCES:
            handle = self.arrows[key]
            f = getattr(snap, attr)
            if not tip_ok or not np.all(np.isfinite(f)):
                handle.visible = False  # invalid tick: show nothing, never a zero arrow
                continue
            v = self._R_image_robot @ f
            v *= FORCE_SCALE_MM_PER_N
            length = math.sqrt(float(v @ v))
            if length < MIN_ARROW_MM:
                handle.visible = False
                continue
            # From the burr's surface, not its centre: a push of a few tenths of a newton
            # (a millimetre of arrow) would otherwise end inside the burr, unseen.
            pts = self._arrow_pts[key]
            pts[0, 0] = tip + (self._burr_r / length) * v
            side = ARROW_SIDE_MM.get(key, 0.0)
            if side:
                pts[0, 0] += side * perpendiculars(v)[0]
            pts[0, 1] = pts[0, 0] + v
            handle.points = pts
            handle.visible = True

    def _update_proximity(self, snap) -> None:
        tip, d, n = snap.p_image_tip, snap.distances_mm, snap.directions_image
        ok = np.all(np.isfinite(tip))
        near = ok & np.isfinite(d) & ~snap.far & (d < self._tauf)
        near_names = frozenset(self.console.fields.names[i] for i in np.flatnonzero(near))
        if near_names != self._names_near:
            self._sync_name_labels(near_names)
        if not ok or not near.any():
            self.lines.visible = False
        else:
            k = np.flatnonzero(near)
            pts = np.empty((k.size, 2, 3), np.float32)
            pts[:, 0] = tip
            pts[:, 1] = tip - (d[k] + self._burr_r)[:, None] * n[k]
            cols = np.empty((k.size, 2, 3), np.uint8)
            cols[:] = np.where((d[k] < self._tau0[k])[:, None], ZONE_RED, ZONE_AMBER)[:, None]
            self.lines.points = pts
            self.lines.colors = cols
            self.lines.visible = True
        text = self._label(snap) if ok else ""
        if text:
            self.label.position = tip
            if text != self._label_text:
                self.label.text = text
                self._label_text = text
        self.label.visible = bool(text)

    def _label(self, snap) -> str:
        """``"<nearest>: d mm"`` (``"> d mm"`` where beyond the fields), or "" if none."""
        if snap.nearest is None:
            return ""
        k = self.console.fields.names.index(snap.nearest)
        d = float(snap.distances_mm[k])
        if not math.isfinite(d):
            return ""
        return f"{snap.nearest}: {'> ' if snap.far[k] else ''}{d:.1f} mm"

    def _update_hand(self, snap) -> None:
        """With no hand target (released or reset), the gizmo rides on the burr."""
        if self.dragging or self.console.hand_target_image() is not None:
            return
        tip = snap.p_image_tip
        if np.all(np.isfinite(tip)) and np.max(np.abs(self.hand.position - tip)) > 0.01:
            self.hand.position = tip

    # ------------------------------------------------------------------ meshes (≈2 Hz)
    def update_meshes(self) -> int:
        """Re-mesh the bone chunks the drill changed, add or replace damage chunks.

        Returns the number of chunk nodes added, replaced or removed. The chunks taken last
        time are re-meshed once more: ``DrillVolume.take_dirty_chunks`` (read, then clear)
        runs on this thread while the loop thread drills, so a mark set between its two
        steps would be lost; the burr is then in one of the chunks just taken, and meshing
        them again a moment later shows that change.
        """
        if self._mesher is None:
            return 0
        t0 = time.perf_counter()
        dirty = self.console.rig.drill.take_dirty_chunks()
        again = self._retake
        self._retake = dirty
        if len(again):
            dirty = np.concatenate([dirty, again]) if len(dirty) else again
        if not len(dirty):
            return 0
        n = self._apply_chunks(self._mesher.update(dirty))
        self.mesh_updates += 1
        self.last_mesh_s = time.perf_counter() - t0
        return n

    def _apply_chunks(self, changes) -> int:
        """Add, replace or remove bone/damage chunk nodes; the number of nodes touched.

        ``changes``: ``meshes.MeshChanges`` (chunk key → Mesh; empty Mesh: remove). A chunk
        whose mesh is identical to the one shown is left alone.
        """
        touched = 0
        for group, nodes, opacity in (("bone", self.bone, BONE_OPACITY),
                                      ("damage", self.damage, None)):
            for key, mesh in getattr(changes, group).items():
                old = nodes.get(key)
                if mesh.is_empty:
                    if old is not None:
                        old.remove()
                        del nodes[key]
                        touched += 1
                    continue
                if old is not None and _same_mesh(old, mesh):
                    continue
                color = self._bone_rgb if group == "bone" else DAMAGE_COLOR
                # Same name: viser replaces the node in place (no flicker, no remove).
                nodes[key] = self.server.scene.add_mesh_simple(
                    f"/anatomy/{group}/{key[0]}_{key[1]}_{key[2]}", vertices=mesh.vertices,
                    faces=mesh.faces, color=color, opacity=opacity,
                    cast_shadow=False, receive_shadow=False)
                touched += 1
        return touched

    def close(self) -> None:
        """Remove this scene's nodes (the server itself is the caller's to stop)."""
        self.hand.remove_update_callback()
