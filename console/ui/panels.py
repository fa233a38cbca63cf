"""The console's GUI panels: E-STOP, then tabs Live, Virtual fixture, Plots, Calibration, Session.

Every parameter input goes through ``Console.update_params(doc, source=<the page>)``, the
path the REST API uses (``source=<the API client>``), so both are validated, queued, applied
between ticks and recorded alike, with the client that asked. Under the E-STOP: who holds
control, this page's name, and *Take control* (``console/ui/control.py``): only the page in
control can command; the others are observers (inputs disabled, E-STOP works).

Two-way sync: :meth:`Panels.refresh` (a few Hz) reads the live parameters and moves the
inputs whose value changed in the console since the last refresh (a change through the API
shows up in the sliders).

Server-side assignments (``handle.value = x``) run viser's ``on_update`` callbacks at once,
with ``event.client`` None (``_gui_handles._GuiInputHandle.value``); a browser's change
arrives with its client. The callbacks here act only on a client's change, so syncing a
slider from the console never re-submits it as a new "ui" request.

Labels (unique where a browser test looks them up; the per-anatomy ones inside a folder
named by the anatomy) are listed in :data:`LABELS`.
"""

from __future__ import annotations

import math
import time

import numpy as np
import viser

from ..control.virtual_fixture import MODES, preset_names
from ..surface.parameters import GAIN_NAMES
from ..surface.values import PARAM_BOUNDS, CommandError, fault_text
from . import banner as banner_mod
from . import scene as scene_mod
from .calibration_tab import CalibrationTab
from .notify import notify_refusal
from .session_tab import SessionTab

#: The tabs, in order; :attr:`Panels.tabs` maps each to its handle.
TAB_NAMES = ("Live", "Virtual fixture", "Plots", "Calibration", "Session")

#: Labels of the inputs (for browser tests): top level, then per tab.
LABELS = {
    "enable": "Enable",
    "disable": "Disable",
    "release_estop": "Release emergency stop",
    "acknowledge": "Acknowledge",
    "drill_on": "Drill on",
    "reset_hand": "Reset hand",
    "vf_on": "Fixture on",
    "mode": "Mode",
    "preset": "Preset",
    "apply_preset": "Apply preset",
    "burr_radius_mm": "Burr radius (mm)",
    "gains_folder": "Admittance gains",
    "translation_gain": "Translation gain (mm/s per N)",
    "rotation_gain": "Rotation gain (rad/s per N·mm)",
    "max_linear_speed": "Max linear speed (mm/s)",
    "enabled": "Enabled",
    "tau0_mm": "τ0 (mm)",
    "tauf_mm": "τf (mm)",
    "lam": "λ (1/mm)",
}

#: Slider steps.
STEPS = {"tau0_mm": 0.05, "tauf_mm": 0.05, "lam": 0.05, "burr_radius_mm": 0.05,
         "translation_gain": 0.05, "rotation_gain": 1e-5, "max_linear_speed": 0.5}
#: Seconds shown in the plots, and the ring buffer's size (samples at ≈30 Hz).
PLOT_WINDOW_S = 10.0
PLOT_BUFFER = 1024
#: Distances above this are plotted at it (the fixture acts well within it).
PLOT_DISTANCE_CAP_MM = 10.0
#: The force plot's y axis spans at least 0..this (N), so sensor noise is not magnified.
FORCE_PLOT_MIN_N = 2.0
#: Missed ticks as a share of all ticks: normal up to the first value (these VMs' own floor
#: is 0.1–0.4 %), amber up to the second, red above (``docs/architecture.md``).
MISSED_NORMAL = 0.005
MISSED_ALARM = 0.02
#: A browser's edit the console has not taken up within this time is shown as the console's.
STALE_EDIT_S = 2.0

Key = tuple  # path into the parameter document, e.g. ("anatomies", name, "tau0_mm")


def _lookup(doc: dict, key: Key):
    for k in key:
        doc = doc[k]
    return doc


def _nest(key: Key, value) -> dict:
    out = value
    for k in reversed(key):
        out = {k: out}
    return out


def _fmt(v, fmt: str = "{:.2f}", none: str = "—") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return none
    return fmt.format(v)


