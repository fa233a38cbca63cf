"""The REST API (FastAPI), served in the console process beside the viser scene.

``routes.py``: :func:`make_api` over a :class:`~console.surface.Console`; every route calls
the same command surface as the panels (``docs/architecture.md``).
"""

from .routes import make_api, web_assets_dir

__all__ = ["make_api", "web_assets_dir"]
