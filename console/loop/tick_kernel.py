"""The control tick as compiled code: one ``nogil`` call per tick, or per run of ticks.

What :class:`~console.loop.ControlLoop` does each tick (its module docstring, docs/safety.md,
docs/virtual-fixture.md) happens here, on preallocated arrays, without the GIL:

* :func:`core_tick` — from the robot's readings to the command: load compensation, the burr
  in the image, the SDF query (``console.anatomy.sdf.query_point``), the force law, the
  command and its speed, the tip speed measured from the pose, the safety step
  (:func:`~console.control.safety.safety_step`), calibration motion, gating, drilling,
  trial metrics, and one record in the ring (what a :class:`~console.loop.Snapshot` is
  built from). Its outputs for the robot are actions (state commands, then one servo
  command) that the caller sends.
* :func:`fused_tick` — the simulated REMS in the same call: its step
  (:func:`~console.robots.sim.sim_advance`), its readings, :func:`core_tick`, and the
  actions applied to the simulator's arrays.
* :func:`run_ticks` — the one entry point: up to ``n`` fused ticks in one call (or one
  :func:`core_tick` for a backend Python reads and commands), either back to back (``--fast``
  trials) or each at its deadline (:func:`~console.control.timing.timer_wait`: an absolute
  sleep and a spin on the monotonic clock, so a thread that holds the GIL cannot delay the
  wake-up). It returns after the tick that needs Python: an event to convert, a thread
  waiting for the simulator's lock, a wake-up request (a parameter change, a calibration,
  a stop), the record ring's limit; or before a tick whose sensor noise Python has not
  drawn yet (three blocks, three seconds at 1 kHz, after the last return).

The arrays are grouped in tuples (``L`` the loop's own, ``comp`` the load compensation,
``sdf`` the fields' ``kernel_args``, ``drill``, ``met``, ``saf`` the safety step's, ``ring``,
``sim`` the simulator's) built by :class:`TickArrays` and the owners; names of their slots
are the constants below. Nothing here allocates or raises.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from ..anatomy import sdf as _sdf
from ..anatomy.sdf import query_point
from ..calibration import gravity as _gravity
from ..calibration.gravity import _compensate_kernel
from ..control import admittance as _admittance
from ..control import compiled as _compiled
from ..control import safety as sfy
from ..control import timing as _timing
from ..control import virtual_fixture as _vf
from ..control.compiled import (
    all_finite,
    dot3,
    exchange,
    gemm3,
    gemv3,
    load_acquire,
    monotonic_s,
    store_release,
    track_dependencies,
)
from ..control.timing import TK_LAST, timer_wait
from ..control.virtual_fixture import vf_force_into
from ..drilling import metrics as _metrics
from ..drilling import volume as _volume
from ..drilling.metrics import accumulate
from ..drilling.volume import _remove_sphere_kernel
from ..robots import kinematics as _kinematics
from ..robots import sim as rsim

# The compiled tick inlines the code of all these modules: its cache is stale when any
# changes (numba alone would only look at this file).
track_dependencies(__file__, [m.__file__ for m in (
    _sdf, _gravity, _admittance, _compiled, sfy, _timing, _vf, _metrics, _volume,
    _kinematics, rsim)])

# ----------------------------------------------------------------------------- layout
# L[0]: float64 scalars.
LF_DT, LF_NOW, LF_LATE, LF_BURR, LF_MAXV, LF_MAXW, LF_RESUME_UNTIL = 0, 1, 2, 3, 4, 5, 6
LF_SPEED_TAU, LF_SPD_T, LF_MEAS_V, LF_MEAS_W, LF_CMD_V, LF_CMD_W, LF_VOXEL = 7, 8, 9, 10, 11, 12, 13
LF_FSAT, LF_MSAT, LF_GRACE, LF_SPEED_S, LF_SPEED_BETA, LF_SPD_ST, LF_SIZE = (
    14, 15, 16, 17, 18, 19, 20)
# L[1]: int64 scalars.
LI_MODE, LI_VF_ON, LI_DRILL_ON, LI_COMMAND, LI_GEOMETRY, LI_COMP = 0, 1, 2, 3, 4, 5
LI_HAS_DRILL, LI_HAS_METRICS, LI_MISSED, LI_TICK, LI_CM, LI_SPARE = 6, 7, 8, 9, 10, 11
LI_PAUSED_BY_LOOP, LI_PARAMS_ID, LI_INJECT, LI_SPD_HAVE, LI_TRACKER_OK = 12, 13, 14, 15, 16
LI_CHUNK_SHIFT, LI_INCREMENTAL, LI_HOLD, LI_DIST_BAD, LI_DIST_WHAT = 17, 18, 19, 20, 21
LI_COMP_OUT, LI_COMP_LAST_OK, LI_LEV, LI_CLOCK, LI_SPD_EPOCH, LI_SIZE = 22, 23, 24, 25, 26, 27
# The shared flags (L[-1], int64), written by other threads or read by them.
SH_ENABLE, SH_ESTOP, SH_ACK, SH_WAKE, SH_PUBLISHED, SH_LIMIT, SH_SIZE = 0, 1, 2, 3, 4, 5, 6
# Readings (a generic backend's, written by Python before the call; the fused tick's own).
# RD_CP_ST: the pose's own sample time (the robot's clock, s; NaN: none), for differences.
RD_CP_T, RD_CF_T, RD_ST_T, RD_CF_W, RD_PRE_W, RD_CP_ST, RD_SIZE = 0, 1, 2, 3, 9, 15, 16
RDI_CP_VALID, RDI_CF_VALID, RDI_CF_SAT, RDI_STATE, RDI_PRE_OK, RDI_EPOCH, RDI_SIZE = (
    0, 1, 2, 3, 4, 5, 6)
# Actions: the number of state commands, up to three (sim.CMD_*), and the servo command.
ACT_N, ACT_CMD, ACT_SERVO, ACT_SIZE = 0, 1, 4, 5
SERVO_NONE, SERVO_CF, SERVO_CV = 0, 1, 2
# Load compensation kinds (comp[0][0]).
COMP_NONE, COMP_LOAD, COMP_MODEL, COMP_PYTHON = 0, 1, 2, 3
# Fault injection (LI_INJECT bits): every enabled anatomy's distance, or direction, NaN.
INJECT_DISTANCE_NAN, INJECT_DIRECTION_NAN = 1, 2
# Loop events (calibration motion aborted): rows of (kind, reason, position in the safety
# ring, 0) and their time.
LEV_ABORT = 3
CM_CONDITIONS, CM_STATE, CM_ENABLED, CM_ROBOT, CM_STILL_PAUSED, CM_PAUSED, CM_UNUSABLE = (
    1, 2, 3, 4, 5, 6, 7)
# Speed estimator (float64): the last tip position (3), rotation (9), filtered v (3), ω (3).
SP_P, SP_R, SP_V, SP_W, SP_SIZE = 0, 3, 12, 15, 18
# Record ring, float64 columns, then per anatomy the distance (A) and direction (3A).
RF_T, RF_LATE_MS, RF_T_EE, RF_P_IMAGE, RF_F_HAND, RF_F_SDF, RF_F_C = 0, 1, 2, 18, 21, 24, 27
RF_POSE_AGE, RF_FORCE_AGE, RF_W_RAW, RF_W_COMP, RF_SPEED, RF_ANG_SPEED = 30, 31, 32, 38, 44, 45
RF_VS, RF_FS, RF_SS, RF_FAULT_T, RF_FIXED = 46, 47, 48, 49, 50
# Record ring, int64 columns, then per anatomy the far flag (A), then the removed counts (A+1).
RI_TICK, RI_ROBOT, RI_SAFETY, RI_HOLD, RI_CONDS, RI_FAULT, RI_SERIAL = 0, 1, 2, 3, 4, 5, 6
RI_NEAREST, RI_DRILL_ON, RI_REMOVED, RI_ENABLE, RI_ESTOP, RI_PARAMS = 7, 8, 9, 10, 11, 12
RI_CLAMPED, RI_OVERRUNS, RI_CM, RI_FIXED = 13, 14, 15, 16
# Why run_ticks returned.
RET_COUNT, RET_EVENT, RET_REFILL, RET_WAITER, RET_WAKE, RET_LIMIT = 0, 1, 2, 3, 4, 5

_S_ENABLED, _S_PAUSED = rsim.S_ENABLED, rsim.S_PAUSED
_S_DISABLED, _S_FAULT = rsim.S_DISABLED, rsim.S_FAULT
_SAFE_IDLE, _SAFE_ACTIVE = 0, 1


class TickArrays:
    """The loop's own arrays for ``A`` anatomies and a record ring of ``ring`` ticks.

    ``L`` is the tuple :func:`core_tick` takes; the names (``lf``, ``li``, …) are the same
    arrays for Python. ``shared`` is the one other threads touch (the operator's flags,
    wake-up, the published record count).
    """

    def __init__(self, A: int, ring: int) -> None:
        self.lf = np.zeros(LF_SIZE)
        self.li = np.zeros(LI_SIZE, np.int64)
        self.T_image_robot = np.eye(4)
        self.p_ee_tip = np.zeros(3)
        self.G = np.zeros(6)
        self.tau0 = np.zeros(A)
        self.tauf = np.zeros(A)
        self.lam = np.ones(A)
        self.enabled = np.ones(A, np.int64)
        self.dist = np.full(A, np.nan)
        self.dirs_image = np.full((A, 3), np.nan)
        self.dirs_robot = np.zeros((A, 3))
        self.far = np.zeros(A, np.bool_)
        self.f_hand = np.zeros(3)
        self.f_sdf = np.zeros(3)
        self.f_c = np.zeros(3)
        self.cmd = np.zeros(6)
        self.w = np.zeros(6)
        self.p_image = np.zeros(3)
        self.w_comp = np.full(6, np.nan)
        self.w_ee = np.zeros(6)
        self.rd_T = np.full((4, 4), np.nan)
        self.rd = np.zeros(RD_SIZE)
        self.rdi = np.zeros(RDI_SIZE, np.int64)
        self.spd = np.zeros(SP_SIZE)
        self.act = np.zeros(ACT_SIZE, np.int64)
        self.lev_i = np.zeros((16, 4), np.int64)
        self.lev_f = np.zeros(16)
        self.shared = np.zeros(SH_SIZE, np.int64)
        self.shared[SH_LIMIT] = np.iinfo(np.int64).max
        self.rec_f = np.full((ring, RF_FIXED + 4 * A), np.nan)
        self.rec_i = np.zeros((ring, RI_FIXED + 2 * A + 1), np.int64)
        self.lf[LF_RESUME_UNTIL] = -math.inf
        self.lf[LF_SPEED_S] = 1.0
        self.li[LI_TRACKER_OK] = 1
        self.li[LI_DIST_BAD] = -1
        self.li[LI_COMP_LAST_OK] = 1
        self.li[LI_HOLD] = 1
        self.L = (self.lf, self.li, self.T_image_robot, self.p_ee_tip, self.G, self.tau0,
                  self.tauf, self.lam, self.enabled, self.dist, self.dirs_image,
                  self.dirs_robot, self.far, self.f_hand, self.f_sdf, self.f_c, self.cmd,
                  self.w, self.p_image, self.w_comp, self.w_ee, self.rd_T, self.rd, self.rdi,
                  self.spd, self.act, self.lev_i, self.lev_f, self.shared)
        self.ring = (self.rec_f, self.rec_i)


# ----------------------------------------------------------------------------- helpers


@njit(cache=True, nogil=True)
def _finite_pose(T):
    for i in range(4):
        for j in range(4):
            if not math.isfinite(T[i, j]):
                return False
    return True


@njit(cache=True, nogil=True)
def exact_below_mm(tauf):
    """The distance (mm, from the burr surface) below which this tick's query must give the
    exact field: the largest τf in force, since no anatomy's force acts at or beyond its own τf
    (docs/distance-fields.md, "Query"). Beyond it (+ the burr radius + the coarse level's
    bound) the query answers from the coarse level alone, as cheap as it gets. A τf that is
    not a number gives +inf: the exact field everywhere, never less."""
    s = 0.0
    for a in range(tauf.shape[0]):
        t = tauf[a]
        if not (t == t):
            return math.inf
        s = max(s, t)
    return s


@njit(cache=True, nogil=True)
def _fill(a, v):
    for i in range(a.shape[0]):
        a[i] = v


@njit(cache=True, nogil=True)
def _fill2(a, v):
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            a[i, j] = v


@njit(cache=True, nogil=True)
def _rotate(R, x, out):
    """``out = R[:3, :3] @ x[:3]`` rounded as numpy's ``@`` (``gemv3``)."""
    for i in range(3):
        out[i] = gemv3(R[i, 0], R[i, 1], R[i, 2], x[0], x[1], x[2])


