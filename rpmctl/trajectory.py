"""Motion along paths: geometry (lines, arcs, circles, polylines) times a 1-D profile of
the path parameter (trapezoidal, or jerk-limited with ruckig), planned whole before
motion and sampled with ``plan.sample(t)``.

A :class:`Plan` is a sequence of phases: the approach from the measured pose to the
path's start, a settle, the path (``repeats`` times; open paths go back and forth), and
a final settle.  Calibration plans stop at each sample point and carry sampling windows.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import NamedTuple, Optional, Sequence

import numpy as np
import ruckig

from .config import CirclePath, GridPath, LimitsModel, LinePath, PolylinePath, Trajectory
from .errors import PlanningError


# =================================================================== geometry
class Segment:
    length: float

    def at(self, s: float):
        """(point, unit tangent, d2p/ds2) at arc length s."""
        raise NotImplementedError


@dataclass(frozen=True)
class Line(Segment):
    a: tuple[float, float]
    b: tuple[float, float]

    @property
    def length(self) -> float:
        return math.hypot(self.b[0] - self.a[0], self.b[1] - self.a[1])

    def at(self, s):
        L = self.length
        ux, uy = ((self.b[0] - self.a[0]) / L, (self.b[1] - self.a[1]) / L) if L > 0 else (1.0, 0.0)
        return (self.a[0] + ux * s, self.a[1] + uy * s), (ux, uy), (0.0, 0.0)


@dataclass(frozen=True)
class Arc(Segment):
    center: tuple[float, float]
    radius: float
    start: float  # rad
    sweep: float  # rad, ccw positive

    @property
    def length(self) -> float:
        return abs(self.sweep) * self.radius

    def at(self, s):
        sgn = 1.0 if self.sweep >= 0 else -1.0
        phi = self.start + sgn * s / self.radius
        c, sn = math.cos(phi), math.sin(phi)
        p = (self.center[0] + self.radius * c, self.center[1] + self.radius * sn)
        t = (-sgn * sn, sgn * c)
        k = (-c / self.radius, -sn / self.radius)
        return p, t, k


def segments_of(path) -> list[Segment]:
    if isinstance(path, LinePath):
        return [Line(tuple(path.start_m), tuple(path.end_m))]
    if isinstance(path, PolylinePath):  # a point repeated at once is one point (polyline_indices)
        pts = [tuple(p) for p in path.points_m]
        idx = polyline_indices(path)
        return [Line(pts[a], pts[b]) for a, b in zip(idx[:-1], idx[1:])]
    if isinstance(path, CirclePath):
        return [Arc(tuple(path.center_m), path.radius_m, math.radians(path.start_angle_deg), math.radians(path.sweep_deg))]
    raise TypeError(f"unknown path {type(path).__name__}")


def polyline_indices(path: PolylinePath) -> list[int]:
    """The ``points_m`` index of each point the segments of :func:`segments_of` run through
    (a point repeated in the file is one point of the path: its first index)."""
    pts = [tuple(p) for p in path.points_m]
    return [0] + [j + 1 for j in range(len(pts) - 1) if pts[j] != pts[j + 1]]


def reverse(seg: Segment) -> Segment:
    if isinstance(seg, Line):
        return Line(seg.b, seg.a)
    if isinstance(seg, Arc):
        return Arc(seg.center, seg.radius, seg.start + seg.sweep, -seg.sweep)
    raise TypeError(type(seg).__name__)


# =================================================================== 1-D profiles
class Profile1D:
    duration: float

    def sample(self, t: float) -> tuple[float, float, float]:
        """(s, sdot, sddot) at time t from the profile's start."""
        raise NotImplementedError

    def key_times(self) -> list[float]:
        """Times (from the profile's start) at which its speed and acceleration take their
        extremes: the ends and middles of its phases.  The plan check samples these besides
        its grid, so a ramp shorter than the grid's step is not stepped over."""
        return [0.5 * self.duration]


