"""One operator in control, on the viser page (``docs/architecture.md``, the web console).

viser shares one GUI between every tab. :class:`PageControl` makes the tab that holds
control (``console.operator``, :class:`~console.surface.access.OperatorControl`) the only one
whose inputs work:

* **The server refuses observers' commands.** Every message a page sends passes
  :meth:`PageControl.accept` before viser handles it (viser's server-level dispatch,
  replaced on this one server object): from an observer only its camera, the E-STOP and
  the Take control button get through; a slider move, a click, a drag of the hand gizmo
  is dropped before it changes any state (and the page is told why). The command surface
  checks again (``Console`` refuses a :class:`Client` that does not hold control).
* **Observers see their inputs disabled.** For every input but the always-allowed ones,
  the ``disabled`` property goes out as two messages: ``disabled: true`` to every page but
  the holder (a broadcast that viser keeps for pages that connect later), and the input's
  own ``disabled`` to the holder alone. A panel that disables a button (the wizard's)
  still does so for the holder.
* **Control is taken explicitly.** "Take control" opens a confirmation on that page only;
  confirming makes it the holder (Enable is released: the robot holds). Every page shows
  who holds control and which page it is itself.
* A holder whose page closes (or loses its websocket) gives control up; the robot holds.
"""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import viser
from viser import _messages as vmsg

from ..surface.access import Client, NotInControl

#: Labels of the control widgets (browser tests look them up).
TAKE_CONTROL = "Take control"
CONFIRM_TAKE = "Take control now"
CANCEL_TAKE = "Cancel"
#: Messages every page may send: its own camera (viser needs it), and what it replies to.
ALWAYS_ACCEPTED = (vmsg.ViewerCameraMessage, vmsg.GetRenderResponseMessage,
                   vmsg.LocalStorageGetItemResponseMessage)
#: A page is told at most this often that it is an observer (s).
NOTIFY_EVERY_S = 2.0


