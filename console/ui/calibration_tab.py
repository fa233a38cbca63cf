"""The Calibration tab: the guided calibration wizard in the console (``docs/calibration.md``).

It calls the console's :class:`~console.surface.calibration.ConsoleCalibration`
(``console.calibration``) — the same object ``/api/calibration`` calls. Per step: title and
state, the instruction, a progress bar and the counts, the quality table (metric, value,
threshold, ✓/✗), the problems and the live numbers; the buttons (:data:`CALIBRATION_LABELS`)
are enabled only when the action applies (Accept only for a result in review: a refused
Accept says why). The Simulate button exists on the simulator only and is labelled as a
simulation; on a real robot the tab shows the instructions only. Below: ``fixture_allowed``,
Apply calibration, and the calibration in force (the store's entries, metrics and times).

:meth:`CalibrationTab.tick` (≈30 Hz, from ``Panels.record``) steps the wizard;
:meth:`CalibrationTab.refresh` (a few Hz) redraws.
"""

from __future__ import annotations

import math

import viser

from ..surface.access import Client
from .notify import notify_refusal

#: Labels of the tab's inputs (for browser tests).
CALIBRATION_LABELS = {
    "start": "Start",
    "accept": "Accept",
    "refuse": "Refuse",
    "retry": "Retry",
    "finish": "Finish (pivot)",
    "undo": "Undo last pin",
    "restart_step": "Restart from step",
    "restart": "Restart from",
    "simulate": "Simulate user (SIMULATION)",
    "apply": "Apply calibration",
}


def _fmt(v) -> str:
    if v is None:
        return "—"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else "—"
    if isinstance(v, list):
        if len(v) <= 4 and all(isinstance(x, int | float) for x in v):
            return "[" + ", ".join(_fmt(float(x)) for x in v) + "]"
        return f"[{len(v)} values]"
    if isinstance(v, dict):
        return ", ".join(f"{k}: {_fmt(x)}" for k, x in list(v.items())[:6])
    return str(v)