@njit(cache=True, nogil=True)
def _compensate(kind, T, w_raw, comp, out):
    """The hand wrench from the raw one (ee frame): ``out``; False where the model refuses
    (NaN out), as the hook would answer. ``comp``: (kind, load, bias, zero3, P, C,
    scratch)."""
    _, load, bias, zero3, P, C, scratch = comp
    if kind == COMP_NONE:
        for a in range(6):
            out[a] = w_raw[a]
    elif kind == COMP_LOAD:
        rsim.load_wrench_ee(T, load, zero3, out)
        for a in range(6):
            out[a] = w_raw[a] - out[a] - bias[a]
    elif kind == COMP_MODEL:
        return _compensate_kernel(T, w_raw, P, C, scratch, out) == 0
    return True


@njit(cache=True, nogil=True)
def _measure_speed(L, T, ok, t, st, epoch):
    """The tip's speed from the measured pose ``T`` (robot frame) that arrived at ``t``: a
    first-order low-pass (time constant ``LF_SPEED_TAU``) of the finite differences between
    pose samples, linear (mm/s) and angular (rad/s) into ``LF_MEAS_V/W``; NaN while the
    pose is unusable (``ok`` False). A new ``epoch`` (the backend's announced pose jump:
    the simulator's teleport) starts the estimate anew, at rest.

    ``st`` is the sample's own time (the robot's clock, s; NaN where the backend has none).
    A difference spans the longer of the two intervals, arrival and sample: poses that a
    stalled link delivers in a burst (arrivals microseconds apart, samples a robot period
    apart) would otherwise each read as a leap and add up to a false overspeed; a robot's
    stamps that bunch or go backwards fall back on the arrivals. Never shorter than the
    arrivals' interval, so never a higher speed than the arrivals alone would give."""
    lf, li, p_ee_tip, spd = L[0], L[1], L[3], L[24]
    if epoch != li[LI_SPD_EPOCH]:
        li[LI_SPD_EPOCH] = epoch
        li[LI_SPD_HAVE] = 0
        for k in range(SP_V, SP_SIZE):
            spd[k] = 0.0
    if not ok:
        lf[LF_MEAS_V] = math.nan
        lf[LF_MEAS_W] = math.nan
        return
    p0 = gemv3(T[0, 0], T[0, 1], T[0, 2], p_ee_tip[0], p_ee_tip[1], p_ee_tip[2]) + T[0, 3]
    p1 = gemv3(T[1, 0], T[1, 1], T[1, 2], p_ee_tip[0], p_ee_tip[1], p_ee_tip[2]) + T[1, 3]
    p2 = gemv3(T[2, 0], T[2, 1], T[2, 2], p_ee_tip[0], p_ee_tip[1], p_ee_tip[2]) + T[2, 3]
    if li[LI_SPD_HAVE] and t > lf[LF_SPD_T]:
        dt = t - lf[LF_SPD_T]
        dts = st - lf[LF_SPD_ST]  # (NaN when either sample has no time of its own)
        if dts > dt:
            dt = dts
        alpha = dt / (lf[LF_SPEED_TAU] + dt)
        v0 = (p0 - spd[SP_P]) / dt
        v1 = (p1 - spd[SP_P + 1]) / dt
        v2 = (p2 - spd[SP_P + 2]) / dt
        # Rotation since the last sample, R_prev^T R: its axis (robot frame) and angle.
        r = SP_R
        s00 = spd[r] * T[0, 0] + spd[r + 3] * T[1, 0] + spd[r + 6] * T[2, 0]
        s11 = spd[r + 1] * T[0, 1] + spd[r + 4] * T[1, 1] + spd[r + 7] * T[2, 1]
        s22 = spd[r + 2] * T[0, 2] + spd[r + 5] * T[1, 2] + spd[r + 8] * T[2, 2]
        s21 = spd[r + 2] * T[0, 1] + spd[r + 5] * T[1, 1] + spd[r + 8] * T[2, 1]
        s12 = spd[r + 1] * T[0, 2] + spd[r + 4] * T[1, 2] + spd[r + 7] * T[2, 2]
        s02 = spd[r] * T[0, 2] + spd[r + 3] * T[1, 2] + spd[r + 6] * T[2, 2]
        s20 = spd[r + 2] * T[0, 0] + spd[r + 5] * T[1, 0] + spd[r + 8] * T[2, 0]
        s10 = spd[r + 1] * T[0, 0] + spd[r + 4] * T[1, 0] + spd[r + 7] * T[2, 0]
        s01 = spd[r] * T[0, 1] + spd[r + 3] * T[1, 1] + spd[r + 6] * T[2, 1]
        ax = 0.5 * (s21 - s12)
        ay = 0.5 * (s02 - s20)
        az = 0.5 * (s10 - s01)
        sn = math.sqrt(ax * ax + ay * ay + az * az)
        angle = math.atan2(sn, 0.5 * (s00 + s11 + s22 - 1.0))
        k = angle / (sn * dt) if sn > 0.0 else 1.0 / dt
        # The axis in the previous frame's axes, to robot axes: R_prev a.
        w0 = k * (spd[r] * ax + spd[r + 1] * ay + spd[r + 2] * az)
        w1 = k * (spd[r + 3] * ax + spd[r + 4] * ay + spd[r + 5] * az)
        w2 = k * (spd[r + 6] * ax + spd[r + 7] * ay + spd[r + 8] * az)
        spd[SP_V] += alpha * (v0 - spd[SP_V])
        spd[SP_V + 1] += alpha * (v1 - spd[SP_V + 1])
        spd[SP_V + 2] += alpha * (v2 - spd[SP_V + 2])
        spd[SP_W] += alpha * (w0 - spd[SP_W])
        spd[SP_W + 1] += alpha * (w1 - spd[SP_W + 1])
        spd[SP_W + 2] += alpha * (w2 - spd[SP_W + 2])
    if not li[LI_SPD_HAVE] or t > lf[LF_SPD_T]:
        spd[SP_P] = p0
        spd[SP_P + 1] = p1
        spd[SP_P + 2] = p2
        for i in range(3):
            for j in range(3):
                spd[SP_R + 3 * i + j] = T[i, j]
        lf[LF_SPD_T] = t
        lf[LF_SPD_ST] = st
        li[LI_SPD_HAVE] = 1
    lf[LF_MEAS_V] = math.sqrt(dot3(spd[SP_V], spd[SP_V + 1], spd[SP_V + 2],
                                   spd[SP_V], spd[SP_V + 1], spd[SP_V + 2]))
    lf[LF_MEAS_W] = math.sqrt(dot3(spd[SP_W], spd[SP_W + 1], spd[SP_W + 2],
                                   spd[SP_W], spd[SP_W + 1], spd[SP_W + 2]))


