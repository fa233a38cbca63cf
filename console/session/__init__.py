"""Sessions: crash-safe recording of trials, reading them back, exports and reports.

* :class:`Recorder` (``recorder.py``): ``meta.json``, ``events.jsonl`` and the Arrow IPC
  sample stream of one session, read from the loop's record ring (``ControlLoop.records``).
* :func:`load_session` (``reader.py``): a session as pandas DataFrames.
* ``export.py`` (CSV, HDF5), ``report.py`` (metrics and the HTML report), ``commands.py``
  (``vfconsole sessions ...``).
"""

from .reader import Session, list_sessions, load_session, resolve
from .recorder import Recorder, SessionError, params_doc, session_meta, sessions_dir

__all__ = ["Recorder", "Session", "SessionError", "list_sessions", "load_session",
           "params_doc", "resolve", "session_meta", "sessions_dir"]
