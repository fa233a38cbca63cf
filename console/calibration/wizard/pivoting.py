"""The pivot step: the user pivots the burr in a divot; kept samples, live coverage and
residual, then the pivot solve."""

from __future__ import annotations

import math

import numpy as np

from ..errors import CalibrationError
from ..handeye import check_pose_diversity
from ..pivot import calibrate_pivot, pivot_aos, pivot_residuals
from .settings import Check, StepState
from .step import WizardStep, angle_deg, at_least, at_most


class PivotStep(WizardStep):
    """Step 3: pivot auto-collection with motion thresholds and :func:`calibrate_pivot`."""

    name = "pivot"
    title = "Pivot"

    def _reset(self) -> None:
        self._poses: list[np.ndarray] = []
        self._last_t = -math.inf
        self._spread = 0.0
        self._axis_spread = 0.0
        self._seen = 0

    def _idle_instruction(self) -> str:
        return (f"{self.title}: seat the burr in the divot, press Start, then pivot the drill "
                f"slowly in a cone (≥ ±{self.settings.target_spread_deg / 2:.0f}° every way) "
                "keeping the burr in the divot.")

    def _collecting_instruction(self) -> str:
        s = self.settings
        need = []
        if len(self._poses) < s.target_samples:
            need.append(f"{s.target_samples - len(self._poses)} more samples")
        if self._spread < s.target_spread_deg:
            need.append(f"tilt further (spread {self._spread:.0f}° of "
                        f"{s.target_spread_deg:g}°)")
        if self._axis_spread < s.min_axis_spread_deg:
            need.append("pivot in a cone, not in one plane")
        return (f"{self.title}: keep pivoting with the burr in the divot — "
                + (", ".join(need) if need else "done") + ".")

    def _progress(self) -> tuple[float, dict]:
        s = self.settings
        n = len(self._poses)
        p = min(n / s.target_samples, self._spread / s.target_spread_deg,
                self._axis_spread / s.min_axis_spread_deg if s.min_axis_spread_deg else 1.0)
        return p, {"samples": (n, s.target_samples), "frames_seen": self._seen}

    def _update(self, now: float) -> None:
        s = self.settings
        p = self.wizard.tracker.pose(self.wizard.drill_marker)
        if not p.ok or p.t_s <= self._last_t:
            return
        self._last_t = p.t_s
        self._seen += 1
        T = np.array(p.T_tracker_marker)
        if self._poses:
            last = self._poses[-1]
            moved = float(np.linalg.norm(T[:3, 3] - last[:3, 3]))
            turned = angle_deg(last[:3, :3], T[:3, :3])
            if moved < s.min_move_mm and turned < s.min_rotation_deg:
                return
            self._spread = max(self._spread, angle_deg(self._poses[0][:3, :3], T[:3, :3]))
        self._poses.append(T)
        n = len(self._poses)
        if n % s.live_every == 0 or n >= s.target_samples:
            self._live_update()
        done = (n >= s.target_samples and self._spread >= s.target_spread_deg
                and self._axis_spread >= s.min_axis_spread_deg)
        if done or n >= s.max_samples:
            self._solve()

    def _live_update(self) -> None:
        P = np.array(self._poses)
        self._axis_spread = check_pose_diversity(P).rotation_spread_deg[1]
        live = {"n_poses": len(P), "orientation_spread_deg": self._spread,
                "axis_spread_deg": self._axis_spread, "rms_3d_mm": None, "tip_mm": None}
        try:
            tip, piv = pivot_aos(P)
            d = np.linalg.norm(pivot_residuals(P, tip, piv), axis=1)
            live.update(rms_3d_mm=float(np.sqrt(np.mean(d * d))), tip_mm=tip.tolist())
        except CalibrationError:
            pass
        self.live = live

    def finish(self) -> None:
        """Stop collecting now and solve with the samples so far."""
        if self.state is not StepState.COLLECTING:
            raise CalibrationError(f"{self.title}: finish() while collecting only")
        self._refuse_while_solving("finish")
        self._solve()

    def _solve(self) -> None:
        th, s = self.wizard.thresholds, self.settings
        P = np.array(self._poses).reshape(-1, 4, 4)
        quality = {"n_poses": Check(len(P), th.pivot_min_poses, len(P) >= th.pivot_min_poses)}
        self._run_solve(f"{len(P)} poses", calibrate_pivot, (P, s.method),
                        dict(min_spread_deg=th.pivot_min_spread_deg,
                             n_bootstrap=s.n_bootstrap, seed=s.seed),
                        lambda res, exc: self._solved(res, exc, quality))

    def _solved(self, res, exc, quality: dict) -> None:
        th = self.wizard.thresholds
        if exc is not None:
            self._judge(quality, [str(exc)])
            return
        self.result = res
        frac = len(res.outliers) / max(res.n_poses, 1)
        quality.update(rms_3d_mm=at_most(res.rms_3d_mm, th.pivot_max_rms_3d_mm),
                       orientation_spread_deg=at_least(res.orientation_spread_deg,
                                                  th.pivot_min_spread_deg),
                       outlier_fraction=at_most(frac, th.pivot_max_outlier_fraction))
        self.live = {**self.live, "rms_3d_mm": res.rms_3d_mm, "mean_3d_mm": res.mean_3d_mm,
                     "rms_component_mm": res.rms_component_mm, "tip_mm": res.tip_mm.tolist(),
                     "tip_ci95_mm": res.tip_ci95_mm, "outliers": list(res.outliers)}
        self._judge(quality, [])

    def _apply(self) -> None:
        st = self.wizard.store
        st.add_pivot(self.result, np.array(self._poses))
        st.save()
