"""The calibration package's one error type.

Every solver, loader and check in :mod:`console.calibration` raises :class:`CalibrationError`
for input or data it refuses (too few poses, too little rotation, a malformed pose file, an
orientation outside a fitted model's range), with a message that names the file or field and
says what is wrong. It subclasses ``ValueError`` so the CLI's input-error path (exit status 2)
and callers that already catch ``ValueError`` handle it without knowing this module.
"""

from __future__ import annotations

__all__ = ["CalibrationError"]


class CalibrationError(ValueError):
    """A calibration input or result was refused; the message says which and why."""