@njit(cache=True, nogil=True)
def _speed_scale(L, c):
    """The factor the motion is scaled by this tick for the measured tip speed: regulated,
    not a clamp (the speed measured is already the scaled motion's). ``s ← min(1, s ·
    r^β)`` with ``r = soft / measured`` (linear and angular, the smaller) and ``β = dt /
    SPEED_SCALE_S``: at the soft limit ``r = 1`` holds ``s``; above it ``s`` falls, below
    it ``s`` climbs back to 1, with the time constant ``SPEED_SCALE_S`` (well inside the
    speed filter's loop: no overshoot). Unknown speed (NaN) changes nothing."""
    lf = L[0]
    v = lf[LF_MEAS_V]
    w = lf[LF_MEAS_W]
    s = lf[LF_SPEED_S]
    if not (math.isfinite(v) and math.isfinite(w)):
        return s
    r = math.inf
    if v > 0.0:
        r = c[sfy.C_VSOFT] / v
    if w > 0.0:
        r = min(r, c[sfy.C_WSOFT] / w)
    if r >= 1.0 and s >= 1.0:
        return 1.0
    s = min(1.0, s * r ** lf[LF_SPEED_BETA])
    lf[LF_SPEED_S] = s
    return s


@njit(cache=True, nogil=True)
def _act(act, cmd):
    n = act[ACT_N]
    act[ACT_CMD + n] = cmd
    act[ACT_N] = n + 1