class PageControl:
    """Control on one viser ``server`` over ``console`` (see the module docstring)."""

    def __init__(self, server: viser.ViserServer, console) -> None:
        self.server = server
        self.console = console
        self.operator = console.operator
        self._ws = server._websock_server  # viser 1.1: the server-level message dispatch
        self.always: set[str] = set()  # uuids of inputs every page may use
        self._gated: dict[str, object] = {}  # uuid -> input handle following control
        self._lines: dict[int, object] = {}  # client id -> its "this page" markdown
        self._clients: dict[int, Client] = {}  # client id -> who (kept past its websocket)
        self.dropped = 0  # messages from observers refused
        self._notified: dict[int, float] = {}
        self._lock = threading.Lock()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="vfconsole-control")
        self.line = None
        self.take_button = None
        dispatch = self._ws._handle_incoming_message

        async def filtered(client_id, message) -> None:
            if self.accept(client_id, message):
                await dispatch(client_id, message)

        self._ws._handle_incoming_message = filtered
        server.on_client_connect(self._connected)
        server.on_client_disconnect(self._disconnected)
        self.operator.subscribe(self._holder_changed)

    # ------------------------------------------------------------------ identity
    def client_of(self, source) -> Client:
        """The :class:`Client` of a viser event, client handle or client id (its address is
        the page's websocket peer, remembered past the websocket's end)."""
        cid = int(getattr(source, "client_id", source))
        known = self._clients.get(cid)
        if known is not None:
            return known
        conn = self._ws._live_connections.get(cid)
        peer = getattr(conn, "remote_address", None) if conn is not None else None
        client = Client.page(cid, f"{peer[0]}:{peer[1]}" if peer else "?")
        if peer:
            self._clients[cid] = client
        return client

    def source_of(self, event):
        """Who sent a viser event, as the command surface takes it: the page's
        :class:`Client` (checked against the holder when the action runs, and recorded with
        it), or ``"ui"`` for an event no page sent (``client_id`` None: the server's own)."""
        cid = getattr(event, "client_id", None)
        return "ui" if cid is None else self.client_of(cid)

    def holder_page(self) -> int | None:
        """The viser client id of the page that holds control (None: an API client, nobody)."""
        h = self.operator.holder
        if h is None or h.via != "page":
            return None
        for cid, client in list(self._clients.items()):
            if client == h:
                return cid
        return None

    # ------------------------------------------------------------------ widgets
    def build(self, gui) -> None:
        """The control line and the Take control button (in the current container)."""
        self.line = gui.add_markdown(self._line_md())
        self.take_button = gui.add_button(TAKE_CONTROL, icon="hand-finger",
                                          hint="Become the operator in control (asks first)")
        self.take_button.on_click(self._take_clicked)
        self.allow(self.take_button)

    def allow(self, handle) -> None:
        """``handle`` works on every page (the E-STOP, Take control)."""
        self.always.add(handle._impl.uuid)

    def _line_md(self) -> str:
        h = self.operator.holder
        if h is None:
            return "**In control:** nobody — press *Take control* to command the robot"
        since = self.operator.doc()["since_unix_s"]
        at = time.strftime("%H:%M:%S", time.localtime(since)) if since else "?"
        return f"**In control:** {h.label} since {at}"

    def _page_md(self, cid: int) -> str:
        me = self.client_of(cid)
        if self.operator.holds(me):
            return f"This page: **{me.name}** — you are in control"
        return (f"This page: **{me.name}** — observer: inputs disabled, E-STOP works; "
                "*Take control* to command")

    def refresh(self) -> None:
        """A few Hz (the UI thread): the control line; inputs added since are gated."""
        if self.line is not None:
            md = self._line_md()
            if self.line.content != md:
                self.line.content = md
        self._gate_new_inputs()

    # ------------------------------------------------------------------ incoming
    def accept(self, client_id: int, message) -> bool:
        """Whether viser may handle ``message`` from page ``client_id`` (module docstring).
        Runs on viser's event loop: what it refuses is recorded and told off that loop."""
        if isinstance(message, ALWAYS_ACCEPTED) or client_id == self.holder_page():
            return True
        if (isinstance(message, vmsg.GuiUpdateMessage) and message.uuid in self.always
                and set(message.updates) <= {"value"}):
            return True
        self.dropped += 1
        if isinstance(message, vmsg.GuiUpdateMessage | vmsg.TransformControlsUpdateMessage):
            self._pool.submit(self._refused, client_id, message)
        return False

    def _refused(self, client_id: int, message) -> None:
        """Record the observer's refused command and tell its page (not too often)."""
        what = "hand" if isinstance(message, vmsg.TransformControlsUpdateMessage) else \
            self._label(message.uuid)
        try:
            self.operator.authorize(self.client_of(client_id), what)
        except NotInControl as exc:
            now = time.monotonic()
            if now - self._notified.get(client_id, -1e9) < NOTIFY_EVERY_S:
                return
            self._notified[client_id] = now
            client = self.server.get_clients().get(client_id)
            if client is not None:
                try:
                    client.add_notification("Observer", str(exc), color="yellow",
                                            auto_close_seconds=6.0)
                except Exception:  # the tab went away meanwhile
                    pass

    def _label(self, uuid: str) -> str:
        h = self.server.gui._gui_input_handle_from_uuid.get(uuid)
        return f"input {getattr(h, 'label', None) or uuid}"

    # ------------------------------------------------------------------ disabled
    def _gate_new_inputs(self) -> None:
        for uuid, handle in list(self.server.gui._gui_input_handle_from_uuid.items()):
            if uuid in self.always or uuid in self._gated:
                continue
            if not hasattr(handle._impl.props, "disabled"):  # shows only (a progress bar)
                self.always.add(uuid)
                continue
            self._gated[uuid] = handle
            original = handle._queue_update

            def queue_update(name, value, _h=handle, _send=original) -> None:
                if name == "disabled":
                    self._send_disabled(_h)
                else:
                    _send(name, value)

            handle._queue_update = queue_update  # this handle only (viser 1.1)
            self._send_disabled(handle)

    def _send_disabled(self, handle) -> None:
        """``disabled: true`` to every page but the holder (kept for late pages), the
        input's own ``disabled`` to the holder."""
        uuid = handle._impl.uuid
        holder = self.holder_page()
        msg = vmsg.GuiUpdateMessage(uuid, {"disabled": True})
        msg.excluded_self_client = holder
        self._ws.queue_message(msg)
        if holder is not None:
            client = self.server.get_clients().get(holder)
            if client is not None:
                client._websock_connection.queue_message(vmsg.GuiUpdateMessage(
                    uuid, {"disabled": bool(handle._impl.props.disabled)}))

    def _holder_changed(self, previous, new) -> None:
        # Every page learns who it is first: what it may do is said even if a later step fails.
        if self.line is not None:
            self.line.content = self._line_md()
        for cid, md in list(self._lines.items()):
            try:
                md.content = self._page_md(cid)
            except Exception:  # that page is closing
                pass
        for handle in list(self._gated.values()):
            self._send_disabled(handle)

    # ------------------------------------------------------------------ pages
    def _connected(self, client: viser.ClientHandle) -> None:
        order = (self.line._impl.props.order + 0.001) if self.line is not None else None
        self._lines[client.client_id] = client.gui.add_markdown(
            self._page_md(client.client_id), order=order)

    def _disconnected(self, client: viser.ClientHandle) -> None:
        self._lines.pop(client.client_id, None)
        self._notified.pop(client.client_id, None)
        self.operator.gone(self.client_of(client.client_id))
        self._clients.pop(client.client_id, None)

    def _take_clicked(self, event) -> None:
        """Take control: a confirmation on that page only."""
        client = event.client
        if client is None:
            return
        me = self.client_of(client)
        if self.operator.holds(me):
            return
        holder = self.operator.holder
        who = holder.label if holder is not None else "Nobody"
        gui = client.gui
        with gui.add_modal("Take control") as modal:
            gui.add_markdown(f"{who} holds control now. Taking it makes every other page an "
                             "observer and **releases Enable: the robot holds** until you "
                             "press Enable.")
            yes = gui.add_button(CONFIRM_TAKE, color="red")
            no = gui.add_button(CANCEL_TAKE)

        def confirm(_event) -> None:
            modal.close()
            self.operator.take(me, confirm=True)

        yes.on_click(confirm)
        no.on_click(lambda _e: modal.close())

    def close(self) -> None:
        self._pool.shutdown(wait=False)
