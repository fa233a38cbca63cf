"""Fixes for viser behaviour the console cannot live with, applied once before a server starts.

**Lost wake-up of a client's message stream** (viser 1.1.x). ``AsyncMessageBuffer.push`` sets
its ``message_event`` (an ``asyncio.Event``) directly from the pushing thread — the console's UI
thread — as well as through ``call_soon_threadsafe``. ``asyncio.Event`` is not thread-safe.
When that direct ``set()`` lands between ``Event.wait()``'s check of the flag and its
registration of the waiter, both on the event loop's thread, the flag is left set with a
waiter nobody wakes; every later ``set()`` is a no-op (the flag is already set), so that
client's window generator sleeps for good. The page then stops receiving updates while the
server keeps queueing them (its update counter keeps rising), and a second client unblocks it
(its generator clears the flag, and the next ``set()`` wakes every waiter). The console's short
switch interval (``sys.setswitchinterval(1e-4)``, for the loop) makes such a thread switch in
that window far more likely. The fix: every buffer's ``message_event`` is a :class:`LoopEvent`,
whose ``set()`` from another thread is handed to the loop (``call_soon_threadsafe``), so the flag
and its waiters are only ever touched on the loop's own thread. ``tests/test_viser_patches.py``
reproduces the interleaving deterministically, with and without the fix.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses

#: viser releases this module was written for and tested against (pyproject pins the same).
TESTED_VISER = ("1.1.",)


class LoopEvent(asyncio.Event):
    """An ``asyncio.Event`` owned by one event loop that any thread may ``set()``.

    ``set()`` on the owning loop's thread sets it at once; from any other thread it schedules the
    set on the loop (a closed loop has no waiter left to wake: then nothing happens).
    ``wait()`` and ``clear()`` are for the loop's thread only, as for any asyncio.Event.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        super().__init__()
        self._owner = loop

    def set(self) -> None:
        try:
            on_loop = asyncio.get_running_loop() is self._owner
        except RuntimeError:  # no loop runs in this thread
            on_loop = False
        if on_loop:
            super().set()
            return
        try:
            self._owner.call_soon_threadsafe(super().set)
        except RuntimeError:  # the loop is closed (teardown)
            pass


def _buffer_class():
    from viser.infra import _async_message_buffer as amb

    return amb.AsyncMessageBuffer


def apply_viser_patches() -> None:
    """Install the fixes above (idempotent). RuntimeError when the installed viser is not one
    they were written for, or its message buffer no longer has the fields they replace: a fix
    must never silently stop applying."""
    import viser

    cls = _buffer_class()
    if getattr(cls, "_vfconsole_loop_event", False):
        return
    names = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else set()
    if not str(viser.__version__).startswith(TESTED_VISER) or not {
            "event_loop", "message_event"} <= names:
        raise RuntimeError(
            f"viser {viser.__version__}: console/ui/viser_patches.py was written for viser "
            f"{', '.join(v + 'x' for v in TESTED_VISER)} (its AsyncMessageBuffer.message_event "
            "lost wake-up); install that version (pyproject.toml pins it) or re-check the fix")
    original_init = cls.__init__

    def __init__(self, *args, **kwargs) -> None:
        original_init(self, *args, **kwargs)
        self.message_event = LoopEvent(self.event_loop)

    cls.__init__ = __init__
    cls._vfconsole_loop_event = True


@contextlib.contextmanager
def quiet_viser_banner():
    """Silence viser's own start-up banner (its URL box, printed with ``rich`` whatever its
    ``verbose``) while a server starts: ``vfconsole run`` prints the URLs itself, once the
    whole console is ready. ``rich``'s global console is quiet for that time only."""
    import rich

    console = rich.get_console()
    before = console.quiet
    console.quiet = True
    try:
        yield
    finally:
        console.quiet = before
