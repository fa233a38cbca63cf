"""ROS 1 access for the CRTK backends: lazy imports, run-time ``crtk_msgs``, one node per process.

The core package never imports ROS. Only this module (and the backends that call it) do, and
only when a ROS backend is asked for.

Where ROS comes from (docs/backends.md): the ROS 1 (Noetic-era ros_comm) client libraries
are Debian packages built for Debian's ``/usr/bin/python3`` (3.11 on bookworm), installed in
``/usr/lib/python3/dist-packages``. The console runs in the project's own Python (pyenv/venv,
same 3.11 ABI), which does not see that folder. :func:`ros` first tries a plain import; when
that fails it **appends** ``/usr/lib/python3/dist-packages`` (or the folders in
``$VFCONSOLE_ROS_PYTHONPATH``, ``os.pathsep``-separated) to the *end* of ``sys.path`` and tries
again — appended, so the venv's own numpy/numba/yaml keep precedence and only what the venv
lacks (rospy, genpy, rosgraph, the message packages and their pure-Python deps) comes from
Debian. When ROS is still missing, :class:`RosUnavailable` says what to install.

``crtk_msgs`` (``OperatingState``, ``StringStamped``) is not packaged by Debian: its message
classes are generated at run time with genpy from the definitions below (verbatim from
collaborative-robotics/crtk_msgs, so the MD5 sums match a real CRTK robot's) into
``$VFCONSOLE_CACHE/ros1_msgs`` (default ``~/.cache/vfconsole/ros1_msgs``), never committed.

rospy allows one ``init_node`` per process: :func:`ensure_node` starts it once (without
signal handlers, so it works off the main thread and leaves Ctrl-C to the console) and every
backend in the process shares it.
"""

from __future__ import annotations

import hashlib
import importlib
import os
import shutil
import sys
import threading
import types
from pathlib import Path

DEBIAN_DIST_PACKAGES = "/usr/lib/python3/dist-packages"

#: The Debian packages the ROS backends, the sim node and the tests need (bookworm names).
APT_PACKAGES = (
    "python3-rospy", "python3-rosmaster", "python3-rosgraph", "python3-roslib",
    "python3-genpy", "python3-genmsg", "python3-std-msgs", "python3-geometry-msgs",
    "python3-sensor-msgs",
)

INSTALL_HINT = (
    "ROS 1 is not importable. Install Debian's ROS 1 client libraries (as root):\n"
    "    apt-get update && apt-get install -y --no-install-recommends "
    + " ".join(APT_PACKAGES) + "\n"
    f"They install for /usr/bin/python3 into {DEBIAN_DIST_PACKAGES}; vfconsole appends that "
    "folder to sys.path only when a ROS backend is used (set VFCONSOLE_ROS_PYTHONPATH to "
    "use other folders). The console's Python must be 3.11 (the Debian packages' ABI)."
)

# crtk_msgs message definitions (collaborative-robotics/crtk_msgs, msg/*.msg), verbatim.
CRTK_MSGS = {
    "OperatingState": (
        "#\n# See https://github.com/collaborative-robotics/documentation/wiki/Robot-API-status\n"
        "#\n# Standard states include DISABLED, ENABLED, PAUSED and FAULT\n#\n"
        "std_msgs/Header header\nstring          state\nbool            is_homed\n"
        "bool            is_busy\n"
    ),
    "StringStamped": "std_msgs/Header header\nstring\t        string\n",
}


class RosUnavailable(ImportError):
    """ROS 1 cannot be imported here; the message says how to install it."""


_lock = threading.Lock()
_ros: types.SimpleNamespace | None = None
_node_name: str | None = None


def _import_all():
    import geometry_msgs.msg as geometry_msgs
    import rosgraph
    import rospy
    import sensor_msgs.msg as sensor_msgs
    import std_msgs.msg as std_msgs

    return rospy, rosgraph, geometry_msgs, sensor_msgs, std_msgs