class Panels:
    """The GUI of one console on a viser server (see the module docstring).

    Attributes:
        tabs: tab name → ``GuiTabHandle`` (later issues add to Calibration and Session).
        inputs: parameter key → input handle (``("vf_on",)``, ``("gains", name)``,
            ``("anatomies", name, field)``…).
        buttons: name (``LABELS`` key) → button handle.
    """

    def __init__(self, server: viser.ViserServer, console, scene=None, control=None) -> None:
        from .control import PageControl

        self.server = server
        self.console = console
        self.scene = scene
        #: Who holds control on this server, and the pages' identities.
        self.control = control if control is not None else PageControl(server, console)
        self.inputs: dict[Key, object] = {}
        self.buttons: dict[str, viser.GuiButtonHandle] = {}
        self._seen: dict[Key, object] = {}  # console value at the last refresh
        self._accepted: dict[Key, object] = {}  # last value the console accepted or showed
        self.refused: list[str] = []  # messages of refused changes (newest last)
        self.refreshes = 0
        names = list(console.fields.names)
        self._names = names
        A = len(names)
        self._t = np.zeros(PLOT_BUFFER)
        self._d = np.zeros((A, PLOT_BUFFER))
        self._fh = np.zeros(PLOT_BUFFER)
        self._fc = np.zeros(PLOT_BUFFER)
        # τ0 and τf of the nearest anatomy at each sample (NaN: none near).
        self._tau = np.full((2, PLOT_BUFFER), np.nan)
        self._n = 0  # samples written
        self._plotted_n = -1
        self._force_top = FORCE_PLOT_MIN_N

        gui = server.gui
        doc = console.params_doc()
        # E-STOP: an HTML form to the REST API, fixed in the window's corner, independent of
        # this websocket and of who holds control (ui/banner.py); its address is known once
        # the API serves.
        self.estop = gui.add_html("")
        self._seq = 0
        self.control.build(gui)
        self._banner_state: tuple[str, str] | None = None
        self.banner = gui.add_html("")
        self._send_banner(console.status())
        self.tab_group = gui.add_tab_group()
        self.tabs = {name: self.tab_group.add_tab(name) for name in TAB_NAMES}
        with self.tabs["Live"]:
            self._build_live(doc)
        with self.tabs["Virtual fixture"]:
            self._build_fixture(doc)
        with self.tabs["Plots"]:
            self._build_plots()
        with self.tabs["Calibration"]:
            self.calibration_tab = CalibrationTab(server, console,
                                                  source_of=self.control.source_of)
        with self.tabs["Session"]:
            self.session_tab = SessionTab(server, console, source_of=self.control.source_of)
        if scene is not None:  # the hand gizmo's drags are commands of the page that drags
            scene.source_of = self.control.source_of
        for key in self.inputs:
            v = _lookup(doc, key)
            self._seen[key] = self._accepted[key] = v
        self._seen["preset"] = console.preset_name
        self.control.refresh()  # every input follows control from the start

    # ------------------------------------------------------------------ building
    def _button(self, name: str, action, **kw) -> viser.GuiButtonHandle:
        b = self.server.gui.add_button(LABELS[name], **kw)
        b.on_click(lambda event: self._run(action, event))
        self.buttons[name] = b
        return b

    def _run(self, action, event) -> None:
        """A button's command, as the page that clicked it; a refusal (e.g. Enable in a
        replay, or from an observer) is shown, never raised."""
        try:
            action(self.control.client_of(event))
        except CommandError as exc:
            self.refused.append(str(exc))
            notify_refusal(event, "Refused", str(exc))

    def _build_live(self, doc: dict) -> None:
        gui, c = self.server.gui, self.console
        if self.scene is not None:
            self.views = gui.add_button_group("View", scene_mod.VIEWS)
            self.views.on_click(lambda event: self.scene.apply_view(
                event.target.value, [event.client] if event.client is not None else None))
            self.control.allow(self.views)  # moves only that page's own camera
            self.names_on = gui.add_checkbox("Anatomy names", True)
            self.names_on.on_update(lambda _: self.scene.show_name_labels(self.names_on.value))
        self.status_md = gui.add_markdown("")
        self._button("enable", c.enable, color="green", icon="player-play")
        self._button("disable", c.disable, icon="player-pause")
        self._button("release_estop", c.release_estop)
        self.faults_md = gui.add_markdown("")
        self._button("acknowledge", c.acknowledge, icon="check")
        self._bind(("drill_on",), gui.add_checkbox(LABELS["drill_on"], doc["drill_on"]))
        self._button("reset_hand", self._reset_hand, icon="hand-stop",
                     hint="Let go of the burr and put the hand back on it")
        self.loop_md = gui.add_html("")
        #: The robot backend's topics (``status["backend_topics"]``: the REMS over ROS):
        #: per topic age, rate, stale; connected; the backend's notice. Empty for the sim.
        self.backend_md = gui.add_markdown("")
        self.trial_md = gui.add_markdown("")
        if not getattr(c, "has_virtual_hand", True):
            # A real robot: the surgeon's hand moves the drill; no gizmo, no reset.
            self.buttons["reset_hand"].disabled = True
            self.buttons["reset_hand"].visible = False
            if self.scene is not None:
                self.scene.hand.visible = False
        self.legend = gui.add_html(scene_mod.force_legend_html())

    def _reset_hand(self, source=None) -> None:
        if source is not None:
            self.console.operator.authorize(source, "hand_reset")
        if self.scene is not None:
            self.scene.reset_hand()
        else:
            self.console.reset_hand()

    def _slider(self, key: Key, field: str, label: str, value: float):
        lo, hi = PARAM_BOUNDS[field]
        h = self.server.gui.add_slider(label, min=float(lo), max=float(hi),
                                       step=STEPS[field], initial_value=float(value))
        return self._bind(key, h)

    def _build_fixture(self, doc: dict) -> None:
        gui = self.server.gui
        self._bind(("vf_on",), gui.add_checkbox(LABELS["vf_on"], doc["vf_on"]))
        self._bind(("mode",), gui.add_dropdown(LABELS["mode"], tuple(MODES),
                                               initial_value=doc["mode"]))
        presets = preset_names()  # built-in, then any loaded from a file (--preset FILE)
        self.preset = gui.add_dropdown(
            LABELS["preset"], presets,
            initial_value=self.console.preset_name if self.console.preset_name in presets
            else presets[0])
        self._button("apply_preset", self._apply_preset)
        self._slider(("burr_radius_mm",), "burr_radius_mm", LABELS["burr_radius_mm"],
                     doc["burr_radius_mm"])
        self.fixture_error = gui.add_markdown("")
        with gui.add_folder(LABELS["gains_folder"], expand_by_default=False):
            for g in ("translation_gain", "rotation_gain", "max_linear_speed"):
                name = GAIN_NAMES[g]
                self._slider(("gains", name), g, LABELS[g], doc["gains"][name])
        self.anatomy_folders = {}
        for name in self._names:
            a = doc["anatomies"][name]
            with gui.add_folder(name, expand_by_default=True) as folder:
                self.anatomy_folders[name] = folder
                self._bind(("anatomies", name, "enabled"),
                           gui.add_checkbox(LABELS["enabled"], a["enabled"]))
                for f in ("tau0_mm", "tauf_mm", "lam"):
                    self._slider(("anatomies", name, f), f, LABELS[f], a[f])

    def _build_plots(self) -> None:
        gui = self.server.gui
        colors = {s.name: scene_mod._css(scene_mod._rgb255(s.color))
                  for s in self.console.seg.segments}
        empty = np.zeros(0)
        x_series = {"label": "t (s)"}
        tau_series = ({"label": "τ0 (nearest)", "stroke": scene_mod._css(scene_mod.ZONE_RED),
                       "width": 1.5, "dash": [6, 4]},
                      {"label": "τf (nearest)", "stroke": scene_mod._css(scene_mod.ZONE_AMBER),
                       "width": 1.5, "dash": [6, 4]})
        self.distance_plot = gui.add_uplot(
            data=(empty,) + tuple(empty for _ in self._names) + (empty, empty),
            series=(x_series,) + tuple({"label": n, "stroke": colors.get(n, "#333"),
                                        "width": 2} for n in self._names) + tau_series,
            title=f"Distance to anatomy (mm, shown ≤ {PLOT_DISTANCE_CAP_MM:g})",
            scales=self._plot_scales(), aspect=1.6)
        self.force_plot = gui.add_uplot(
            data=(empty, empty, empty),
            series=(x_series,
                    {"label": "|F_H| (N)", "stroke": scene_mod._css(scene_mod.FORCES[0][3]),
                     "width": 2},
                    {"label": "|F_C| (N)", "stroke": scene_mod._css(scene_mod.FORCES[2][3]),
                     "width": 2}),
            title="Force (N)", scales=self._plot_scales(FORCE_PLOT_MIN_N),
            aspect=1.6)

    @staticmethod
    def _plot_scales(y_max: float | None = None) -> dict:
        """x: seconds before the newest sample, fixed window (uPlot keeps an auto x range
        from the first data it saw); y: auto, or ``0..y_max`` when given."""
        y = {"auto": True} if y_max is None else {"auto": False, "range": (0.0, float(y_max))}
        return {"x": {"time": False, "auto": False, "range": (-PLOT_WINDOW_S, 0.0)}, "y": y}

    # ------------------------------------------------------------------ inputs
    def _bind(self, key: Key, handle):
        """Send ``handle``'s browser changes to the console as ``key``."""
        self.inputs[key] = handle
        handle.on_update(lambda event: self._on_input(key, event))
        return handle

    def _on_input(self, key: Key, event) -> None:
        """A browser changed an input: one "ui" parameter request, or refused and snapped back."""
        if event.client is None:
            return  # our own assignment (sync from the console): not a request
        handle = self.inputs[key]
        value = handle.value
        try:
            self.console.update_params(_nest(key, value),
                                       source=self.control.client_of(event))
        except CommandError as exc:
            self._refuse(key, str(exc), event.client)
            return
        self._accepted[key] = value
        self.fixture_error.content = ""

    def _refuse(self, key: Key, message: str, client=None) -> None:
        """Show why a change was refused and put the input back to the accepted value."""
        self.refused.append(message)
        self.inputs[key].value = self._accepted[key]  # client None: not re-submitted
        self.fixture_error.content = f"**Refused:** {message}"
        notify_refusal(client, "Change refused", message)  # the markdown line remains

    def _apply_preset(self, source="ui") -> None:
        try:
            self.console.apply_preset(self.preset.value, source)
        except CommandError as exc:
            self.refused.append(str(exc))
            self.fixture_error.content = f"**Refused:** {exc}"
            return
        self.fixture_error.content = ""

    # ------------------------------------------------------------------ 30 Hz
    def record(self, snap) -> None:
        """Add one snapshot to the plots' ring buffer (invalid ticks are skipped); step the
        calibration wizard (≈30 Hz)."""
        self.calibration_tab.tick()
        fh, fc, d = snap.f_hand, snap.f_c, snap.distances_mm
        if not (np.all(np.isfinite(fh)) and np.all(np.isfinite(d))):
            return
        i = self._n % PLOT_BUFFER
        self._t[i] = snap.t_s
        np.minimum(d, PLOT_DISTANCE_CAP_MM, out=self._d[:, i])
        self._fh[i] = math.sqrt(float(fh @ fh))
        self._fc[i] = math.sqrt(float(fc @ fc)) if np.all(np.isfinite(fc)) else 0.0
        k = self._names.index(snap.nearest) if snap.nearest in self._names else -1
        params = snap.params if snap.params is not None else self.console.params.current
        if k >= 0 and d[k] < PLOT_DISTANCE_CAP_MM:
            f = params.fixture[k]
            self._tau[0, i], self._tau[1, i] = f.tau0_mm, f.tauf_mm
        else:
            self._tau[:, i] = np.nan
        self._n += 1

    # ------------------------------------------------------------------ a few Hz
    def refresh_banner(self) -> bool:
        """Re-send the banner at once when the state it shows changed since its last copy
        (called at the scene's rate, so a change is not held until the next :meth:`refresh`);
        True when it was sent."""
        status = self.console.status()
        line = self.state_line(status)
        if line == self._banner_state:
            return False
        self._send_banner(status, line)
        return True

    def _send_banner(self, status: dict, line: tuple[str, str] | None = None) -> None:
        self._banner_state = line = line or self.state_line(status)
        self.banner.content = self._banner_html(status, line)

    def refresh(self) -> None:
        """Status, faults, loop timing, metrics, plots; inputs changed in the console."""
        status = self.console.status()
        self._send_banner(status)  # every refresh: the copy that keeps the page live
        self.status_md.content = self._status_md(status)
        self.faults_md.content = self._faults_md(status)
        self.loop_md.content = self._loop_md(status)
        self.backend_md.content = self._backend_md(status)
        self.trial_md.content = self._trial_md(self.console.trial())
        self.sync_inputs()
        self.session_tab.refresh()
        self.calibration_tab.tick()
        self.calibration_tab.refresh()
        self._update_plots()
        self.control.refresh()
        self.refreshes += 1

    def sync_inputs(self) -> None:
        """Inputs follow the console's parameters where those changed (e.g. through the API)."""
        doc = self.console.params_doc()
        now = time.time()
        running = self.console.running
        for key, handle in self.inputs.items():
            cur = _lookup(doc, key)
            changed = cur != self._seen.get(key)
            # A browser edit the running loop never took up (refused on apply): show truth.
            stale = (running and handle.value != cur
                     and now - handle.update_timestamp > STALE_EDIT_S)
            if changed or stale:
                self._seen[key] = cur
                self._accepted[key] = cur
                if handle.value != cur:
                    handle.value = cur  # server-side: our callback ignores it
        name = self.console.preset_name
        if name != self._seen.get("preset"):
            self._seen["preset"] = name
            if name in preset_names():
                self.preset.value = name

    def _update_plots(self) -> None:
        if self._n == self._plotted_n:
            return
        self._plotted_n = n = self._n
        m = min(n, PLOT_BUFFER)
        idx = (np.arange(n - m, n) % PLOT_BUFFER) if m else np.zeros(0, int)
        t = self._t[idx]
        if m:
            keep = t >= t[-1] - PLOT_WINDOW_S
            idx, t = idx[keep], t[keep] - t[-1]
        self.distance_plot.data = ((t,) + tuple(self._d[a, idx] for a in range(len(self._names)))
                                   + (self._tau[0, idx], self._tau[1, idx]))
        fh, fc = self._fh[idx], self._fc[idx]
        top = max(FORCE_PLOT_MIN_N, 1.1 * float(max(fh.max(initial=0.0), fc.max(initial=0.0))))
        top = FORCE_PLOT_MIN_N * 2 ** math.ceil(math.log2(top / FORCE_PLOT_MIN_N))  # stable
        if top != self._force_top:
            self._force_top = top
            self.force_plot.scales = self._plot_scales(top)
        self.force_plot.data = (t, fh, fc)

    # ------------------------------------------------------------------ text
    def set_api_url(self, api_url: str) -> None:
        """Where the REST API serves: the E-STOP posts there, reports open from there."""
        self.session_tab.api_url = api_url
        self.estop.content = banner_mod.estop_html(api_url)

    def _banner_html(self, status: dict, line: tuple[str, str] | None = None) -> str:
        """The state banner (replay / loop stopped / e-stop / fault / hold / active), with the
        state's time and the page's own staleness clock (``ui/banner.py``); ``line`` is
        :meth:`state_line` of ``status`` where the caller has it already."""
        self._seq += 1
        text, color = line or self.state_line(status)
        snap_age = (status.get("streams") or {}).get("snapshot_age_ms")
        state_time = (time.time() - snap_age / 1e3) if snap_age is not None else None
        return banner_mod.banner_html(text, color, self._seq, state_time,
                                      (status.get("geometry") or {}).get("warning"))

    @staticmethod
    def state_line(status: dict) -> tuple[str, str]:
        """(text, background colour) of the banner for ``status``."""
        replay = status.get("replay")
        if replay:
            return (f"REPLAY — {replay['session']} — no robot "
                    f"({replay['t_s']:.1f} / {replay['duration_s']:.1f} s)"), "#5b2a86"
        if status.get("loop_error"):
            return f"{status['loop_error']} — robot paused; restart the console", "#c00000"
        if status.get("estop"):
            return "E-STOP ENGAGED — robot held", "#c00000"
        if status.get("fault"):
            return f"FAULT — {fault_text(status['fault']['message'])}", "#c00000"
        if status.get("hold", True):
            return f"HOLD — safety {status.get('safety') or '—'}", "#8a6d00"
        return f"ACTIVE — safety {status.get('safety')}", "#1e7b34"

    @staticmethod
    def _status_md(s: dict) -> str:
        nearest = s.get("nearest")
        near = "—"
        if nearest:
            d = nearest["distance_mm"]
            near = (f"{nearest['name']} {'> ' if nearest['beyond_field'] else ''}"
                    f"{_fmt(d)} mm")
        return ("| | |\n|---|---|\n"
                f"| Backend | {s.get('backend')} |\n"
                f"| Robot | {s.get('robot_state') or '—'} |\n"
                f"| Safety | {s.get('safety') or '—'}{' (hold)' if s.get('hold') else ''} |\n"
                f"| Enable pressed | {'yes' if s.get('operator_enable') else 'no'} |\n"
                f"| E-stop | {'ENGAGED' if s.get('estop') else 'released'} |\n"
                f"| Nearest | {near} |")

    @staticmethod
    def _faults_md(s: dict) -> str:
        fault = s.get("fault")
        lines = [f"**Fault:** {fault_text(fault['message'])}" if fault
                 else "**Fault:** none"]
        hist = s.get("fault_history") or []
        if hist:
            lines.append("**History:**\n\n" + "\n".join(f"- {fault_text(m)}"
                                                        for m in hist[-8:]))
        cond = s.get("conditions") or []
        if cond:
            lines.append("**Conditions:** " + ", ".join(cond))
        return "\n\n".join(lines)

    @staticmethod
    def _loop_md(s: dict) -> str:
        """The loop's timing as a small table; missed ticks as a share, coloured above
        normal (:data:`MISSED_NORMAL`, :data:`MISSED_ALARM`)."""
        lp, st = s.get("loop") or {}, s.get("streams") or {}
        missed, ticks = int(lp.get("missed") or 0), int(lp.get("ticks") or 0)
        share = missed / max(ticks + missed, 1)
        color = ("#c00000" if share > MISSED_ALARM else "#b36b00" if share > MISSED_NORMAL
                 else "inherit")
        note = (" — above normal" if share > MISSED_NORMAL else "")
        rows = [
            ("Rate", f"{_fmt(lp.get('rate_hz'), '{:.0f}')} Hz"),
            ("Lateness p50 / p99", f"{_fmt(lp.get('late_p50_ms'), '{:.3f}')} / "
                                   f"{_fmt(lp.get('late_p99_ms'), '{:.3f}')} ms"),
            ("Missed ticks", f"<span style='color:{color};font-weight:600'>"
                             f"{100 * share:.2f} %{note}</span> ({missed} of {ticks + missed})"),
            ("Pose age", f"{_fmt(st.get('pose_age_ms'), '{:.1f}')} ms"),
            ("Force age", f"{_fmt(st.get('force_age_ms'), '{:.1f}')} ms"),
            ("Snapshot age", f"{_fmt(st.get('snapshot_age_ms'), '{:.1f}')} ms"),
        ]
        body = "".join(f"<tr><td>{k}</td><td>{v}</td></tr>" for k, v in rows)
        return (f"<table style='font-size:0.9em'><tr><th colspan=2 align=left>Loop</th></tr>"
                f"{body}</table>")

    @staticmethod
    def _backend_md(s: dict) -> str:
        """The backend's topics (REMS over ROS): connected, state, notice, then per topic
        age / rate / stale (arriving) or messages sent; empty when the backend has none."""
        bt = s.get("backend_topics")
        if not bt:
            return ""
        lines = [f"**Robot link** {bt.get('ns', '')} ({bt.get('units', '')}): "
                 f"{'connected' if bt.get('connected') else '**NOT CONNECTED**'}, "
                 f"state {bt.get('state') or '—'}, suppressed {bt.get('suppressed', 0)}"]
        if bt.get("enable_hint"):
            lines.append(f"**Robot:** {bt['enable_hint']}")
        if bt.get("notice"):
            lines.append(f"**Notice:** {bt['notice']}")
        rows = ["| Topic | Age (ms) | Rate (Hz) | |", "|---|---|---|---|"]
        for name, t in bt.items():
            if not isinstance(t, dict):
                continue
            if "sent" in t:
                rows.append(f"| {name} | | | sent {t['sent']} |")
            else:
                rows.append(f"| {name} | {_fmt(t.get('age_ms'), '{:.1f}')} | "
                            f"{_fmt(t.get('rate_hz'), '{:.0f}')} | "
                            f"{'**STALE**' if t.get('stale') else 'ok'} |")
        return "\n\n".join(lines) + "\n\n" + "\n".join(rows)

    @staticmethod
    def _trial_md(t: dict) -> str:
        rows = ["| Anatomy | Damage (mm³) | Min distance (mm) |", "|---|---|---|"]
        dmg, mind = t.get("damage_mm3") or {}, t.get("min_distance_mm") or {}
        for name in dmg:
            rows.append(f"| {name} | {_fmt(dmg[name], '{:.3f}')} | {_fmt(mind.get(name))} |")
        return (f"**Drilled:** {_fmt(t.get('drilled_mm3'), '{:.2f}')} mm³ in "
                f"{_fmt(t.get('duration_s'), '{:.1f}')} s\n\n" + "\n".join(rows))

    def close(self) -> None:
        """Detach the callbacks (the server is the caller's to stop)."""
        for h in self.inputs.values():
            h.remove_update_callback()
        self.control.close()