@njit(cache=True, nogil=True)
def _loop_event(L, saf, kind, reason):
    lf, li, lev_i, lev_f = L[0], L[1], L[26], L[27]
    n = li[LI_LEV]
    if n < lev_i.shape[0]:
        lev_i[n, 0] = kind
        lev_i[n, 1] = reason
        lev_i[n, 2] = saf[1][sfy.ST_EVENTS]
        lev_f[n] = lf[LF_NOW]
        li[LI_LEV] = n + 1


@njit(cache=True, nogil=True)
def _calibration_motion_problem(L, saf, state, usable, enable):
    """Why calibration motion must stop this tick (a ``CM_*`` code; 0: nothing)."""
    lf, li = L[0], L[1]
    st = saf[1]
    if st[sfy.ST_CONDS]:
        return CM_CONDITIONS
    if st[sfy.ST_STATE] != _SAFE_IDLE:
        return CM_STATE
    if enable:
        return CM_ENABLED
    if state == _S_DISABLED or state == _S_FAULT:
        return CM_ROBOT
    if state == _S_PAUSED and not li[LI_PAUSED_BY_LOOP]:
        if lf[LF_NOW] <= lf[LF_RESUME_UNTIL]:
            return 0  # our resume is on its way
        if lf[LF_RESUME_UNTIL] > -math.inf:
            return CM_STILL_PAUSED
        return CM_PAUSED
    if not usable:
        return CM_UNUSABLE
    return 0


