"""Singulation planning: Algorithm 1 (paper §III-D), its progress check, and the method dispatch.

Pure planning on the tray's top view: part centres (N×2, base frame, metres) and in-plane radii
(N, the radius of a circle that covers each part) in, a `PushPlan` out. No devices, no images.
Algorithm 1 clusters the parts (`perception.part_clusters`), samples a cluster, and pushes it with
outsweep when it is small and break-off otherwise (`perception.push_planners`), falling back to the
other policy, the other clusters, a smaller wall margin and last the random baseline. Clusters of
size 1 are only sampled when no larger cluster exists (a lone part is ungraspable only because of
a wall, and pushes along the wall do not help it).

The progress check (`PushHistory`, one per tray load): before planning, Algorithm 1 compares the
layout with the one its last push was planned on (`layout_progress`: a part picked, a touching
group split, or the largest group smaller). A push that achieved nothing is not repeated on the
same parts: the other policy goes first and no direction within `AVOID_ANGLE_RAD` of a failed one
is used; after two useless pushes a cluster is left alone. Lone parts get no push at all with a
history: pushes on a lone part, like random last-resort pushes, are almost never followed by a
pick, and such parts are what the cell's reflow is for. When nothing is left to push, Algorithm 1
says so (`SingulationError`) rather than pushing again.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from cell.base.config import Container
from perception.part_clusters import cluster_parts, touch_gap, touching_components
from perception.push_geometry import GripperGeom, PushPlan, SingulationError, default_margin_m
from perception.push_planners import plan_baseline, plan_breakoff, plan_outsweep

METHODS = ("baseline", "outsweep", "breakoff", "algorithm1")
MIN_WALL_MARGIN_M = 0.0005
"""The fingers' closest approach to a tray wall in Algorithm 1's last-resort pushes."""


Attempts = tuple[tuple[str, tuple[float, float]], ...]
"""(method, unit direction) of pushes, oldest first."""


@dataclass(frozen=True)
class FailedPush:
    """Pushes on one group of parts after which the layout was no less clustered.

    Attributes:
        members_xy_m: k×2, where the target's parts lay when the failure was seen (they are
            recognised again by position, within `PushHistory.match_tol_m`).
        attempts: (method, unit direction) of every push on them that achieved nothing, in order.
    """

    members_xy_m: np.ndarray
    attempts: Attempts


def layout_progress(
    before_xy_m: np.ndarray,
    before_radii_m: np.ndarray,
    after_xy_m: np.ndarray,
    after_radii_m: np.ndarray,
    touch_gap_m: float,
) -> bool:
    """Did the layout get less clustered between two looks at the tray?

    Progress is: a different number of parts (one was picked, or left the tray), more touching
    components (something was split off), or a smaller largest component. A push that only slid
    parts around — a lone part along a wall, a cluster shoved whole — is no progress.
    """
    if len(after_xy_m) != len(before_xy_m):
        return True
    if len(after_xy_m) == 0:
        return False
    cb = touching_components(before_xy_m, before_radii_m, touch_gap_m)
    ca = touching_components(after_xy_m, after_radii_m, touch_gap_m)
    if ca.max() > cb.max():
        return True
    return int(np.bincount(ca).max()) < int(np.bincount(cb).max())


class PushHistory:
    """Algorithm 1's memory of its own pushes on one tray load: the progress check.

    Each call to `algorithm1` first looks at what the previous push did (`layout_progress`
    between the layout it was planned on and the layout now). A push that achieved nothing is
    remembered with the parts it worked on, located where they lie now; the next plan on those
    parts avoids the same push: it takes the other policy first and no direction within
    `AVOID_ANGLE_RAD` of a failed one, and untried clusters are sampled before tried ones.
    After `lone_tries` useless pushes on a lone part (ungraspable beside a wall) or
    `cluster_tries` on a cluster, those parts are left alone — for the cell's reflow — and when
    nothing else is left, Algorithm 1 reports that no push helps instead of repeating one.

    Parts are recognised across looks by position: a remembered part that moved more than
    `match_tol_m` since (pushed by a later action) is a new situation and gets fresh tries.
    """

    def __init__(
        self,
        *,
        lone_tries: int = 0,
        cluster_tries: int = 2,
        match_tol_m: float = 0.003,
        touch_gap_m: float | None = None,
    ) -> None:
        self.lone_tries = lone_tries
        self.cluster_tries = cluster_tries
        self.match_tol_m = match_tol_m
        self.touch_gap_m = touch_gap_m
        self.failed: list[FailedPush] = []
        self.useless_pushes = 0
        self._pending: tuple[np.ndarray, np.ndarray, PushPlan, Attempts] | None = None

    def _gap(self, gripper_geom: GripperGeom) -> float:
        return touch_gap(gripper_geom, self.touch_gap_m)

    def observe(
        self, centres_xy_m: np.ndarray, radii_m: np.ndarray, gripper_geom: GripperGeom
    ) -> bool | None:
        """Judge the last recorded push against the layout now; None when there was none."""
        if self._pending is None:
            return None
        before, before_r, push, prior = self._pending
        self._pending = None
        after = np.asarray(centres_xy_m, dtype=float)
        after_r = np.asarray(radii_m, dtype=float)
        if layout_progress(before, before_r, after, after_r, self._gap(gripper_geom)):
            return True
        self.useless_pushes += 1
        # Where the target's parts went: the assignment of old to new positions of least motion.
        from scipy.optimize import linear_sum_assignment

        cost = np.linalg.norm(before[:, None, :] - after[None, :, :], axis=-1)
        rows, cols = linear_sum_assignment(cost)
        moved_to = dict(zip(rows.tolist(), cols.tolist(), strict=True))
        members = after[[moved_to[i] for i in push.cluster]]
        d = push.direction
        attempt = (push.method, (float(d[0]), float(d[1])))
        self.failed.append(FailedPush(members, (*prior, attempt)))
        return False

    def attempts_on(self, members_xy_m: np.ndarray) -> Attempts:
        """Useless pushes remembered on any of these parts (by position), oldest first."""
        pts = np.asarray(members_xy_m, dtype=float)
        out: list[tuple[str, tuple[float, float]]] = []
        for f in self.failed:
            dist = np.linalg.norm(f.members_xy_m[:, None, :] - pts[None, :, :], axis=-1)
            if dist.size and float(dist.min()) <= self.match_tol_m:
                out.extend(a for a in f.attempts if a not in out)
        return tuple(out)

    def tries_left(self, members_xy_m: np.ndarray) -> int:
        limit = self.lone_tries if len(members_xy_m) == 1 else self.cluster_tries
        return limit - len(self.attempts_on(members_xy_m))

    def record(self, centres_xy_m: np.ndarray, radii_m: np.ndarray, push: PushPlan) -> None:
        """Remember a push about to be executed, with the layout it was planned on."""
        pts = np.asarray(centres_xy_m, dtype=float)
        prior = self.attempts_on(pts[list(push.cluster)])
        self._pending = (pts.copy(), np.asarray(radii_m, dtype=float).copy(), push, prior)


def algorithm1(
    centres_xy_m: np.ndarray,
    radii_m: np.ndarray,
    tray: Container,
    gripper_geom: GripperGeom,
    rng: np.random.Generator,
    threshold: int = 3,
    *,
    margin_m: float | None = None,
    history: PushHistory | None = None,
) -> PushPlan:
    """Algorithm 1: k-means clusters, sample one, size ≤ threshold → outsweep, else break-off.

    When the chosen policy has no feasible push for the sampled cluster, the other policy is
    tried on it, then both on the other clusters; then all of that again with the wall margin
    halved and cut to `MIN_WALL_MARGIN_M` (parts pressed against a wall leave no room for the
    default margin, and the walls themselves keep them in), and last the baseline's random push.

    With a `history` (one per tray load), the progress check runs first and steers the choice
    away from pushes that achieved nothing (`PushHistory`); the returned push is recorded in it.

    Raises:
        SingulationError: no push fits the tray for any cluster, or (with a history) every
            cluster left has had its useless pushes.
    """
    pts = np.asarray(centres_xy_m, dtype=float)
    radii = np.asarray(radii_m, dtype=float)
    if len(pts) == 0:
        raise SingulationError("no parts on the tray: nothing to singulate")
    if history is not None:
        history.observe(pts, radii, gripper_geom)
    labels = cluster_parts(pts, radii, gripper_geom)
    clusters = [tuple(int(i) for i in np.flatnonzero(labels == c)) for c in np.unique(labels)]
    multi = [c for c in clusters if len(c) >= 2]
    pool = multi or clusters
    order = [pool[i] for i in rng.permutation(len(pool))]
    tried: dict[tuple[int, ...], Attempts] = {}
    if history is not None:
        tried = {c: history.attempts_on(pts[list(c)]) for c in order}
        order = [c for c in order if history.tries_left(pts[list(c)]) > 0]
        order.sort(key=lambda c: len(tried[c]) > 0)  # untried clusters first (stable: still sampled)
        if not order:
            raise SingulationError(
                f"every one of {len(pool)} cluster(s) had pushes that changed nothing: left for reflow"
            )
    for rung, m in enumerate(_margin_ladder(radii, margin_m)):
        for n, members in enumerate(order):
            small = len(members) <= threshold
            first, second = ("outsweep", "breakoff") if small else ("breakoff", "outsweep")
            done = tried.get(members, ())
            if any(meth == first for meth, _ in done):
                first, second = second, first  # the sampled policy already failed here
            for name in (first, second):
                policy = plan_outsweep if name == "outsweep" else plan_breakoff
                avoid = [np.array(d) for meth, d in done if meth == name]
                result = policy(
                    pts, radii, tray, gripper_geom, rng, cluster=members, margin_m=m, avoid_directions=avoid
                )
                if result is not None:
                    why = "sampled" if n == 0 and name == first and not done else "fallback"
                    head = f"algorithm1: {len(clusters)} clusters, {why} size {len(members)}"
                    if done:
                        head += f", {len(done)} useless push(es) here before"
                    if rung:
                        head += f", wall margin cut to {m * 1e3:.1f} mm"
                    result = replace(result, reason=f"{head}; {result.reason}")
                    if history is not None:
                        history.record(pts, radii, result)
                    return result
    result = plan_baseline(pts, radii, tray, gripper_geom, rng, cluster=order[0], margin_m=MIN_WALL_MARGIN_M)
    if result is not None:
        result = replace(result, reason=f"algorithm1: no outsweep/break-off fits; {result.reason}")
        if history is not None:
            history.record(pts, radii, result)
        return result
    raise SingulationError(f"no singulation push fits the tray for any of {len(clusters)} cluster(s)")


def plan(
    method: str,
    centres_xy_m: np.ndarray,
    radii_m: np.ndarray,
    tray: Container,
    gripper_geom: GripperGeom,
    rng: np.random.Generator,
    *,
    margin_m: float | None = None,
    history: PushHistory | None = None,
) -> PushPlan | None:
    """Dispatch by method name ("baseline", "outsweep", "breakoff", "algorithm1").

    The single-policy methods work on a cluster sampled as Algorithm 1 samples it and fall back
    over the other clusters and the same wall-margin ladder. `history` (Algorithm 1's progress
    check) is used by Algorithm 1 only: the single policies are the paper's primitives, run
    as they are.
    """
    if method not in METHODS:
        raise ValueError(f"unknown singulation method '{method}'; known: {', '.join(METHODS)}")
    if method == "algorithm1":
        try:
            return algorithm1(
                centres_xy_m, radii_m, tray, gripper_geom, rng, margin_m=margin_m, history=history
            )
        except SingulationError:
            return None
    pts = np.asarray(centres_xy_m, dtype=float)
    radii = np.asarray(radii_m, dtype=float)
    if len(pts) == 0:
        return None
    labels = cluster_parts(pts, radii, gripper_geom)
    clusters = [tuple(int(i) for i in np.flatnonzero(labels == c)) for c in np.unique(labels)]
    pool = [c for c in clusters if len(c) >= 2] or clusters
    order = [pool[int(i)] for i in rng.permutation(len(pool))]
    policy = {"baseline": plan_baseline, "outsweep": plan_outsweep, "breakoff": plan_breakoff}[method]
    for m in _margin_ladder(radii, margin_m):
        for members in order:
            result = policy(pts, radii, tray, gripper_geom, rng, cluster=members, margin_m=m)
            if result is not None:
                return result
    return None


def _margin_ladder(radii_m: np.ndarray, margin_m: float | None) -> tuple[float, ...]:
    margin = default_margin_m(radii_m) if margin_m is None else margin_m
    return (margin, margin / 2, MIN_WALL_MARGIN_M)
