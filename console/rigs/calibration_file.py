"""A calibration file's geometry for the loop (``vfconsole run --backend rems --calibration``).

The loop needs ``T_image_robot`` (registration), ``p_ee_tip`` (hand-eye ∘ pivot) and the
drill's load compensation (the gravity model), all from one file that the calibration store
verifies (``console/calibration/store.py``): geometry is never filled in with a default.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ..frames import invert

#: Why ``--backend rems`` without a calibration does not start.
NEEDS_CALIBRATION = (
    "--backend rems needs the geometry from a calibration: T_image_robot (registration), "
    "p_ee_tip (pivot / hand-eye) and the drill's load compensation. Pass --calibration FILE, "
    "or --sim-ground-truth when driving `vfconsole sim-node` (the simulator's own model; "
    "never for a real robot). Refusing to start rather than guess the geometry.")


class NotUsableByTheLoop(ValueError):
    """A calibration file that loads but cannot give the loop its geometry yet (incomplete,
    or registered to the reference marker): ``--calibrate`` starts without geometry then."""


def rig_calibration_or_none(path: str, burr_radius_mm: float, calibrate: bool):
    """:func:`load_rig_calibration`'s answer, or with ``calibrate`` (``--calibrate``) the
    reason the loop starts without geometry (a string) when the file is absent or not yet
    complete. A file that exists but is broken (bad JSON, another tool, edited results) is
    refused either way: the wizard would otherwise write over it."""
    if not calibrate:
        return load_rig_calibration(path, burr_radius_mm)
    if not Path(path).exists():
        return f"uncalibrated: {path} does not exist yet (the wizard writes it)"
    try:
        return load_rig_calibration(path, burr_radius_mm)
    except NotUsableByTheLoop as exc:
        return f"uncalibrated: {exc}"


def load_rig_calibration(path: str, burr_radius_mm: float):
    """``(T_robot_image, p_ee_tip, compensate, source)`` for the loop from the calibration
    file ``path`` (``console/calibration/store.py``).

    The file must load (the store's checks: schema, a tool with this ``burr_radius_mm``,
    every result in force reproduced from its samples) and be complete — pivot, hand-eye,
    registration (not stale) and gravity — so that ``T_image_robot`` (registration),
    ``p_ee_tip`` (hand-eye ∘ pivot, mm) and the load compensation (the gravity model) all
    come from it; otherwise ValueError (CalibrationError) saying what is wrong. A
    registration to the reference marker (the loop then follows the marker's live pose) is
    refused here: only the console's wizard (``--calibrate``) applies one, after a
    verification touch in that session.
    """
    try:
        from ..calibration.store import CalibrationStore, Tool
    except ImportError:  # a trimmed install: refuse, never start without the geometry
        raise ValueError(f"--calibration {path}: this build has no calibration store to "
                         "load it with (console/calibration/store.py); --backend rems cannot "
                         "start without one (--sim-ground-truth only for `vfconsole "
                         "sim-node`)") from None

    # The console has no tool name of its own yet: the file's name, with the console's burr
    # radius, so a file for another burr size is refused by the store.
    try:
        name = json.loads(Path(path).read_text(encoding="utf-8"))["tool"]["name"]
    except Exception:  # unreadable or malformed: the store's load names the problem
        name = None
    tool = Tool(name if isinstance(name, str) and name.strip() else "(unnamed tool)",
                burr_radius_mm)
    cs = CalibrationStore.load(path, tool).calibration_set()
    if not cs.complete:
        why = [f"no {k} calibration in force" for k in cs.missing()] + list(cs.warnings)
        raise NotUsableByTheLoop(
            f"--calibration {path}: incomplete for the loop: {'; '.join(why)}. "
            "--backend rems needs pivot, hand-eye, registration and gravity")
    if cs.needs_reference_marker:
        raise NotUsableByTheLoop(
            f"--calibration {path}: the registration is to the reference marker, which the "
            "loop follows live only in a console that verified it: start with --calibrate "
            "(the wizard; redo the verification, then Apply), or register in the robot or "
            "tracker frame")
    T = np.asarray(cs.T_image_robot(), dtype=float)
    p = np.asarray(cs.p_ee_tip, dtype=float).reshape(3)
    return invert(T), p, cs.compensate, f"calibration {path}"