def ros() -> types.SimpleNamespace:
    """The ROS modules: ``rospy``, ``rosgraph``, ``geometry_msgs``, ``sensor_msgs``,
    ``std_msgs`` (the ``.msg`` modules) and ``crtk_msgs`` (generated). Imported once;
    :class:`RosUnavailable` (with the install instructions) when ROS is missing."""
    global _ros
    with _lock:
        if _ros is not None:
            return _ros
        try:
            mods = _import_all()
        except ImportError:
            extra = os.environ.get("VFCONSOLE_ROS_PYTHONPATH", DEBIAN_DIST_PACKAGES)
            for folder in extra.split(os.pathsep):
                if folder and folder not in sys.path and os.path.isdir(folder):
                    sys.path.append(folder)  # appended: the venv's packages keep precedence
            try:
                mods = _import_all()
            except ImportError as exc:
                raise RosUnavailable(f"{INSTALL_HINT}\n(import error: {exc})") from exc
        rospy, rosgraph, geometry_msgs, sensor_msgs, std_msgs = mods
        crtk = _crtk_msgs(std_msgs)
        _ros = types.SimpleNamespace(rospy=rospy, rosgraph=rosgraph, geometry_msgs=geometry_msgs,
                                     sensor_msgs=sensor_msgs, std_msgs=std_msgs, crtk_msgs=crtk)
        return _ros


def available() -> tuple[bool, str]:
    """``(True, "")`` when ROS 1 imports here, else ``(False, why and how to install)``."""
    try:
        ros()
    except RosUnavailable as exc:
        return False, str(exc)
    except Exception as exc:  # a broken install (e.g. genpy failing): say so, do not crash
        return False, f"ROS 1 import failed: {type(exc).__name__}: {exc}"
    return True, ""


def cache_dir() -> Path:
    base = os.environ.get("VFCONSOLE_CACHE")
    root = Path(base) if base else Path.home() / ".cache" / "vfconsole"
    return root / "ros1_msgs"


def _crtk_msgs(std_msgs) -> types.ModuleType:
    """Generate (once per definition set, cached on disk) and import ``crtk_msgs.msg``."""
    import genmsg
    import genmsg.msg_loader
    import genpy.generator

    key = hashlib.sha256(repr(sorted(CRTK_MSGS.items())).encode()).hexdigest()[:12]
    root = cache_dir() / key
    pkg = root / "crtk_msgs"
    done = pkg / "msg" / "__init__.py"
    if not done.exists():
        tmp = root.parent / f"{key}.tmp{os.getpid()}"
        msgdir = tmp / "crtk_msgs" / "msg"
        msgdir.mkdir(parents=True, exist_ok=True)
        ctx = genmsg.MsgContext.create_default()
        # std_msgs/Header's definition from the installed std_msgs (the same text genpy
        # would read from the .msg file).
        hdr = genmsg.msg_loader.load_msg_from_string(ctx, std_msgs.Header._full_text,
                                                     "std_msgs/Header")
        ctx.register("std_msgs/Header", hdr)
        search = {"std_msgs": [], "crtk_msgs": []}
        for name, text in CRTK_MSGS.items():
            spec = genmsg.msg_loader.load_msg_from_string(ctx, text, f"crtk_msgs/{name}")
            ctx.register(f"crtk_msgs/{name}", spec)
            code = "\n".join(genpy.generator.msg_generator(ctx, spec, search))
            (msgdir / f"_{name}.py").write_text(code + "\n")
        (msgdir / "__init__.py").write_text(
            "".join(f"from ._{n} import *\n" for n in sorted(CRTK_MSGS)))
        (tmp / "crtk_msgs" / "__init__.py").write_text("")
        root.mkdir(parents=True, exist_ok=True)
        try:
            os.replace(tmp / "crtk_msgs", pkg)  # atomic: a half-written cache is never used
        except OSError:
            if not done.exists():  # not another process winning the race: a real error
                raise
        shutil.rmtree(tmp, ignore_errors=True)
    if str(root) not in sys.path:
        sys.path.insert(0, str(root))
    return importlib.import_module("crtk_msgs.msg")


def ensure_node(name: str = "vfconsole") -> str:
    """Start this process's ROS node once (``anonymous``, no signal handlers); return its
    fully-qualified name. Raises RuntimeError naming ``ROS_MASTER_URI`` when no master
    answers."""
    global _node_name
    r = ros()
    with _lock:
        if _node_name is not None:
            return _node_name
        uri = r.rosgraph.get_master_uri()
        if not r.rosgraph.is_master_online(uri):
            raise RuntimeError(f"no ROS master at ROS_MASTER_URI={uri} (start `roscore` or "
                               "`rosmaster --core`, or set ROS_MASTER_URI)")
        if not r.rospy.core.is_initialized():
            r.rospy.init_node(name, anonymous=True, disable_signals=True)
        _node_name = r.rospy.get_name()
        return _node_name


def join_ns(ns: str, topic: str) -> str:
    """``/REMS/Research`` + ``compliance/servo_cf`` → ``/REMS/Research/compliance/servo_cf``."""
    ns = "/" + ns.strip("/") if ns.strip("/") else ""
    return f"{ns}/{topic.strip('/')}"
