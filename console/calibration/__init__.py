"""Calibration of the drilling setup (docs/calibration.md): pure, UI-agnostic solvers for
the chain robot ← drill marker (hand-eye, with robot ← tracker), drill marker ← burr centre
(pivot), image ← robot/tracker (paired-point registration) and the drill + cable load on the
force sensor (gravity model), each citing its method and returning its result with the
quality numbers it is judged by, plus the loaders and CLI actions for recorded data. Modules
here import no thread, viser or robot backend; they raise :class:`errors.CalibrationError`
(a ``ValueError``) for input they refuse.
"""