class Trapezoid(Profile1D):
    """Rest-to-rest trapezoidal velocity (triangular when too short to cruise)."""

    def __init__(self, length: float, vmax: float, amax: float):
        if length < 0 or vmax <= 0 or amax <= 0:
            raise ValueError(f"trapezoid needs length >= 0, vmax > 0, amax > 0 (got {length}, {vmax}, {amax})")
        self.length, self.amax = length, amax
        if length * amax < vmax * vmax:  # triangular
            self.vpeak = math.sqrt(length * amax)
            self.ta = self.vpeak / amax
            self.tc = 0.0
        else:
            self.vpeak = vmax
            self.ta = vmax / amax
            self.tc = (length - vmax * vmax / amax) / vmax
        self.duration = 2 * self.ta + self.tc

    def key_times(self) -> list[float]:
        ta, tc, T = self.ta, self.tc, self.duration
        return [0.5 * ta, ta, ta + 0.5 * tc, ta + tc, T - 0.5 * ta]

    def sample(self, t):
        a, ta, tc, v = self.amax, self.ta, self.tc, self.vpeak
        if t <= 0:
            return 0.0, 0.0, 0.0
        if t < ta:
            return 0.5 * a * t * t, a * t, a
        if t < ta + tc:
            return 0.5 * a * ta * ta + v * (t - ta), v, 0.0
        if t < self.duration:
            r = self.duration - t
            return self.length - 0.5 * a * r * r, a * r, -a
        return self.length, 0.0, 0.0


class RuckigProfile(Profile1D):
    """Rest-to-rest jerk-limited profile: ruckig's calculate() once, at_time() per cycle."""

    def __init__(self, length: float, vmax: float, amax: float, jmax: float):
        self.length = length
        otg = ruckig.Ruckig(1)
        inp = ruckig.InputParameter(1)
        inp.current_position = [0.0]
        inp.current_velocity = [0.0]
        inp.current_acceleration = [0.0]
        inp.target_position = [float(length)]
        inp.target_velocity = [0.0]
        inp.target_acceleration = [0.0]
        inp.max_velocity = [float(vmax)]
        inp.max_acceleration = [float(amax)]
        inp.max_jerk = [float(jmax)]
        self._traj = ruckig.Trajectory(1)
        try:
            result = otg.calculate(inp, self._traj)
        except RuntimeError as err:
            raise PlanningError(f"ruckig rejected the profile: {str(err).strip()}", "motion") from err
        if result not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise PlanningError(f"ruckig could not plan a {length:.4f} m move: {result}", "motion")
        self.duration = float(self._traj.duration)

    def key_times(self) -> list[float]:
        prof = self._traj.profiles[0][0]  # the one DoF's section: a brake (none from rest), then 7 phases
        ends = [float(prof.brake.duration)]
        for dt in prof.t:
            ends.append(ends[-1] + float(dt))
        mids = [0.5 * (a + b) for a, b in zip(ends, ends[1:])]
        return sorted(t for t in ends + mids if 0.0 < t < self.duration)

    def sample(self, t):
        if t <= 0:
            return 0.0, 0.0, 0.0
        if t >= self.duration:
            return self.length, 0.0, 0.0
        p, v, a = self._traj.at_time(t)
        return p[0], v[0], a[0]


def make_profile(length: float, kind: str, vmax: float, amax: float, jmax: Optional[float]) -> Profile1D:
    if kind == "trapezoidal":
        return Trapezoid(length, vmax, amax)
    if kind == "ruckig":
        return RuckigProfile(length, vmax, amax, jmax if jmax is not None else 100.0 * amax)
    raise ValueError(f"profile kind {kind!r}; allowed: trapezoidal, ruckig")


# =================================================================== plans
class Reference(NamedTuple):  # one per cycle: a named tuple, not a frozen dataclass
    x: float
    y: float
    vx: float
    vy: float
    ax: float
    ay: float
    phase: int


