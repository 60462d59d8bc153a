"""The arm model's controller: UR-style moves of the carriage along timed straight segments.

The simulated arm is a carriage (a free body welded to a mocap target, see `world.py`). This
module decides where that target is at each physics step: `Profile` is a 1-D motion of
piecewise-constant acceleration (the trapezoidal rest-to-rest profile, or a deceleration for a
stop), `Segment` maps it onto a straight line in carriage space [x, y, z, yaw, tilt_x, tilt_y],
and `CarriageController` turns moveL, moveJ and stop commands into segments. The tool hangs
straight down unless a moveL asks for a tilt: (tilt_x, tilt_y) is the horizontal rotation vector
(rad, base frame) that takes straight down to the tool's axis, applied after the yaw. It knows nothing of
MuJoCo, so the world can snapshot its state (`CarriageState`) with a deep copy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from cell.base.geometry import wrap_angle


@dataclass
class Profile:
    """A 1-D motion s(t) of piecewise-constant acceleration, from (t0, s0, v0)."""

    t0_s: float
    s0: float
    v0: float
    phases: list[tuple[float, float]]  # (duration_s, accel)

    @property
    def end_s(self) -> float:
        return self.t0_s + sum(d for d, _ in self.phases)

    def at(self, t_s: float) -> tuple[float, float]:
        """(s, ds/dt) at time `t_s` (held at the end value after the last phase)."""
        s, v, t = self.s0, self.v0, t_s - self.t0_s
        if t <= 0.0:
            return s, v
        for dur, acc in self.phases:
            if t <= dur:
                return s + v * t + 0.5 * acc * t * t, v + acc * t
            s += v * dur + 0.5 * acc * dur * dur
            v += acc * dur
            t -= dur
        return s, 0.0

    @classmethod
    def trapezoid(cls, t0_s: float, speed: float, accel: float) -> Profile:
        """Rest-to-rest over s ∈ [0, 1] with peak speed `speed` and acceleration `accel`."""
        ta = speed / accel
        if accel * ta * ta >= 1.0:
            ta = math.sqrt(1.0 / accel)
            return cls(t0_s, 0.0, 0.0, [(ta, accel), (ta, -accel)])
        cruise = (1.0 - accel * ta * ta) / speed
        return cls(t0_s, 0.0, 0.0, [(ta, accel), (cruise, 0.0), (ta, -accel)])


@dataclass
class Segment:
    """A straight line in carriage space [x, y, z, yaw, tilt_x, tilt_y] between two points, timed
    by a profile."""

    start: np.ndarray
    end: np.ndarray
    profile: Profile
    kind: str  # "linear" | "joint" | "stop"

    def point(self, t_s: float) -> tuple[np.ndarray, float]:
        s, v = self.profile.at(t_s)
        return self.start + s * (self.end - self.start), v


@dataclass
class BlendedPath:
    """Consecutive straight segments, each on its own rest-to-rest profile, the next one started
    while the last is still decelerating: once the carriage is within the via point's blend radius
    of it (and no sooner than the last segment's deceleration begins). The carriage follows the sum
    of the segments' displacements, so it rounds each via point within its radius without
    stopping there, its speed never above the faster segment's; a zero radius stops at the point,
    as a moveL path with blend radii does on a UR controller."""

    start: np.ndarray
    segments: list[Segment]

    @property
    def end_s(self) -> float:
        return max(seg.profile.end_s for seg in self.segments)

    def point(self, t_s: float) -> tuple[np.ndarray, float]:
        p, _ = self.point_and_velocity(t_s)
        return p, 0.0

    def point_and_velocity(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        p = self.start.copy()
        v = np.zeros_like(p)
        for seg in self.segments:
            s, ds = seg.profile.at(t_s)
            span = seg.end - seg.start
            p += s * span
            v += ds * span
        return p, v


def _blend_start_s(profile: Profile, dist_m: float, blend_m: float) -> float:
    """When the next segment may start: the later of the moment `profile` is within `blend_m` of
    its end and the start of its deceleration; its end for a zero radius."""
    if blend_m <= 0.0 or dist_m <= 1e-9:
        return profile.end_s
    decel_start = profile.end_s - profile.phases[-1][0]
    s_target = max(0.0, 1.0 - blend_m / dist_m)
    lo, hi = profile.t0_s, profile.end_s
    for _ in range(40):  # s(t) is monotonic: bisect for s(t) = s_target
        mid = 0.5 * (lo + hi)
        if profile.at(mid)[0] < s_target:
            lo = mid
        else:
            hi = mid
    return max(hi, decel_start)


@dataclass
class CarriageState:
    """The arm controller's state (copied by save_state)."""

    target: np.ndarray  # commanded [x, y, z, yaw, tilt_x, tilt_y] right now
    segment: Segment | BlendedPath | None = None
    traj_end_s: float = 0.0
    settled: bool = True
    blocked: bool = False
    protective_stop: bool = False
    pstop_since_s: float | None = None
    fault: str = ""


class CarriageController:
    """UR-style moves for the carriage: moveL (straight TCP line + yaw and tilt), moveJ (per-axis
    synchronised trapezoid, tool straight down), stop (decelerate along the path). Points are
    [x, y, z, yaw] (tool straight down) or [x, y, z, yaw, tilt_x, tilt_y]."""

    def __init__(self, start: np.ndarray, *, max_yaw_rate_radps: float, max_yaw_accel_radps2: float) -> None:
        self.state = CarriageState(target=_point(start))
        self.max_yaw_rate_radps = max_yaw_rate_radps
        self.max_yaw_accel_radps2 = max_yaw_accel_radps2

    @property
    def moving(self) -> bool:
        return self.state.segment is not None or not self.state.settled

    def _linear_rates(
        self, start: np.ndarray, goal: np.ndarray, speed_mps: float, accel_mps2: float
    ) -> tuple[float, float]:
        """Normalised path speed and acceleration of a straight move: the tighter of the linear
        and the tool-rotation limits (inf for a move of zero length)."""
        dist_m = float(np.linalg.norm(goal[:3] - start[:3]))
        dyaw = abs(goal[3] - start[3])
        dtilt = float(np.linalg.norm(goal[4:] - start[4:]))
        v_s, a_s = math.inf, math.inf
        if dist_m > 1e-9:
            v_s, a_s = speed_mps / dist_m, accel_mps2 / dist_m
        for turn in (dyaw, dtilt):
            if turn > 1e-9:
                v_s = min(v_s, self.max_yaw_rate_radps / turn)
                a_s = min(a_s, self.max_yaw_accel_radps2 / turn)
        return v_s, a_s

    def move_linear(self, goal: np.ndarray, speed_mps: float, accel_mps2: float, now_s: float) -> None:
        start = self.state.target.copy()
        goal = _point(goal)
        goal[3] = start[3] + wrap_angle(goal[3] - start[3])
        v_s, a_s = self._linear_rates(start, goal, speed_mps, accel_mps2)
        self._start(start, goal, v_s, a_s, "linear", now_s)

    def move_path(
        self,
        goals: list[np.ndarray],
        speeds_mps: list[float],
        accels_mps2: list[float],
        blends_m: list[float],
        now_s: float,
    ) -> None:
        """moveL through `goals` in one motion, rounding via point k within `blends_m[k]` (see
        `BlendedPath`; the last point's radius is ignored: the path stops there)."""
        st = self.state
        st.blocked = False
        origin = st.target.copy()
        start, t0 = origin.copy(), now_s
        segments: list[Segment] = []
        for k, goal in enumerate(goals):
            goal = _point(goal)
            goal[3] = start[3] + wrap_angle(goal[3] - start[3])
            v_s, a_s = self._linear_rates(start, goal, speeds_mps[k], accels_mps2[k])
            if not math.isfinite(v_s):
                continue  # zero length: nothing to add
            profile = Profile.trapezoid(t0, v_s, a_s)
            segments.append(Segment(start, goal, profile, "linear"))
            dist_m = float(np.linalg.norm(goal[:3] - start[:3]))
            blend = blends_m[k] if k < len(goals) - 1 else 0.0
            t0 = _blend_start_s(profile, dist_m, blend)
            start = goal
        if not segments:
            st.target, st.segment, st.settled, st.traj_end_s = start, None, False, now_s
            return
        path = BlendedPath(origin, segments)
        st.segment = path
        st.settled = False
        st.traj_end_s = path.end_s

    def move_joint(self, goal: np.ndarray, speed: float, accel: float, now_s: float) -> None:
        start = self.state.target.copy()
        goal = _point(goal)
        # The leading axis runs its own trapezoid at (speed, accel); the others are scaled to
        # arrive together, as UR's moveJ does.
        delta = float(np.max(np.abs(goal - start)))
        v_s = speed / delta if delta > 1e-9 else math.inf
        a_s = accel / delta if delta > 1e-9 else math.inf
        self._start(start, goal, v_s, a_s, "joint", now_s)

    def _start(
        self, start: np.ndarray, goal: np.ndarray, v_s: float, a_s: float, kind: str, now_s: float
    ) -> None:
        st = self.state
        st.blocked = False
        if not math.isfinite(v_s):
            st.target = goal
            st.segment = None
            st.settled = False
            st.traj_end_s = now_s
            return
        seg = Segment(start, goal, Profile.trapezoid(now_s, v_s, a_s), kind)
        st.segment = seg
        st.settled = False
        st.traj_end_s = seg.profile.end_s

    def stop(self, decel: float, now_s: float) -> None:
        """Decelerate along the current path at `decel` (m/s², or rad/s² for pure rotation)."""
        st = self.state
        seg = st.segment
        if seg is None:
            return
        if isinstance(seg, BlendedPath):
            self._stop_path(seg, decel, now_s)
            return
        s, v = seg.profile.at(now_s)
        span = seg.end - seg.start
        dist_m = float(np.linalg.norm(span[:3]))
        a_s = decel / dist_m if dist_m > 1e-9 else decel / max(abs(float(span[3])), 1e-9)
        if v <= 1e-12:
            st.segment = None
            st.traj_end_s = now_s
            return
        seg.profile = Profile(now_s, s, v, [(v / a_s, -a_s)])
        seg.kind = "stop"
        st.traj_end_s = seg.profile.end_s

    def _stop_path(self, path: BlendedPath, decel: float, now_s: float) -> None:
        """Decelerate a blended path along its direction of travel right now."""
        st = self.state
        p, v = path.point_and_velocity(now_s)
        speed = float(np.linalg.norm(v[:3])) or float(np.max(np.abs(v[3:])))
        if speed <= 1e-9:
            st.segment, st.target, st.traj_end_s = None, p, now_s
            return
        dist = speed * speed / (2.0 * decel)
        end = p + v / speed * dist
        profile = Profile(now_s, 0.0, speed / dist, [(speed / decel, -decel / dist)])
        st.segment = Segment(p, end, profile, "stop")
        st.traj_end_s = profile.end_s

    def hold(self, point: np.ndarray, now_s: float) -> None:
        """Abandon any move and hold `point` (after a protective stop); a 4-vector point keeps
        the commanded tilt."""
        point = np.asarray(point, dtype=float)
        if len(point) == 4:
            point = np.concatenate([point, self.state.target[4:]])
        self.state.segment = None
        self.state.target = point.copy()
        self.state.traj_end_s = now_s

    def update(self, now_s: float) -> np.ndarray:
        """The commanded carriage point at `now_s`."""
        st = self.state
        if st.segment is not None:
            point, _ = st.segment.point(now_s)
            st.target = point
            if now_s >= st.traj_end_s:
                st.segment = None
        return st.target


def _point(p: np.ndarray) -> np.ndarray:
    """A carriage point as [x, y, z, yaw, tilt_x, tilt_y] (a 4-vector hangs straight down)."""
    p = np.array(p, dtype=float)
    return np.concatenate([p, np.zeros(2)]) if len(p) == 4 else p
