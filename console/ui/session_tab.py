"""The Session tab: record sessions, take notes, list them and open reports; in a replay, the
player (play/pause, speed, timeline).

It calls the console's :class:`~console.surface.recording.LiveSessions` (``console.sessions``) or,
in a replay, :meth:`ReplayConsole.control` — the same objects the REST API calls.
"""

from __future__ import annotations

import html

import viser

from ..surface.values import CommandError
from .banner import same_host_js
from .notify import notify_refusal

SPEEDS = ("0.25", "0.5", "1", "2", "4", "8", "16")


class SessionTab:
    """Build the tab's inputs inside the current GUI container (the Session tab).

    ``api_url``: where the REST API is served (reports open from it); set by the server.
    """

    def __init__(self, server: viser.ViserServer, console, api_url: str = "",
                 source_of=None) -> None:
        self.server = server
        self.console = console
        #: event → who sent it (the page's Client: the command surface checks it is the
        #: holder when the action runs; default "ui", an in-process caller).
        self.source_of = source_of or (lambda event: "ui")
        self.api_url = api_url
        self.messages: list[str] = []
        gui = server.gui
        self.replay = hasattr(console, "control")
        if self.replay:
            self._build_player(gui)
        else:
            self._build_recording(gui)

    # ------------------------------------------------------------------ live console
    def _build_recording(self, gui) -> None:
        self.name = gui.add_text("Session name", initial_value="session")
        self.subject = gui.add_text("Subject (default: the name)", initial_value="")
        self.notes = gui.add_text("Notes at start", initial_value="")
        self.start_button = gui.add_button("Start recording", color="red", icon="player-record")
        self.start_button.on_click(lambda e: self._guard(e, lambda: self._start(
            self.source_of(e))))
        self.stop_button = gui.add_button("Stop recording", icon="player-stop")
        self.stop_button.on_click(lambda e: self._guard(e, lambda: self._stop(
            self.source_of(e))))
        self.state_md = gui.add_markdown("")
        self.note = gui.add_text("Note", initial_value="")
        self.note_button = gui.add_button("Add note", icon="note")
        self.note_button.on_click(lambda e: self._guard(e, lambda: self._add_note(
            self.source_of(e))))
        self.report_ids = gui.add_text("Report sessions (ids; empty: the last)",
                                       initial_value="")
        self.report_button = gui.add_button("Make report", icon="report")
        self.report_button.on_click(lambda e: self._guard(e, lambda: self._report(
            self.source_of(e))))
        self.report_md = gui.add_html("")
        self.list_md = gui.add_markdown("")

    def _start(self, source="ui") -> None:
        folder = self.console.sessions.start(self.name.value, self.notes.value, source,
                                             subject=self.subject.value)
        self.messages.append(f"recording {folder.name}")

    def _stop(self, source="ui") -> None:
        self.console.sessions.stop(source)
        self.messages.append("recording stopped")

    def _add_note(self, source="ui") -> None:
        self.console.sessions.note(self.note.value, source)
        self.note.value = ""

    def _report(self, source="ui") -> None:
        live = self.console.sessions
        ids = [i.strip() for i in self.report_ids.value.replace(",", " ").split() if i.strip()]
        if not ids:
            last = live.last_folder or (live.list(1)[0]["id"] if live.list(1) else None)
            if last is None:
                raise ValueError("no sessions recorded yet")
            ids = [getattr(last, "name", last)]
        path = live.report(ids, source)
        name = html.escape(path.name, quote=True)
        if not self.api_url:
            self.report_md.content = f"<b>Report:</b> {html.escape(str(path))}"
            return
        # Opened on the API under the page's own host name (banner.same_host_js).
        js = html.escape(f"this.href={same_host_js(self.api_url, '/reports/' + path.name)}",
                         quote=True)
        self.report_md.content = (
            f"<b>Report:</b> <a href='{html.escape(self.api_url, quote=True)}/reports/{name}' "
            f"target=_blank rel=noopener onclick=\"{js}\">{name}</a>")

    # ------------------------------------------------------------------ replay
    def _build_player(self, gui) -> None:
        st = self.console.replay_status()
        self.player_md = gui.add_markdown("")
        self.play_button = gui.add_button("Play", color="green", icon="player-play")
        self.play_button.on_click(lambda e: self._guard(e, lambda: self.console.control(
            {"playing": True})))
        self.pause_button = gui.add_button("Pause", icon="player-pause")
        self.pause_button.on_click(lambda e: self._guard(e, lambda: self.console.control(
            {"playing": False})))
        self.speed = gui.add_dropdown("Speed (×)", SPEEDS, initial_value="1")
        self.speed.on_update(lambda e: e.client is not None and self._guard(
            e, lambda: self.console.control({"speed": float(self.speed.value)})))
        self.timeline = gui.add_slider("Time (s)", min=0.0,
                                       max=max(float(st["duration_s"]), 1e-3),
                                       step=0.01, initial_value=0.0)
        self.timeline.on_update(lambda e: e.client is not None and self._guard(
            e, lambda: self.console.control({"t_s": float(self.timeline.value)})))

    # ------------------------------------------------------------------ refresh
    def refresh(self) -> None:
        """A few Hz: recording state and session list, or the player's position."""
        if self.replay:
            st = self.console.replay_status()
            self.player_md.content = (
                f"**REPLAY** of `{st['session']}`: {st['t_s']:.2f} / {st['duration_s']:.2f} s, "
                f"{'playing' if st['playing'] else 'paused'} at {st['speed']:g}×"
                + ("" if st["complete"] else " — the recording was cut short (gap at the end)"))
            if abs(self.timeline.value - st["t_s"]) > 0.05:
                self.timeline.value = round(st["t_s"], 2)  # server-side: not a seek
            return
        live = self.console.sessions
        st = live.status()
        if st["recording"]:
            text = (f"**Recording** `{st['folder']}`: {st.get('samples', 0)} samples"
                    + (f", **{st['dropped']} dropped**" if st.get("dropped") else ""))
        else:
            text = "Not recording." + (f" Last: `{live.last_folder.name}`"
                                       if live.last_folder else "")
        if self.messages:
            text += f"\n\n{self.messages[-1]}"
        self.state_md.content = text
        rows = ["| Session | Complete | Samples |", "|---|---|---|"]
        for s in live.list(8):
            rows.append(f"| {s['id']} | {'yes' if s.get('complete') else 'no'} | "
                        f"{s.get('samples', '—')} |")
        self.list_md.content = "\n".join(rows)

    def _guard(self, event, action) -> None:
        """Run a button's action; a refusal is shown to the operator, never raised."""
        from ..session import SessionError

        try:
            action()
        except (CommandError, SessionError, ValueError) as exc:
            self.messages.append(f"refused: {exc}")
            notify_refusal(event, "Session", str(exc))
