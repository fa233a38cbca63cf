"""What every wizard step shares: :class:`WizardStep` (state, instruction, progress,
quality, the operator's actions, solving in a worker) and its small helpers."""

from __future__ import annotations

import concurrent.futures
import math
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import numpy as np

from ...frames import relative_rotation_angle
from ..errors import CalibrationError
from .settings import Check, StepState, replace_settings


def angle_deg(R1: np.ndarray, R2: np.ndarray) -> float:
    """Angle (deg) of ``R1ᵀ R2`` (no validation; accurate near 0)."""
    return math.degrees(relative_rotation_angle(R1, R2))


def mean_pose(Ts: Sequence[np.ndarray]) -> np.ndarray:
    """Mean of rigid transforms: mean translation, chordal-mean rotation (nearest the sum)."""
    T = np.asarray(Ts, dtype=np.float64)
    U, _, Vt = np.linalg.svd(T[:, :3, :3].sum(axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    out = np.eye(4)
    out[:3, :3] = U @ D @ Vt
    out[:3, 3] = T[:, :3, 3].mean(axis=0)
    return out


def json_value(v):
    """JSON-ready value: numpy → Python, non-finite → None."""
    if isinstance(v, np.ndarray):
        return [json_value(x) for x in v.tolist()]
    if isinstance(v, list | tuple):
        return [json_value(x) for x in v]
    if isinstance(v, Mapping):
        return {str(k): json_value(x) for k, x in v.items()}
    if isinstance(v, bool | np.bool_):
        return bool(v)
    if isinstance(v, int | np.integer):
        return int(v)
    if isinstance(v, float | np.floating):
        v = float(v)
        return v if math.isfinite(v) else None
    return v




class WizardStep:
    """One step of the wizard (see the module docstring for the contract).

    Read by a UI: ``name``, ``title``, ``state``, ``instruction``, ``progress``, ``counts``,
    ``quality``, ``problems``, ``live``, ``result``; :meth:`as_dict` for all of them at once.
    """

    name = "step"
    title = "Step"

    def __init__(self, wizard, settings) -> None:  # wizard: the CalibrationWizard
        self.wizard = wizard
        self.settings = settings
        self.state = StepState.IDLE
        self.quality: dict[str, Check] = {}
        self.problems: list[str] = []
        self.live: dict = {}
        self.result = None
        self._pending: _PendingSolve | None = None
        self._reset()

    # ------------------------------------------------------------ for subclasses
    def _reset(self) -> None:
        """Clear the samples (start of a collection)."""

    def _begin(self, now: float) -> None:
        """Start collecting (after _reset)."""

    def _update(self, now: float) -> None:
        """One tick while collecting."""

    def _stop(self) -> None:
        """Stop whatever moves (refuse during collection)."""

    def _apply(self) -> None:
        """Put the reviewed result into the store (accept)."""

    def _collecting_instruction(self) -> str:
        return "Collecting…"

    def _idle_instruction(self) -> str:
        return f"{self.title}: press Start."

    def _progress(self) -> tuple[float, dict]:
        return 0.0, {}

    # ------------------------------------------------------------ the contract
    @property
    def solving(self) -> bool:
        """True while the step's solve runs in the wizard's ``solver`` (state collecting)."""
        return self._pending is not None

    @property
    def instruction(self) -> str:
        st = self.state
        if st is StepState.IDLE:
            return self._idle_instruction()
        if st is StepState.COLLECTING and self._pending is not None:
            return (f"{self.title}: solving… (collection done: {self._pending.what}; the "
                    "result follows)")
        if st is StepState.COLLECTING:
            return self._collecting_instruction()
        if st is StepState.REVIEW:
            return (f"{self.title}: the result passes every threshold. Check the numbers, "
                    "then Accept or Refuse.")
        if st is StepState.FAILED:
            return (f"{self.title} refused: {'; '.join(self.problems)}. It cannot be applied; "
                    "Retry.")
        if st is StepState.REFUSED:
            return f"{self.title} refused by the operator. Retry to collect again."
        return f"{self.title}: accepted and saved."

    @property
    def progress(self) -> float:
        if self.state in (StepState.REVIEW, StepState.ACCEPTED):
            return 1.0
        return float(min(max(self._progress()[0], 0.0), 1.0))

    @property
    def counts(self) -> dict:
        counts = self._progress()[1]
        return {**counts, "solving": True} if self._pending is not None else counts

    @property
    def can_accept(self) -> bool:
        return self.state is StepState.REVIEW

    def start(self) -> None:
        """Begin collecting (robot-driven steps start moving the robot)."""
        if self.state is not StepState.IDLE:
            raise CalibrationError(f"{self.title}: start() needs the idle state, it is "
                                   f"{self.state.value}")
        self._go(self.wizard._now())

    def _go(self, now: float) -> None:
        self._drop_solve()
        self.quality, self.problems, self.live, self.result = {}, [], {}, None
        self._reset()
        self.state = StepState.COLLECTING
        self._begin(now)

    def update(self, now: float) -> None:
        if self.state is not StepState.COLLECTING:
            return
        if self._pending is not None:
            self._poll_solve()
        else:
            self._update(now)

    def accept(self) -> None:
        """Apply the result (store add + save). Raises CalibrationError unless in review."""
        if self.state is not StepState.REVIEW:
            why = "; ".join(self.problems) if self.problems else self.state.value
            raise CalibrationError(f"{self.title}: cannot accept a result that is not in "
                                   f"review ({self.state.value}: {why})")
        try:
            self._apply()
        except CalibrationError as exc:
            self.problems.append(f"the store refused it: {exc}")
            self.state = StepState.FAILED
            raise
        except OSError as exc:
            self.problems.append(f"could not save the calibration file: {exc}")
            self.state = StepState.FAILED
            raise CalibrationError(f"{self.title}: could not save: {exc}") from exc
        self.state = StepState.ACCEPTED
        self.wizard._advance()

    def refuse(self, reason: str = "") -> None:
        """Refuse the result (or abort the collection; a sweep stops the robot)."""
        if self.state is StepState.ACCEPTED:
            raise CalibrationError(f"{self.title}: already accepted; use restart_from()")
        if self.state is StepState.COLLECTING:
            self._stop()
        self._drop_solve()
        self.problems.append("refused by the operator" + (f": {reason}" if reason else ""))
        self.state = StepState.REFUSED

    def retry(self, **settings) -> None:
        """Collect again from scratch, optionally with changed settings (field=value of
        this step's settings dataclass)."""
        if self.state is StepState.ACCEPTED:
            raise CalibrationError(f"{self.title}: already accepted; use restart_from()")
        if self.state is StepState.COLLECTING:
            self._stop()
        if settings:
            # Checked before anything changes (replace_settings raises, naming the field).
            self.settings = replace_settings(self.settings, settings, f"{self.name} settings")
        self._go(self.wizard._now())

    def reset(self) -> None:
        """Back to idle (restart_from)."""
        if self.state is StepState.COLLECTING:
            self._stop()
        self._drop_solve()
        self.state = StepState.IDLE
        self.quality, self.problems, self.live, self.result = {}, [], {}, None
        self._reset()

    # ------------------------------------------------------------ solving
    def _run_solve(self, what: str, fn: Callable, args: tuple, kwargs: dict,
                   done: Callable) -> None:
        """Solve ``fn(*args, **kwargs)`` and call ``done(result, None)``, or ``done(None,
        error)`` when the solver refuses (:class:`CalibrationError`). Without a ``solver``:
        now, inline. With one: ``fn`` (a module-level function) and its arguments (picklable)
        are submitted and the step polls the future on each ``update``. Any other error from
        the solver fails the step (it can never be accepted) and is raised from that call."""
        solver = self.wizard.solver
        if solver is None:
            self._finish_solve(done, lambda: fn(*args, **kwargs))
            return
        try:
            fut = solver.submit(fn, *args, **kwargs)
        except Exception as exc:  # a shut-down or broken pool
            self._judge({}, [f"the solver could not start: {type(exc).__name__}: {exc}"])
            return
        self._pending = _PendingSolve(fut, done, what)

    def _poll_solve(self) -> None:
        p = self._pending
        if not p.future.done():
            return
        self._pending = None
        self._finish_solve(p.done, p.future.result)

    def _finish_solve(self, done: Callable, get: Callable) -> None:
        try:
            res = get()
        except CalibrationError as exc:
            done(None, exc)
            return
        except concurrent.futures.CancelledError:
            self._judge({}, ["the solve was cancelled"])
            return
        except Exception as exc:
            self._judge({}, [f"the solver failed: {type(exc).__name__}: {exc}"])
            raise
        done(res, None)

    def _drop_solve(self) -> None:
        """Forget a pending solve (cancelled if it has not started; a running one's result
        is never looked at)."""
        p, self._pending = self._pending, None
        if p is not None:
            p.future.cancel()

    def _refuse_while_solving(self, action: str) -> None:
        if self._pending is not None:
            raise CalibrationError(f"{self.title}: {action}() while solving: wait for the "
                                   "result (or refuse)")

    def finish(self) -> None:
        raise CalibrationError(f"{self.title}: finish() is not available for this step")

    def undo(self) -> None:
        raise CalibrationError(f"{self.title}: undo() is not available for this step")

    # ------------------------------------------------------------ judging
    def _judge(self, quality: dict[str, Check], problems: list[str]) -> None:
        """Set quality, problems and the state (review only when everything passes)."""
        self.quality = quality
        for k, c in quality.items():
            if not c.ok:
                problems.append(f"{k} {fmt_value(c.value)} fails its threshold "
                                f"{fmt_value(c.threshold)}")
        self.problems = problems
        self.state = StepState.FAILED if problems else StepState.REVIEW

    def as_dict(self) -> dict:
        """Everything a panel shows, JSON-ready."""
        p, counts = self.progress, self.counts
        return {"name": self.name, "title": self.title, "state": self.state.value,
                "instruction": self.instruction, "progress": p, "counts": json_value(counts),
                "quality": {k: {"value": json_value(c.value), "threshold": json_value(c.threshold),
                                "ok": bool(c.ok)} for k, c in self.quality.items()},
                "problems": list(self.problems), "live": json_value(self.live),
                "can_accept": self.can_accept, "solving": self.solving}


class _PendingSolve(NamedTuple):
    future: concurrent.futures.Future
    done: Callable
    what: str


def fmt_value(v) -> str:
    if isinstance(v, float | np.floating):
        return f"{float(v):.4g}"
    return str(v)


def at_most(value, limit) -> Check:
    return Check(float(value), float(limit), bool(math.isfinite(value) and value <= limit))


def at_least(value, limit) -> Check:
    return Check(float(value), float(limit), bool(math.isfinite(value) and value >= limit))