class CalibrationTab:
    """Build the tab's inputs inside the current GUI container (the Calibration tab)."""

    def __init__(self, server: viser.ViserServer, console, source_of=None) -> None:
        self.server = server
        self.console = console
        #: event → who sent it (see :class:`~console.ui.session_tab.SessionTab`).
        self.source_of = source_of or (lambda event: "ui")
        self.cal = getattr(console, "calibration", None)
        self.messages: list[str] = []
        self.buttons: dict = {}
        self.refreshes = 0
        gui = server.gui
        if self.cal is None:
            self.header_md = gui.add_markdown("No calibration in this console (a replay).")
            return
        self.header_md = gui.add_markdown("")
        self.instruction_md = gui.add_markdown("")
        self.progress = gui.add_progress_bar(0.0, animated=False)
        self.counts_md = gui.add_markdown("")
        for key in ("start", "accept", "refuse", "retry", "finish", "undo"):
            b = gui.add_button(CALIBRATION_LABELS[key],
                               color={"accept": "green", "refuse": "red"}.get(key))
            b.on_click(lambda e, k=key: self._guard(e, lambda: self._act(e, k)))
            self.buttons[key] = b
        if self.cal.simulated:
            b = gui.add_button(CALIBRATION_LABELS["simulate"], color="violet", icon="robot",
                               hint="SIMULATION ONLY: plays the surgeon's hand for this step "
                               "(pivoting, touching pins / the landmark)")
            b.on_click(lambda e: self._guard(e, lambda: self._act(e, "simulate")))
            self.buttons["simulate"] = b
        names = [s.name for s in self.cal.wizard.steps] if self.cal.wizard is not None \
            else ["gravity"]
        self.restart_step = gui.add_dropdown(CALIBRATION_LABELS["restart_step"], names,
                                             initial_value=names[0])
        b = gui.add_button(CALIBRATION_LABELS["restart"])
        b.on_click(lambda e: self._guard(e, lambda: self._act(
            e, "restart", step=self.restart_step.value)))
        self.buttons["restart"] = b
        self.quality_md = gui.add_markdown("")
        self.problems_md = gui.add_markdown("")
        self.live_md = gui.add_markdown("")
        self.steps_md = gui.add_markdown("")
        self.fixture_md = gui.add_markdown("")
        b = gui.add_button(CALIBRATION_LABELS["apply"], color="orange",
                           hint="Swap the loop's T_image_robot, p_ee_tip and load "
                           "compensation for the wizard's (between ticks; recorded)")
        b.on_click(lambda e: self._guard(e, lambda: self._act(e, "apply")))
        self.buttons["apply"] = b
        self.in_force_md = gui.add_markdown("")
        self.message_md = gui.add_markdown("")
        self.refresh()

    # ------------------------------------------------------------------ driving
    def tick(self) -> None:
        """≈30 Hz: one wizard step (settling, samples, the simulated user)."""
        if self.cal is not None:
            self.cal.tick()

    def refresh(self) -> None:
        """A few Hz: redraw the current step, the table, the calibration in force."""
        if self.cal is None:
            return
        doc = self.cal.snapshot()
        self.refreshes += 1
        wiz = doc["wizard"]
        cur = None
        if wiz is not None and wiz["current"] is not None:
            cur = next(s for s in wiz["steps"] if s["name"] == wiz["current"])
        if wiz is None:
            self.header_md.content = f"**Calibration wizard unavailable:** {doc['unavailable']}"
            self.instruction_md.content = _REAL_ROBOT_STEPS
        elif cur is None:
            self.header_md.content = "**Calibration complete.**"
            self.instruction_md.content = ("Every step accepted. " + (
                "Press **Apply calibration** to use it." if doc["can_apply"]
                else (doc["apply_problem"] or "")))
        else:
            k = [s["name"] for s in wiz["steps"]].index(cur["name"]) + 1
            sim = " — simulated user running" if doc["simulating"] else ""
            motion = " — **robot moving (calibration motion)**" if doc["calibration_motion"] \
                else ""
            self.header_md.content = (f"**Step {k}/{len(wiz['steps'])}: {cur['title']}** "
                                      f"({cur['state']}){motion}{sim}")
            self.instruction_md.content = cur["instruction"] + (
                f"\n\n**{doc['hand_hint']}**" if doc.get("hand_hint") else "")
        step = cur or {}
        self.progress.value = 100.0 * float(step.get("progress") or (1.0 if wiz and
                                                                     wiz["complete"] else 0))
        self.counts_md.content = ("Counts: " + _fmt(step["counts"])) if step.get("counts") \
            else ""
        st = step.get("state")
        able = {"start": st == "idle", "accept": bool(step.get("can_accept")),
                "refuse": st in ("collecting", "review", "failed"),
                "retry": st in ("review", "failed", "refused"),
                "finish": step.get("name") == "pivot" and st == "collecting",
                "undo": step.get("name") == "registration" and st == "collecting",
                "simulate": bool(step.get("name") in ("pivot", "registration",
                                                      "verification")
                                 and st in ("idle", "collecting") and not doc["simulating"]),
                "restart": wiz is not None, "apply": bool(doc["can_apply"])}
        for key, b in self.buttons.items():
            # Accept stays clickable after a failure so the refusal (and why) is shown.
            on = able.get(key, True) or (key == "accept" and st in ("failed", "refused"))
            b.disabled = not on
        q = step.get("quality") or {}
        if q:
            rows = ["| Metric | Value | Threshold | |", "|---|---|---|---|"]
            rows += [f"| {m} | {_fmt(c['value'])} | {_fmt(c['threshold'])} | "
                     f"{'✓' if c['ok'] else '✗'} |" for m, c in q.items()]
            self.quality_md.content = "\n".join(rows)
        else:
            self.quality_md.content = ""
        probs = step.get("problems") or []
        self.problems_md.content = ("**Problems:**\n" + "\n".join(f"- {p}" for p in probs)
                                    if probs else "")
        live = step.get("live") or {}
        self.live_md.content = ("Live: " + "; ".join(f"{k} {_fmt(v)}" for k, v in live.items()
                                                     if not k.startswith("recorded"))
                                if live else "")
        if wiz is not None:
            self.steps_md.content = " → ".join(
                f"{s['title']} ({s['state']})" for s in wiz["steps"])
        allowed = "yes" if doc["fixture_allowed"] else "no"
        self.fixture_md.content = (f"**Fixture allowed:** {allowed}"
                                   + (" — calibration applied to the loop" if doc["applied"]
                                      else ""))
        self.in_force_md.content = self._in_force_md(doc["calibration_in_force"])
        msgs = self.messages[-1:] + ([doc["calibration_motion_aborted"]]
                                     if doc["calibration_motion_aborted"] else [])
        self.message_md.content = "\n\n".join(
            ("Robot motion aborted: " + m) if m == doc["calibration_motion_aborted"] else m
            for m in msgs)

    @staticmethod
    def _in_force_md(cs) -> str:
        if cs is None:
            return "No calibration store."
        if "error" in cs:
            return f"**Calibration in force:** {cs['error']}"
        rows = ["**Calibration in force**", "", "| Kind | Time (UTC) | Metrics |",
                "|---|---|---|"]
        for kind in ("gravity", "hand_eye", "pivot", "registration"):
            e = cs.get(kind)
            if e is None:
                rows.append(f"| {kind} | — | none |")
                continue
            m = {k: v for k, v in e.items() if k not in ("id", "time_utc",
                                                          "software_version")}
            rows.append(f"| {kind} | {e['time_utc']} | {_fmt(m)} |")
        if cs.get("warnings"):
            rows += ["", "**Warnings:** " + "; ".join(cs["warnings"])]
        return "\n".join(rows)

    def _act(self, event, name: str, **kw) -> None:
        """Calibration action ``name`` for the page that sent ``event``: refused unless it
        holds control when the action runs (the message was accepted on arrival, the action
        runs later), and recorded as that page's."""
        source = self.source_of(event)
        if isinstance(source, Client):
            self.console.operator.authorize(source, f"calibration_{name}")
            source = source.source
        self.cal.action(name, source, **kw)

    def _guard(self, event, action) -> None:
        """Run a button's action; a refusal is shown to the operator, never raised."""
        from ..calibration.errors import CalibrationError

        try:
            action()
            self.messages.append("")
        except (CalibrationError, ValueError) as exc:
            self.messages.append(f"**Refused:** {exc}")
            notify_refusal(event, "Calibration", str(exc), seconds=8.0)
        self.refresh()


_REAL_ROBOT_STEPS = (
    "On the REMS the steps are, in order: 1. **Gravity sweep** (hands off; the robot moves "
    "through a grid of wrist orientations); 2. **Hand-eye** (hands off; ≥ 20 poses, ±35°); "
    "3. **Pivot** (pivot the burr in a divot in a cone); 4. **Registration** (touch each "
    "pin with the burr, hold still); 5. **Verification** (touch the landmark). "
    "The fixture is allowed only after the verification passes and is accepted.")
