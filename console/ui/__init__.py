"""The browser console: viser 3D scene and panels over a :class:`~console.surface.Console`.

The only package that imports viser (docs/architecture.md). No threads here: the app's UI
thread calls

- :meth:`ConsoleUI.update` at ≈30 Hz (reads ``console.snapshot``: poses, force arrows,
  proximity lines and label, the hand gizmo; fills the plots' ring buffer),
- :meth:`ConsoleUI.refresh_banner` at the same rate (the state banner, only when the state
  changed),
- :meth:`ConsoleUI.refresh_panels` at a few Hz (status, faults, loop timing, metrics,
  plots, and the inputs following parameter changes made through the API),
- :meth:`ConsoleUI.update_meshes` at ≈2 Hz (re-meshes the drilled bone chunks),

and viser's own threads run the callbacks of the inputs, buttons and the hand gizmo, which
call the console's thread-safe command surface.

Usage::

    server = open_server("127.0.0.1", 8080)     # PortInUseError if 8080 is taken
    ui = ConsoleUI(server, console)
    ...  # loop: ui.update(); every few: ui.refresh_panels(); ui.update_meshes()
    ui.close(); server.stop()
"""

from __future__ import annotations

import viser

from .panels import LABELS, TAB_NAMES, Panels
from .scene import (
    FORCE_SCALE_MM_PER_N,
    FULL_DETAIL,
    LIGHT_DETAIL,
    SCENE_DETAILS,
    Scene,
    SceneDetail,
)
from .server import PortInUseError, open_server


class ConsoleUI:
    """Scene + panels of one console on one viser server.

    Args:
        server: from :func:`open_server` (the caller stops it, after :meth:`close`).
        console: the :class:`~console.surface.Console`.
        meshes: send the anatomy and bone meshes (False: a scene without them, for tests
            of the rest).
        detail: the scene's :class:`~console.ui.scene.SceneDetail` (``FULL_DETAIL``, or
            ``LIGHT_DETAIL`` for pages drawn without a GPU); its pixel ratio is forced on
            every page through the server's gate.
    """

    def __init__(self, server: viser.ViserServer, console, *, meshes: bool = True,
                 detail: SceneDetail = FULL_DETAIL) -> None:
        self.server = server
        self.console = console
        gate = getattr(server, "vf_gate", None)
        if gate is not None:
            gate.page_pixel_ratio = detail.page_pixel_ratio
        self.scene = Scene(server, console, meshes=meshes, detail=detail)
        self.panels = Panels(server, console, self.scene)
        self._closed = False

    @property
    def tabs(self) -> dict:
        """Tab name → viser tab handle (``with ui.tabs["Calibration"]: gui.add_...``)."""
        return self.panels.tabs

    @property
    def updates_sent(self) -> int:
        """Scene updates pushed (one per new snapshot seen by :meth:`update`)."""
        return self.scene.updates_sent

    def update(self) -> bool:
        """Push the latest snapshot to the scene (≈30 Hz); False when there was no new one."""
        if self._closed:
            return False
        snap = self.console.snapshot
        if not self.scene.update(snap):
            return False
        self.panels.record(snap)
        return True

    def refresh_panels(self) -> None:
        """Status, faults, timing, metrics, plots; inputs follow the console (a few Hz)."""
        if not self._closed:
            self.panels.refresh()

    def refresh_banner(self) -> bool:
        """The banner at once where the console's state changed (scene rate); True if sent."""
        return False if self._closed else self.panels.refresh_banner()

    def update_meshes(self) -> int:
        """Re-mesh drilled bone chunks (≈2 Hz); the number of chunk nodes changed."""
        return 0 if self._closed else self.scene.update_meshes()

    def close(self) -> None:
        """Detach callbacks; later calls do nothing. Does not stop the server (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self.panels.close()
        self.scene.close()


__all__ = ["ConsoleUI", "FORCE_SCALE_MM_PER_N", "FULL_DETAIL", "LABELS", "LIGHT_DETAIL",
           "Panels", "PortInUseError", "SCENE_DETAILS", "Scene", "SceneDetail", "TAB_NAMES",
           "open_server"]