# ----------------------------------------------------------------------------- the core


@njit(cache=True, nogil=True)
def core_tick(L, comp, sdf, drill, met, saf, ring):
    """One tick from the readings in ``L`` (see the module docstring); returns the number
    of events it appended (safety and loop events). The actions are in ``act``."""
    (lf, li, Ti, p_ee_tip, G, tau0, tauf, lam, enabled, dist, dirs_image, dirs_robot, far,
     f_hand, f_sdf, f_c, cmd, w, p_image, w_comp, w_ee, T, rd, rdi, spd, act, lev_i, lev_f,
     shared) = L
    c, st, sf, x, xi, det, ev_i, ev_f = saf
    rec_f, rec_i = ring
    now = lf[LF_NOW]
    act[ACT_N] = 0
    act[ACT_SERVO] = SERVO_NONE
    events0 = st[sfy.ST_EVENTS]
    lev0 = li[LI_LEV]
    cm = li[LI_CM] != 0  # (entered and left between ticks, by ControlLoop)
    state = rdi[RDI_STATE]
    cp_ok = rdi[RDI_CP_VALID] != 0 and rd[RD_CP_T] > 0.0 and _finite_pose(T)
    cf_w = rd[RD_CF_W:RD_CF_W + 6]
    cf_ok = (rdi[RDI_CF_VALID] != 0 and rdi[RDI_CF_SAT] == 0 and rd[RD_CF_T] > 0.0
             and all_finite(cf_w, 6))
    usable = cp_ok and cf_ok
    nearest = -1
    compensated_ok = True
    _fill(w_comp, math.nan)
    if usable and cm:
        for a in range(6):  # (calibration motion: no hand force is used)
            w_ee[a] = cf_w[a]
            w_comp[a] = cf_w[a]
    elif usable:
        kind = comp[0][0]
        if kind == COMP_PYTHON:
            for a in range(6):
                w_ee[a] = rd[RD_PRE_W + a]
            ok = rdi[RDI_PRE_OK] != 0
        else:
            ok = _compensate(kind, T, cf_w, comp, w_ee)
            if kind == COMP_MODEL:
                li[LI_COMP_LAST_OK] = 1 if ok else 0
                if not ok:
                    li[LI_COMP_OUT] += 1
        for a in range(6):
            w_comp[a] = w_ee[a]
        # A model that refuses answers NaN: the hand force is unknown — an invalid force
        # sample, never a guess.
        if not ok or not all_finite(w_ee, 6):
            compensated_ok = False
            usable = False
    located = usable and li[LI_GEOMETRY] != 0
    if located and not li[LI_TRACKER_OK]:
        located = False
    li[LI_DIST_BAD] = -1
    if usable and not located:
        # No calibration yet (or no reference marker): no burr position, no distance.
        _rotate(T, w_ee, f_hand)
        _fill(f_c, 0.0)
        _fill(f_sdf, math.nan)
        _fill(dist, math.nan)
        _fill2(dirs_image, math.nan)
        _fill(p_image, math.nan)
    elif located:
        _rotate(T, w_ee, f_hand)
        for i in range(3):
            pr = gemv3(T[i, 0], T[i, 1], T[i, 2], p_ee_tip[0], p_ee_tip[1], p_ee_tip[2])
            w[i] = pr + T[i, 3]  # p_robot_tip (w: scratch)
        for i in range(3):
            p_image[i] = gemv3(Ti[i, 0], Ti[i, 1], Ti[i, 2], w[0], w[1], w[2]) + Ti[i, 3]
        nearest = query_point(p_image, lf[LF_BURR], *sdf, dist, dirs_image, far,
                              exact_below_mm(tauf))
        A = dist.shape[0]
        inject = li[LI_INJECT]
        for a in range(A):
            if enabled[a]:
                if inject & INJECT_DISTANCE_NAN:
                    dist[a] = math.nan
                if inject & INJECT_DIRECTION_NAN:
                    for j in range(3):
                        dirs_image[a, j] = math.nan
                if li[LI_DIST_BAD] < 0:
                    if not math.isfinite(dist[a]):
                        li[LI_DIST_BAD] = a
                        li[LI_DIST_WHAT] = 1
                    elif not (math.isfinite(dirs_image[a, 0]) and math.isfinite(dirs_image[a, 1])
                              and math.isfinite(dirs_image[a, 2])):
                        li[LI_DIST_BAD] = a
                        li[LI_DIST_WHAT] = 2
        # Directions to the robot frame: dirs_image @ R_robot_image.T = dirs_image @ R_ir.
        for a in range(A):
            for i in range(3):
                if A == 1:
                    dirs_robot[a, i] = gemv3(Ti[0, i], Ti[1, i], Ti[2, i], dirs_image[a, 0],
                                             dirs_image[a, 1], dirs_image[a, 2])
                else:
                    dirs_robot[a, i] = gemm3(dirs_image[a, 0], dirs_image[a, 1],
                                             dirs_image[a, 2], Ti[0, i], Ti[1, i], Ti[2, i])
        vf_force_into(f_hand, dist, dirs_robot, tau0, tauf, lam, li[LI_MODE], f_sdf, f_c)
        if not li[LI_VF_ON]:
            _fill(f_c, 0.0)
    else:
        # Nothing this tick can be trusted: mark it (NaN), never show stale values.
        _fill(f_c, 0.0)
        _fill(f_hand, math.nan)
        _fill(f_sdf, math.nan)
        _fill(dist, math.nan)
        _fill2(dirs_image, math.nan)

    # The command before the safety check (which sees its magnitudes).
    velocity = li[LI_COMMAND] == 1
    if not usable:
        _fill(cmd, 0.0)
    elif not velocity:
        for a in range(3):
            cmd[a] = f_c[a]
            cmd[3 + a] = 0.0
    else:
        for a in range(3):
            w[a] = f_hand[a] + f_c[a]
            w[3 + a] = 0.0
        for a in range(6):
            cmd[a] = G[a] * w[a]
        v = math.sqrt(dot3(cmd[0], cmd[1], cmd[2], cmd[0], cmd[1], cmd[2]))
        om = math.sqrt(dot3(cmd[3], cmd[4], cmd[5], cmd[3], cmd[4], cmd[5]))
        scale = 1.0
        if v > lf[LF_MAXV]:
            scale = lf[LF_MAXV] / v
        if om > lf[LF_MAXW]:
            scale = min(scale, lf[LF_MAXW] / om)
        for a in range(6):
            cmd[a] = cmd[a] * scale
    if velocity:
        lf[LF_CMD_V] = math.sqrt(dot3(cmd[0], cmd[1], cmd[2], cmd[0], cmd[1], cmd[2]))
        lf[LF_CMD_W] = math.sqrt(dot3(cmd[3], cmd[4], cmd[5], cmd[3], cmd[4], cmd[5]))
    _measure_speed(L, T, cp_ok, rd[RD_CP_T], rd[RD_CP_ST], rdi[RDI_EPOCH])

    # The safety step with this tick's inputs.
    enable = load_acquire(shared, SH_ENABLE) != 0
    estop = load_acquire(shared, SH_ESTOP) != 0
    ack = exchange(shared, SH_ACK, 0) != 0
    present = rd[RD_CF_T] > 0.0
    xi[sfy.SI_ENABLE] = enable
    xi[sfy.SI_ESTOP] = estop
    xi[sfy.SI_FORCE_PRESENT] = present
    at_range = False
    for a in range(3):
        if abs(cf_w[a]) >= lf[LF_FSAT] or abs(cf_w[3 + a]) >= lf[LF_MSAT]:
            at_range = True
    # A driver's saturation flag without values at the range makes the sample invalid.
    xi[sfy.SI_FORCE_VALID] = (rdi[RDI_CF_VALID] != 0 and (rdi[RDI_CF_SAT] == 0 or at_range)
                              and compensated_ok)
    xi[sfy.SI_FORCE_COUNT] = 6
    for a in range(6):
        x[sfy.SX_FORCE + a] = cf_w[a]
    x[sfy.SX_FORCE_AGE] = rd[RD_ST_T] - rd[RD_CF_T]
    xi[sfy.SI_POSE_VALID] = cp_ok
    x[sfy.SX_POSE_AGE] = rd[RD_ST_T] - rd[RD_CP_T]
    x[sfy.SX_LATE] = lf[LF_LATE]
    xi[sfy.SI_MISSED] = li[LI_MISSED]
    x[sfy.SX_CMD_V] = lf[LF_CMD_V]
    x[sfy.SX_CMD_W] = lf[LF_CMD_W]
    x[sfy.SX_CMD_F] = math.sqrt(dot3(f_c[0], f_c[1], f_c[2], f_c[0], f_c[1], f_c[2]))
    xi[sfy.SI_ACK] = ack
    xi[sfy.SI_TRACKER_OK] = li[LI_TRACKER_OK]
    xi[sfy.SI_DISTANCE_OK] = li[LI_DIST_BAD] < 0
    if cm:  # the wizard's planned sweeps turn the wrist faster than a hand guides the tip
        x[sfy.SX_MEAS_V] = math.nan
        x[sfy.SX_MEAS_W] = math.nan
    else:
        x[sfy.SX_MEAS_V] = lf[LF_MEAS_V]
        x[sfy.SX_MEAS_W] = lf[LF_MEAS_W]
    safe_hold = sfy.safety_step(c, st, sf, x, xi, det, ev_i, ev_f, now)

    if cm:
        why = _calibration_motion_problem(L, saf, state, usable, enable)
        if why:
            # Stop the sweep now: leave the mode, pause the robot (cancels its move).
            li[LI_CM] = 0
            cm = False
            lf[LF_RESUME_UNTIL] = -math.inf
            if state == _S_ENABLED:
                _act(act, rsim.CMD_PAUSE)
                li[LI_PAUSED_BY_LOOP] = 1
            _loop_event(L, saf, LEV_ABORT, why)
    if cm:
        # The wizard's move_jp moves the robot: no command, no pause, no fixture.
        if state == _S_PAUSED and li[LI_PAUSED_BY_LOOP]:
            _act(act, rsim.CMD_RESUME)
            li[LI_PAUSED_BY_LOOP] = 0
            lf[LF_RESUME_UNTIL] = now + lf[LF_GRACE]
        elif state != _S_PAUSED:
            lf[LF_RESUME_UNTIL] = -math.inf
        hold = True
    else:
        # On hold pause the robot itself (on the compliance path a zero wrench is not zero
        # motion); resume only what this loop paused, once the safety layer is active.
        if safe_hold and state == _S_ENABLED:
            _act(act, rsim.CMD_PAUSE)
            li[LI_PAUSED_BY_LOOP] = 1
        elif not safe_hold and state == _S_PAUSED and li[LI_PAUSED_BY_LOOP]:
            _act(act, rsim.CMD_RESUME)
            li[LI_PAUSED_BY_LOOP] = 0
        # Also hold whenever this tick could not compute the fixture (belt and braces).
        hold = (safe_hold or not usable or not li[LI_TRACKER_OK] or state != _S_ENABLED)
        if hold:
            _fill(cmd, 0.0)
        else:
            ss = _speed_scale(L, c)
            if not velocity:
                for a in range(6):
                    cmd[a] *= sf[sfy.SF_FS]
                if ss < 1.0:
                    # The measured tip speed above the soft limit: scale the motion,
                    # G (F_H + F_C), by sending F_C' = s (F_H + F_C) − F_H (the robot adds
                    # F_H itself).
                    for a in range(3):
                        cmd[a] = ss * (f_hand[a] + cmd[a]) - f_hand[a]
            else:
                s = min(sf[sfy.SF_VS], ss)
                for a in range(6):
                    cmd[a] *= s
        act[ACT_SERVO] = SERVO_CV if velocity else SERVO_CF
    if hold:
        lf[LF_SPEED_S] = 1.0  # a new enable starts unscaled
    li[LI_HOLD] = 1 if hold else 0

    drilled = False
    if li[LI_HAS_DRILL] and li[LI_DRILL_ON] and located:
        (state_g, crit, dirty, marks, geom, last, counts, totals, bbox, scratch) = drill
        if not li[LI_INCREMENTAL]:
            last[4] = 0.0
        _remove_sphere_kernel(state_g, crit, dirty, marks, geom, p_image[0], p_image[1],
                              p_image[2], lf[LF_BURR], last, counts, totals, bbox,
                              li[LI_CHUNK_SHIFT], scratch)
        drilled = True
        if li[LI_HAS_METRICS]:
            accumulate(lf[LF_DT], dist, counts, lf[LF_VOXEL], met[0], met[1], met[2],
                       met[3], met[4], met[5], met[6], met[7])
    elif li[LI_HAS_METRICS] and located:
        accumulate(lf[LF_DT], dist, met[8], 0.0, met[0], met[1], met[2], met[3], met[4],
                   met[5], met[6], met[7])

    # The record of this tick.
    k = li[LI_TICK] + 1
    li[LI_TICK] = k
    slot = (k - 1) % rec_f.shape[0]
    rf = rec_f[slot]
    ri = rec_i[slot]
    rf[RF_T] = now
    rf[RF_LATE_MS] = lf[LF_LATE] * 1e3
    for i in range(4):
        for j in range(4):
            rf[RF_T_EE + 4 * i + j] = T[i, j]
    for a in range(3):
        rf[RF_P_IMAGE + a] = p_image[a]
        rf[RF_F_HAND + a] = f_hand[a]
        rf[RF_F_SDF + a] = f_sdf[a]
        rf[RF_F_C + a] = f_c[a]
    rf[RF_POSE_AGE] = (rd[RD_ST_T] - rd[RD_CP_T]) * 1e3 if cp_ok else math.nan
    rf[RF_FORCE_AGE] = (rd[RD_ST_T] - rd[RD_CF_T]) * 1e3 if cf_ok else math.nan
    for a in range(6):
        rf[RF_W_RAW + a] = cf_w[a] if present else math.nan
        rf[RF_W_COMP + a] = w_comp[a]
    rf[RF_SPEED] = lf[LF_MEAS_V]
    rf[RF_ANG_SPEED] = lf[LF_MEAS_W]
    rf[RF_VS] = sf[sfy.SF_VS]
    rf[RF_FS] = sf[sfy.SF_FS]
    rf[RF_SS] = sf[sfy.SF_SS]
    rf[RF_FAULT_T] = sf[sfy.SF_FAULT_T]
    A = dist.shape[0]
    for a in range(A):
        rf[RF_FIXED + a] = dist[a]
        for j in range(3):
            rf[RF_FIXED + A + 3 * a + j] = dirs_image[a, j]
        ri[RI_FIXED + a] = far[a]
    ri[RI_TICK] = k
    ri[RI_ROBOT] = state
    ri[RI_SAFETY] = st[sfy.ST_STATE]
    ri[RI_HOLD] = hold
    ri[RI_CONDS] = st[sfy.ST_CONDS]
    ri[RI_FAULT] = st[sfy.ST_FAULT]
    ri[RI_SERIAL] = st[sfy.ST_FAULT_SERIAL]
    ri[RI_NEAREST] = nearest
    ri[RI_DRILL_ON] = li[LI_DRILL_ON]
    ri[RI_REMOVED] = drilled
    ri[RI_ENABLE] = enable
    ri[RI_ESTOP] = estop
    ri[RI_PARAMS] = li[LI_PARAMS_ID]
    ri[RI_CLAMPED] = st[sfy.ST_CLAMPED]
    ri[RI_OVERRUNS] = st[sfy.ST_OVERRUNS]
    ri[RI_CM] = li[LI_CM]
    if drilled:
        counts = drill[6]
        for a in range(A + 1):
            ri[RI_FIXED + A + a] = counts[a]
    store_release(shared, SH_PUBLISHED, k)
    return (st[sfy.ST_EVENTS] - events0) + (li[LI_LEV] - lev0)


