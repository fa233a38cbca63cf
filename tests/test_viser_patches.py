"""viser's lost wake-up (console/ui/viser_patches.py), reproduced deterministically.

The hazard is a thread switch at one exact point: the pushing thread sets a client buffer's
``message_event`` between ``Event.wait()``'s check of the flag and its registration of the
waiter on the loop thread. The tests put the push exactly there (``Event.wait`` asks
``self._get_loop().create_future()`` in that window), on a real ``AsyncMessageBuffer`` and its
real window generator, then push again and see whether the generator ever delivers.
"""

from __future__ import annotations

import asyncio
import threading
import time

import pytest
import viser  # noqa: F401  (the module under test patches viser)
from viser.infra import _async_message_buffer as amb
from viser.infra._messages import Message

from console.ui.viser_patches import LoopEvent, apply_viser_patches


class _Ping(Message):
    """A minimal message (no redundancy key collisions: each carries its own id)."""

    def __init__(self, k: int) -> None:
        self.k = k

    def redundancy_key(self) -> str:
        return f"ping-{self.k}"


def _run_interleaved(event_factory) -> list[int]:
    """Start a loop thread with a buffer and its window generator; push from this thread
    inside the generator's first ``Event.wait()`` window; push more; return what the generator
    delivered within 2 s of the last push."""
    loop = asyncio.new_event_loop()
    ready = threading.Event()
    got: list[int] = []
    holder: dict = {}

    async def consume():
        buf = amb.AsyncMessageBuffer(loop, persistent_messages=False)
        buf.message_event = event_factory(loop)
        holder["buf"] = buf
        ev = buf.message_event
        real_loop_of = ev._get_loop
        fired = []

        class WindowLoop:  # Event.wait()'s view of the loop, with a thread switch inside
            def create_future(self):
                if not fired:
                    fired.append(True)
                    # The pushing thread runs here, in the window, and finishes.
                    t = threading.Thread(target=buf.push, args=(_Ping(0),))
                    t.start()
                    t.join()
                return real_loop_of().create_future()

        ev._get_loop = lambda: WindowLoop()
        ready.set()
        async for window in buf.window_generator(client_id=1):
            got.extend(m.k for m in window)

    def run() -> None:
        try:
            loop.run_until_complete(consume())
        except RuntimeError:  # stopped while the lost generator still waits (the bug)
            pass

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert ready.wait(5.0)
    time.sleep(0.2)  # the generator is parked on its wait() (or lost in it)
    for k in range(1, 4):
        holder["buf"].push(_Ping(k))
        time.sleep(0.05)
    deadline = time.monotonic() + 2.0
    while len(got) < 4 and time.monotonic() < deadline:
        time.sleep(0.01)
    holder["buf"].set_done()
    thread.join(3.0)
    loop.call_soon_threadsafe(loop.stop)
    return got


def test_unpatched_viser_loses_the_wakeup_for_good():
    # The root cause: with a plain asyncio.Event the generator never wakes again, although
    # three more messages were pushed. (If a viser release fixes this, this test fails: then
    # drop the patch and this file.)
    assert _run_interleaved(lambda loop: asyncio.Event()) == []


def test_loop_event_delivers_every_message():
    assert _run_interleaved(LoopEvent) == [0, 1, 2, 3]


def test_loop_event_sets_on_the_loop_thread_only():
    loop = asyncio.new_event_loop()
    try:
        ev = LoopEvent(loop)
        ev.set()  # from a thread that runs no loop: scheduled, not set yet
        assert not ev.is_set()
        loop.call_soon(loop.stop)
        loop.run_forever()
        assert ev.is_set()
    finally:
        loop.close()
    ev.set()  # a closed loop: nothing happens, nothing raises


def test_patch_installs_loop_events_in_every_buffer_of_a_real_server():
    from console.ui import open_server

    server = open_server("127.0.0.1", 0)
    try:
        buf = server._websock_server._broadcast_buffer
        assert isinstance(buf.message_event, LoopEvent)
        apply_viser_patches()  # idempotent
        assert amb.AsyncMessageBuffer(buf.event_loop, persistent_messages=False) \
            .message_event.__class__ is LoopEvent
    finally:
        server.stop()


def test_patch_refuses_a_viser_it_was_not_written_for(monkeypatch):
    import console.ui.viser_patches as vp

    class Other:  # a buffer class without the field the fix replaces
        pass

    monkeypatch.setattr(vp, "_buffer_class", lambda: Other)
    with pytest.raises(RuntimeError, match="written for viser"):
        vp.apply_viser_patches()
