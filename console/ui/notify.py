"""Show a refusal to the operator who caused it (a viser notification in their tab)."""

from __future__ import annotations


def notify_refusal(source, title: str, message: str, seconds: float = 6.0) -> None:
    """A red notification in the browser tab behind ``source`` (a viser event or client);
    nothing when there is none (a server-side call) or the tab closed meanwhile."""
    client = getattr(source, "client", source)
    if client is None or not hasattr(client, "add_notification"):
        return
    try:
        client.add_notification(title, message, color="red", auto_close_seconds=seconds)
    except Exception:  # the tab went away between the click and now
        pass