# ----------------------------------------------------------------------------- the simulator


@njit(cache=True, nogil=True)
def _read_sim(sim, L):
    """The simulator's readings into ``L``'s (``measured_cp/cf``, ``operating_state``)."""
    sf, si, T_ee, cf = sim[0], sim[1], sim[21], sim[26]
    T, rd, rdi = L[21], L[22], L[23]
    for i in range(4):
        for j in range(4):
            T[i, j] = T_ee[i, j]
    rd[RD_CP_T] = sf[rsim.SF_T]
    rd[RD_CP_ST] = sf[rsim.SF_T]  # (sampled as it is read)
    rdi[RDI_CP_VALID] = 1
    rd[RD_CF_T] = sf[rsim.SF_CF_T]
    for a in range(6):
        rd[RD_CF_W + a] = cf[a]
    rdi[RDI_CF_VALID] = si[rsim.SI_CF_VALID]
    rdi[RDI_CF_SAT] = si[rsim.SI_CF_SATURATED]
    si[rsim.SI_SEEN] = si[rsim.SI_SEQ]
    rd[RD_ST_T] = sf[rsim.SF_T]
    rdi[RDI_STATE] = si[rsim.SI_STATE]
    rdi[RDI_EPOCH] = si[rsim.SI_EPOCH]