@dataclass
class Phase:
    name: str
    t0: float
    duration: float
    segment: Optional[Segment]  # None: hold
    profile: Optional[Profile1D]
    hold: tuple[float, float] = (0.0, 0.0)

    @property
    def is_path(self) -> bool:
        """Part of the trajectory itself (tracking errors count), not the approach or a settle."""
        return self.name.startswith("path")


@dataclass(frozen=True)
class Window:
    """A sampling window of a calibration plan: average the encoders over [t0, t1)."""

    index: int
    t0: float
    t1: float
    target: tuple[float, float]


@dataclass
class Plan:
    phases: list[Phase] = field(default_factory=list)
    windows: list[Window] = field(default_factory=list)
    name: str = "plan"

    @property
    def duration(self) -> float:
        if not self.phases:
            return 0.0
        p = self.phases[-1]
        return p.t0 + p.duration

    @property
    def path_start(self) -> float:
        """Plan time at which the first path phase starts: path time = plan time - this (the
        approach and the first settle come before it, at negative path time)."""
        return next((p.t0 for p in self.phases if p.is_path), 0.0)

    @property
    def path_duration(self) -> float:
        """The time spent in path phases (where tracking errors count)."""
        return sum(p.duration for p in self.phases if p.is_path)

    @property
    def end(self) -> tuple[float, float]:
        r = self.sample(self.duration + 1.0)
        return r.x, r.y

    def _append(self, name, segment, profile, hold=(0.0, 0.0)) -> Phase:
        ph = Phase(name, self.duration, profile.duration if profile else 0.0, segment, profile, hold)
        self.phases.append(ph)
        self._starts = None
        return ph

    def move(self, name, segment: Segment, profile: Profile1D) -> None:
        if segment.length > 0:
            self._append(name, segment, profile)

    def dwell(self, name, point, seconds: float) -> Phase:
        ph = Phase(name, self.duration, max(0.0, seconds), None, None, (float(point[0]), float(point[1])))
        self.phases.append(ph)
        self._starts = None
        return ph

    def sample(self, t: float) -> Reference:
        starts = getattr(self, "_starts", None)
        if starts is None:
            starts = self._starts = [p.t0 for p in self.phases]
        i = max(0, bisect.bisect_right(starts, t) - 1)
        ph = self.phases[i]
        if ph.segment is None:
            return Reference(ph.hold[0], ph.hold[1], 0.0, 0.0, 0.0, 0.0, i)
        s, sd, sdd = ph.profile.sample(t - ph.t0)
        (px, py), (tx, ty), (kx, ky) = ph.segment.at(s)
        return Reference(px, py, tx * sd, ty * sd, tx * sdd + kx * sd * sd, ty * sdd + ky * sd * sd, i)

    def sample_array(self, dt: float, origin: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """t, position, velocity, acceleration sampled every dt from 0 to the end (for checks and
        plots), on a grid through ``origin`` (e.g. the path's start: then a point of the path is
        sampled at the same path time whatever the approach before it)."""
        k0 = int(math.floor(origin / dt + 1e-9))
        t0 = origin - k0 * dt  # the first grid time >= 0
        n = int(math.ceil((self.duration - t0) / dt + 1e-9)) + 1
        return self.sample_times(t0 + np.arange(n) * dt)

    def sample_times(self, times) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """t, position, velocity, acceleration at the given plan times."""
        t = np.asarray(times, float)
        n = t.size
        P = np.empty((n, 2))
        V = np.empty((n, 2))
        A = np.empty((n, 2))
        for k, tk in enumerate(t):
            r = self.sample(tk)
            P[k] = (r.x, r.y)
            V[k] = (r.vx, r.vy)
            A[k] = (r.ax, r.ay)
        return t, P, V, A


def approach_phase(plan: Plan, start, target, traj: Trajectory) -> None:
    seg = Line((float(start[0]), float(start[1])), (float(target[0]), float(target[1])))
    if seg.length > 1e-6:
        ap = traj.approach
        plan.move("approach", seg, Trapezoid(seg.length, ap.max_velocity_m_s, ap.max_acceleration_m_s2))
    plan.dwell("settle", target, traj.approach.settle_s)


def plan_trajectory(traj: Trajectory, start, geometry=None, limits: Optional[LimitsModel] = None) -> Plan:
    """The whole motion for ``rpmctl track``: approach, settle, path x repeats, settle.

    A ``grid`` path is computed from ``geometry`` and the workspace ``limits``."""
    if isinstance(traj.path, GridPath):
        if geometry is None or limits is None or traj.samples is None:
            raise PlanningError(f"{traj.source or traj.name}: a grid path needs the profile's geometry and a samples block", "samples")
        from .calibration.paths import grid_points

        pts = grid_points(geometry, tuple(v * 1e-3 for v in limits.workspace_x_mm),
                          tuple(v * 1e-3 for v in limits.workspace_y_mm), traj.samples.count,
                          traj.path.min_singularity_margin)
        if len(pts) < 12:
            raise PlanningError(f"{traj.source or traj.name}: only {len(pts)} grid points have a singularity margin "
                                f">= {traj.path.min_singularity_margin}", "path.min_singularity_margin")
        return plan_points(pts, traj, start, name=traj.name)
    segs = segments_of(traj.path)
    if not segs:
        raise PlanningError(f"{traj.source or traj.name}: path has zero length", "path")
    m = traj.motion
    plan = Plan(name=traj.name)
    first = segs[0].at(0.0)[0]
    approach_phase(plan, start, first, traj)
    closed = isinstance(traj.path, CirclePath) and abs(abs(traj.path.sweep_deg) % 360.0) < 1e-9
    if traj.samples is not None:
        return _sampled(plan, traj, segs)
    # each point's index in points_m, for the blend's errors
    labels = polyline_indices(traj.path) if isinstance(traj.path, PolylinePath) else None
    for r in range(traj.repeats):
        forward = closed or r % 2 == 0
        run = segs if forward else [reverse(s) for s in reversed(segs)]
        if m.stop_at_corners or len(run) == 1:
            for k, seg in enumerate(run):
                plan.move(f"path{r}.{k}", seg, make_profile(seg.length, m.kind, m.max_velocity_m_s, m.max_acceleration_m_s2, m.max_jerk_m_s3))
        else:  # blended corners (rpmctl.blend): one jerk-limited profile along the whole run
            from .blend import blend_polyline

            jerk = m.max_jerk_m_s3 or (limits.max_jerk_m_s3 if limits is not None else 100.0 * m.max_acceleration_m_s2)
            pts = [run[0].at(0.0)[0]] + [seg.at(seg.length)[0] for seg in run]
            bp = blend_polyline(pts, tolerance_m=m.blend_tolerance_mm * 1e-3, vmax=m.max_velocity_m_s,
                                amax=m.max_acceleration_m_s2, jmax=jerk, source=str(traj.source or traj.name),
                                labels=labels if forward or labels is None else labels[::-1])
            plan.move(f"path{r}.blended", bp.path, bp.profile)
    plan.dwell("final", plan.end, traj.settle_s)
    return plan


def _sampled(plan: Plan, traj: Trajectory, segs: list[Segment]) -> Plan:
    """Stop-and-settle sampling at ``samples.count`` points spread evenly along the path."""
    m, smp = traj.motion, traj.samples
    total = sum(s.length for s in segs)
    closed = isinstance(traj.path, CirclePath) and abs(abs(traj.path.sweep_deg) % 360.0) < 1e-9
    n = smp.count
    stations = np.linspace(0.0, total, n, endpoint=not closed) if not closed else np.arange(n) * total / n
    cum = np.concatenate([[0.0], np.cumsum([s.length for s in segs])])

    def point_at(s):
        k = min(int(np.searchsorted(cum, s, side="right") - 1), len(segs) - 1)
        return segs[k].at(s - cum[k])[0]

    def sub_segments(s0, s1):
        """The pieces of the path between arc lengths s0 < s1."""
        out = []
        for k, seg in enumerate(segs):
            a, b = max(s0, cum[k]), min(s1, cum[k + 1])
            if b - a > 1e-12:
                if isinstance(seg, Line):
                    out.append(Line(seg.at(a - cum[k])[0], seg.at(b - cum[k])[0]))
                else:
                    sgn = 1.0 if seg.sweep >= 0 else -1.0
                    out.append(Arc(seg.center, seg.radius, seg.start + sgn * (a - cum[k]) / seg.radius, sgn * (b - a) / seg.radius))
        return out

    prev = 0.0
    for j, s in enumerate(stations):
        for piece in sub_segments(prev, s):
            plan.move(f"path.to{j}", piece, make_profile(piece.length, m.kind, m.max_velocity_m_s, m.max_acceleration_m_s2, m.max_jerk_m_s3))
        p = point_at(s)
        plan.dwell(f"path.settle{j}", p, smp.settle_s)
        w = plan.dwell(f"path.sample{j}", p, smp.average_s)
        plan.windows.append(Window(j, w.t0, w.t0 + w.duration, (float(p[0]), float(p[1]))))
        prev = s
    plan.dwell("final", plan.end, traj.settle_s)
    return plan


def plan_points(points: Sequence, traj: Trajectory, start, name="points") -> Plan:
    """Stop-and-settle at each of ``points`` (m), straight moves between them."""
    plan = Plan(name=name)
    pts = [tuple(map(float, p)) for p in points]
    approach_phase(plan, start, pts[0], traj)
    m, smp = traj.motion, traj.samples
    for j, p in enumerate(pts):
        if j > 0:
            seg = Line(pts[j - 1], p)
            plan.move(f"path.to{j}", seg, make_profile(seg.length, m.kind, m.max_velocity_m_s, m.max_acceleration_m_s2, m.max_jerk_m_s3))
        plan.dwell(f"path.settle{j}", p, smp.settle_s)
        w = plan.dwell(f"path.sample{j}", p, smp.average_s)
        plan.windows.append(Window(j, w.t0, w.t0 + w.duration, p))
    plan.dwell("final", plan.end, traj.settle_s)
    return plan


# =================================================================== checks before motion
MAX_PLAN_S = 4 * 3600.0  # a longer plan is a typo in the limits, not a job
@dataclass(frozen=True)
class PlanCheck:
    duration_s: float
    max_speed_m_s: float
    max_accel_m_s2: float
    max_joint_speed_rad_s: float
    min_margin: float
    max_torque_nm: float


def check_plan(plan: Plan, geometry, limits: LimitsModel, torque_limit_nm, task_mass_kg: float,
               dt: float = 0.002, source: str = "trajectory") -> PlanCheck:
    """Every point reachable with a singularity margin, inside the workspace box, within
    the velocity, acceleration, joint-speed and (estimated) torque limits; raises
    :class:`PlanningError` naming the first offending point and the limit."""
    from . import kinematics as K

    if not plan.duration <= MAX_PLAN_S:
        raise PlanningError(f"{source}: the motion would take {plan.duration:.4g} s, longer than {MAX_PLAN_S:g} s: "
                            "check the motion limits (max_velocity_m_s, max_acceleration_m_s2) and repeats", "repeats")
    t0 = plan.path_start
    t, P, V, A = plan.sample_array(dt, origin=t0)
    # and where each move's speed and acceleration peak: an acceleration ramp shorter than dt
    # (150 m/s^2 to 0.2 m/s: 1.3 ms) fell between the grid's samples and passed unseen
    extra = sorted({ph.t0 + k for ph in plan.phases if ph.profile is not None for k in ph.profile.key_times()})
    if extra:
        tk, Pk, Vk, Ak = plan.sample_times(extra)
        order = np.argsort(np.concatenate((t, tk)), kind="stable")
        t, P, V, A = (np.concatenate(pair)[order] for pair in ((t, tk), (P, Pk), (V, Vk), (A, Ak)))

    def where(k):
        # one time base in every command: path time (0 = the start of the path), as the plots
        # use; the plan time (approach included) beside it
        return (f"{source}: path time {t[k] - t0:.3f} s (plan time {t[k]:.3f} s), "
                f"O = ({P[k, 0] * 1e3:.2f}, {P[k, 1] * 1e3:.2f}) mm")

    xlo, xhi = (v * 1e-3 for v in limits.workspace_x_mm)
    ylo, yhi = (v * 1e-3 for v in limits.workspace_y_mm)
    out = np.flatnonzero((P[:, 0] < xlo) | (P[:, 0] > xhi) | (P[:, 1] < ylo) | (P[:, 1] > yhi))
    if out.size:
        k = out[0]
        axis = "x" if P[k, 0] < xlo or P[k, 0] > xhi else "y"
        raise PlanningError(f"{where(k)}: outside the workspace limits.workspace_x_mm {list(limits.workspace_x_mm)}, "
                            f"workspace_y_mm {list(limits.workspace_y_mm)}", f"limits.workspace_{axis}_mm")
    q = K.inverse(geometry, P, check=False)
    bad = np.flatnonzero(~np.all(np.isfinite(q), axis=-1))
    if bad.size:
        k = bad[0]
        try:
            K.inverse(geometry, P[k])
        except K.UnreachableError as err:
            raise PlanningError(f"{where(k)}: unreachable: {err}", "path") from None
    cond = K.conditioning(geometry, P, q)
    k = int(np.argmin(cond.margin))
    if cond.margin[k] < limits.min_singularity_margin:
        raise PlanningError(f"{where(k)}: singularity margin {cond.margin[k]:.3f} below "
                            f"limits.min_singularity_margin = {limits.min_singularity_margin}",
                            "limits.min_singularity_margin")
    speed = np.hypot(V[:, 0], V[:, 1])
    k = int(np.argmax(speed))
    if speed[k] > limits.max_velocity_m_s * (1 + 1e-9):
        raise PlanningError(f"{where(k)}: speed {speed[k]:.3f} m/s exceeds limits.max_velocity_m_s = {limits.max_velocity_m_s}",
                            "limits.max_velocity_m_s")
    acc = np.hypot(A[:, 0], A[:, 1])
    k = int(np.argmax(acc))
    if acc[k] > limits.max_acceleration_m_s2 * (1 + 1e-9):
        raise PlanningError(f"{where(k)}: acceleration {acc[k]:.2f} m/s^2 exceeds "
                            f"limits.max_acceleration_m_s2 = {limits.max_acceleration_m_s2}",
                            "limits.max_acceleration_m_s2")
    S = K.jacobian(geometry, P, q)
    w = np.abs(np.einsum("nij,nj->ni", S, V))
    k, j = np.unravel_index(int(np.argmax(w)), w.shape)
    if w[k, j] > limits.max_joint_velocity_rad_s:
        raise PlanningError(f"{where(k)}: joint {j + 1} speed {w[k, j]:.2f} rad/s exceeds "
                            f"limits.max_joint_velocity_rad_s = {limits.max_joint_velocity_rad_s}",
                            "limits.max_joint_velocity_rad_s")
    tau = np.abs(np.einsum("nij,nj->ni", K.torque_map(S), task_mass_kg * A))
    lim = np.asarray(torque_limit_nm, float)
    ratio = tau / lim
    k, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
    if ratio[k, j] > 0.8:
        raise PlanningError(f"{where(k)}: joint {j + 1} needs about {tau[k, j]:.1f} N*m to accelerate "
                            f"{task_mass_kg} kg at {acc[k]:.2f} m/s^2: over 80% of control.torque_limit_nm = {lim[j]}",
                            f"control.torque_limit_nm[{j}]")
    return PlanCheck(plan.duration, float(speed.max()), float(acc.max()), float(w.max()), float(cond.margin.min()),
                     float(tau.max()))