@njit(cache=True, nogil=True)
def _apply_to_sim(sim, L):
    """The tick's actions on the simulator (what ``state_command`` and ``servo_cf/cv``
    do)."""
    si, f_c, twist = sim[1], sim[19], sim[20]
    act, cmd = L[25], L[16]
    for n in range(act[ACT_N]):
        rsim.sim_state_command(si, f_c, act[ACT_CMD + n])
    if act[ACT_SERVO] == SERVO_CF:
        rsim.sim_servo_cf(si, f_c, cmd)
    elif act[ACT_SERVO] == SERVO_CV:
        rsim.sim_servo_cv(si, twist, cmd)


@njit(cache=True, nogil=True)
def fused_tick(sim, L, comp, sdf, drill, met, saf, ring):
    """The simulator's step, its readings, :func:`core_tick`, the actions applied: one
    tick of the console on the simulated REMS. Returns :func:`core_tick`'s event count."""
    rsim.sim_advance(*sim, L[0][LF_DT])
    _read_sim(sim, L)
    n = core_tick(L, comp, sdf, drill, met, saf, ring)
    _apply_to_sim(sim, L)
    return n


@njit(cache=True, nogil=True)
def run_ticks(sim, L, comp, sdf, drill, met, saf, ring, timer, timed, n_max, fused):
    """Up to ``n_max`` ticks; ``fused``: the simulator's step in each (:func:`fused_tick`),
    else :func:`core_tick` alone on the readings Python wrote (a backend it reads and
    commands itself; ``n_max`` 1, ``sim`` any simulator's arrays, untouched). ``timed``:
    each tick at its deadline on ``timer`` (a :class:`~console.control.timing.LoopTimer`'s
    ``(tm, tk, late, time, count)``), else back to back with lateness 0. Returns ``(ticks
    run, why it returned: RET_*)``. One entry point for every way the loop ticks: one
    compilation (and one cache entry) for all."""
    lf, li, shared = L[0], L[1], L[28]
    si, noise = sim[1], sim[25]
    tk = timer[1]
    for n in range(n_max):
        if fused and rsim.noise_starved(si, noise):
            return n, RET_REFILL  # (Python draws it: the stream stays in order)
        if timed:
            k, late = timer_wait(timer[0], tk, timer[2], timer[3], timer[4])
            li[LI_MISSED] = max(0, k - tk[TK_LAST] - 1)
            tk[TK_LAST] = k
            lf[LF_LATE] = late
        if li[LI_CLOCK]:
            lf[LF_NOW] = monotonic_s()  # the loop's clock is time.monotonic
        if fused:
            events = fused_tick(sim, L, comp, sdf, drill, met, saf, ring)
        else:
            events = core_tick(L, comp, sdf, drill, met, saf, ring)
        if events:
            return n + 1, RET_EVENT
        if fused and rsim.waiters(si) > 0:
            return n + 1, RET_WAITER
        if load_acquire(shared, SH_WAKE) != 0:
            return n + 1, RET_WAKE
        if li[LI_TICK] >= load_acquire(shared, SH_LIMIT):
            return n + 1, RET_LIMIT
    return n_max, RET_COUNT
