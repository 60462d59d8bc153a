"""Singulation planning (outsweep, break-off, baseline, Algorithm 1) and one sim push."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from cell.base.config import Container, GripperConfig
from cell.base.yaml_files import read_yaml
from perception.part_clusters import cluster_parts
from perception.push_geometry import (
    AVOID_ANGLE_RAD,
    GripperGeom,
    PushPlan,
    SingulationError,
    check_push,
    default_margin_m,
    footprint_corners,
)
from perception.push_planners import plan_baseline, plan_breakoff, plan_outsweep
from perception.singulation import (
    METHODS,
    MIN_WALL_MARGIN_M,
    PushHistory,
    algorithm1,
    layout_progress,
    plan,
)

ROOT = Path(__file__).resolve().parents[1]
_CELL = read_yaml(ROOT / "config" / "cell.yaml")
TRAY = Container(**_CELL["geometry"]["manipulation_tray"])
GRIPPER = GripperGeom.from_config(GripperConfig(**_CELL["gripper"]))
CX, CY, FLOOR_Z = TRAY.floor_center_m
R_NUT = 0.010 / math.sqrt(3.0)  # M6 nut: circumradius of a 10 mm across-flats hexagon


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def _rect_hits_circles(corners: np.ndarray, pts: np.ndarray, radii: np.ndarray) -> bool:
    """True if the convex quadrilateral `corners` overlaps any circle."""
    c0 = corners.mean(axis=0)
    ax = corners[0] - corners[1]
    ay = corners[0] - corners[3]
    hx, hy = np.linalg.norm(ax) / 2, np.linalg.norm(ay) / 2
    ux, uy = ax / np.linalg.norm(ax), ay / np.linalg.norm(ay)
    for p, r in zip(pts, radii, strict=True):
        rel = p - c0
        qx = np.clip(rel @ ux, -hx, hx)
        qy = np.clip(rel @ uy, -hy, hy)
        if np.linalg.norm(rel - qx * ux - qy * uy) < r:
            return True
    return False


def _distance_to_line(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    d = (b - a) / np.linalg.norm(b - a)
    rel = p - a
    return float(abs(rel[0] * d[1] - rel[1] * d[0]))


def test_gripper_geom_from_config() -> None:
    assert GRIPPER.max_aperture_m == pytest.approx(0.036)
    assert GRIPPER.min_aperture_m == 0.0  # the table's -6 mm (fingers pressing) is clipped
    assert GRIPPER.finger_thickness_m == pytest.approx(0.002)


def test_outsweep_approaches_perpendicular_to_the_pair_and_stops_at_the_midpoint() -> None:
    # Two touching nuts side by side in x, a third one far away.
    pts = np.array([[CX - R_NUT, CY], [CX + R_NUT, CY], [CX + 0.04, CY + 0.04]])
    radii = np.full(3, R_NUT)
    p = plan_outsweep(pts, radii, TRAY, GRIPPER, _rng())
    assert p is not None and p.method == "outsweep"
    c0 = (pts[0] + pts[1]) / 2
    np.testing.assert_allclose(p.end_xy_m, c0, atol=1e-9)
    approach = np.subtract(p.end_xy_m, p.start_xy_m)
    c1c2 = pts[1] - pts[0]
    assert abs(approach @ c1c2) < 1e-9 * np.linalg.norm(approach)
    # The closing axis lies along C1C2, so opening pushes C1 and C2 apart.
    assert abs(math.sin(p.yaw_rad - math.atan2(c1c2[1], c1c2[0]))) < 1e-9
    assert p.aperture_end_m > p.aperture_start_m + 0.005
    assert p.aperture_start_m <= 0.004
    corners = footprint_corners(p.start_xy_m, p.direction, p.aperture_start_m, GRIPPER)
    assert not _rect_hits_circles(corners, pts, radii)
    assert p.tip_z_m == pytest.approx(FLOOR_Z, abs=0.001)
    assert check_push(p, TRAY, default_margin_m(radii), gripper=GRIPPER) is None


def test_outsweep_takes_the_two_closest_parts_and_the_free_side() -> None:
    # A row of three: gaps 0 and 3 mm; a fourth part blocks the -y approach to the close pair.
    pts = np.array(
        [[CX - 2 * R_NUT, CY], [CX, CY], [CX + 2 * R_NUT + 0.003, CY], [CX - R_NUT, CY - 2.2 * R_NUT]]
    )
    radii = np.full(4, R_NUT)
    p = plan_outsweep(pts, radii, TRAY, GRIPPER, _rng(), cluster=[0, 1, 2])
    assert p is not None
    np.testing.assert_allclose(p.end_xy_m, (pts[0] + pts[1]) / 2, atol=1e-9)
    assert p.start_xy_m[1] > p.end_xy_m[1]  # came from +y, the side without the fourth part
    assert "0,1" in p.reason


def test_outsweep_approaches_from_the_side_of_the_rest_of_the_cluster() -> None:
    # A touching pair along x and a third nut touching the right one from -y (a bent chain): the
    # approach comes from -y, the side of the third part, and still ends at C0 between the pair.
    pts = np.array([[CX - R_NUT, CY], [CX + R_NUT, CY], [CX + R_NUT + 0.002, CY - 2.05 * R_NUT]])
    radii = np.full(3, R_NUT)
    p = plan_outsweep(pts, radii, TRAY, GRIPPER, _rng())
    assert p is not None and "0,1" in p.reason
    np.testing.assert_allclose(p.end_xy_m, (pts[0] + pts[1]) / 2, atol=1e-9)
    assert p.start_xy_m[1] < p.end_xy_m[1]
    assert not _rect_hits_circles(
        footprint_corners(p.start_xy_m, p.direction, p.aperture_start_m, GRIPPER), pts, radii
    )
    # Mirrored, it comes from +y.
    mirrored = pts * np.array([1.0, -1.0]) + np.array([0.0, 2 * CY])
    q = plan_outsweep(mirrored, radii, TRAY, GRIPPER, _rng())
    assert q is not None and q.start_xy_m[1] > q.end_xy_m[1]


def test_outsweep_needs_two_parts() -> None:
    assert plan_outsweep(np.array([[CX, CY]]), np.array([R_NUT]), TRAY, GRIPPER, _rng()) is None


def test_outsweep_opening_is_limited_by_the_wall() -> None:
    # The pair lies along x close to the +x wall: the opened fingers must stay inside.
    x_wall = CX + TRAY.inner_size_m[0] / 2
    pts = np.array([[x_wall - 0.030, CY], [x_wall - 0.030 + 2 * R_NUT, CY]])
    radii = np.full(2, R_NUT)
    margin = default_margin_m(radii)
    p = plan_outsweep(pts, radii, TRAY, GRIPPER, _rng())
    assert p is not None
    assert p.aperture_end_m < GRIPPER.max_aperture_m
    assert check_push(p, TRAY, margin, gripper=GRIPPER) is None


def _blob(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n touching nuts in a hexagonal patch around the tray centre."""
    rng = np.random.default_rng(seed)
    pitch = 2 * R_NUT
    grid = [
        (i + 0.5 * (j % 2)) * np.array([pitch, 0.0]) + j * np.array([0.0, pitch * math.sqrt(3) / 2])
        for j in range(-3, 4)
        for i in range(-3, 4)
    ]
    grid_arr = np.array(grid)
    order = np.argsort(np.linalg.norm(grid_arr, axis=1) + rng.uniform(0, 1e-4, len(grid_arr)))
    pts = grid_arr[order[:n]] + np.array([CX, CY])
    return pts, np.full(n, R_NUT)


def test_breakoff_cuts_through_the_cluster_centre_from_free_space() -> None:
    pts, radii = _blob(7, seed=1)
    p = plan_breakoff(pts, radii, TRAY, GRIPPER, _rng())
    assert p is not None and p.method == "breakoff"
    a, b = np.array(p.start_xy_m), np.array(p.end_xy_m)
    centre = pts.mean(axis=0)
    assert _distance_to_line(centre, a, b) < 1e-9
    s = (centre - a) @ (b - a) / np.linalg.norm(b - a) ** 2
    assert 0.0 < s < 1.0  # the centre lies between P_i and P_j
    for xy, ap in ((p.start_xy_m, p.aperture_start_m), (p.end_xy_m, p.aperture_end_m)):
        assert not _rect_hits_circles(footprint_corners(xy, p.direction, ap, GRIPPER), pts, radii)
    # The fingers form a blade: the closing axis is perpendicular to the motion.
    axis = np.array([math.cos(p.yaw_rad), math.sin(p.yaw_rad)])
    assert abs(axis @ p.direction) < 1e-9
    assert p.aperture_start_m == p.aperture_end_m <= 0.004
    assert check_push(p, TRAY, default_margin_m(radii), gripper=GRIPPER) is None


def test_breakoff_splits_an_elongated_cluster_evenly() -> None:
    # A row of 6 touching nuts along x: cutting across it at the middle puts 3 on each side.
    pts = np.array([[CX + (i - 2.5) * 2 * R_NUT, CY] for i in range(6)])
    radii = np.full(6, R_NUT)
    p = plan_breakoff(pts, radii, TRAY, GRIPPER, _rng())
    assert p is not None
    assert abs(p.direction[0]) < 1e-6  # moves along ±y, across the row
    assert "imbalance 0" in p.reason


def test_baseline_passes_through_the_cluster_and_starts_free() -> None:
    pts, radii = _blob(5, seed=2)
    for seed in range(20):
        p = plan_baseline(pts, radii, TRAY, GRIPPER, _rng(seed))
        assert p is not None and p.method == "baseline"
        a, b = np.array(p.start_xy_m), np.array(p.end_xy_m)
        dist = [_distance_to_line(c, a, b) for c in pts]
        assert min(dist) <= R_NUT + 1e-9
        assert not _rect_hits_circles(
            footprint_corners(p.start_xy_m, p.direction, p.aperture_start_m, GRIPPER), pts, radii
        )
        assert check_push(p, TRAY, default_margin_m(radii), gripper=GRIPPER) is None


def test_baseline_is_random() -> None:
    pts, radii = _blob(5, seed=2)
    starts = {plan_baseline(pts, radii, TRAY, GRIPPER, _rng(s)).start_xy_m for s in range(5)}  # type: ignore[union-attr]
    assert len(starts) == 5


def test_kmeans_k_is_the_number_of_touching_groups() -> None:
    a, _ = _blob(4, seed=3)
    b = a + np.array([0.045, 0.0])
    c = np.array([[CX - 0.045, CY + 0.045]])
    pts = np.vstack([a, b, c])
    labels = cluster_parts(pts, np.full(len(pts), R_NUT), GRIPPER)
    assert len(set(labels[:4])) == 1 and len(set(labels[4:8])) == 1
    assert len({labels[0], labels[4], labels[8]}) == 3


def test_algorithm1_picks_outsweep_for_small_and_breakoff_for_large_clusters() -> None:
    pair = np.array([[CX - R_NUT, CY], [CX + R_NUT, CY]])
    p = algorithm1(pair, np.full(2, R_NUT), TRAY, GRIPPER, _rng())
    assert p.method == "outsweep" and p.cluster == (0, 1)
    big, radii = _blob(6, seed=4)
    p = algorithm1(big, radii, TRAY, GRIPPER, _rng())
    assert p.method == "breakoff" and len(p.cluster) == 6
    # A lone part next to a two-part cluster: the pair is sampled, never the singleton.
    layout = np.vstack([pair, [[CX + 0.04, CY + 0.04]]])
    for seed in range(5):
        assert algorithm1(layout, np.full(3, R_NUT), TRAY, GRIPPER, _rng(seed)).cluster == (0, 1)


def test_algorithm1_falls_back_when_the_policy_does_not_fit() -> None:
    # A pair pressed against the +y wall: the default wall margin leaves no outsweep or break-off,
    # so Algorithm 1 cuts the margin and sweeps the pair apart from the free side.
    y_wall = CY + TRAY.inner_size_m[1] / 2
    pts = np.array([[CX - R_NUT, y_wall - R_NUT], [CX + R_NUT, y_wall - R_NUT]])
    radii = np.full(2, R_NUT)
    assert plan_outsweep(pts, radii, TRAY, GRIPPER, _rng()) is None
    p = algorithm1(pts, radii, TRAY, GRIPPER, _rng())
    assert p.method == "outsweep" and "margin cut" in p.reason
    assert p.start_xy_m[1] < p.end_xy_m[1]
    assert check_push(p, TRAY, MIN_WALL_MARGIN_M, gripper=GRIPPER) is None


def test_layout_progress_known_answers() -> None:
    gap = GRIPPER.finger_thickness_m + 0.001
    pair = np.array([[CX - R_NUT, CY], [CX + R_NUT, CY], [CX + 0.04, CY + 0.04]])
    radii = np.full(3, R_NUT)
    # The touching pair slid 20 mm together (shoved whole): still two components, no progress.
    slid = pair + np.array([[0.0, 0.02], [0.0, 0.02], [0.0, 0.0]])
    assert not layout_progress(pair, radii, slid, radii, gap)
    # The pair spread 10 mm apart: three components, progress.
    spread = pair + np.array([[-0.005, 0.0], [0.005, 0.0], [0.0, 0.0]])
    assert layout_progress(pair, radii, spread, radii, gap)
    # A part was picked in between: progress whatever the rest did.
    assert layout_progress(pair, radii, pair[:2], radii[:2], gap)
    # Four in a row, one splits off the end: same count of components (2 → 2 with the far part
    # in both), but the largest shrank from 4 to 3.
    row = np.array([[CX + (i - 1.5) * 2 * R_NUT, CY] for i in range(4)] + [[CX + 0.04, CY + 0.04]])
    r5 = np.full(5, R_NUT)
    split = row.copy()
    split[3, 0] += 0.01
    assert layout_progress(row, r5, split, r5, gap)


def test_progress_check_changes_the_push_after_a_useless_one_then_gives_up() -> None:
    # A touching pair; each "push" below leaves the layout as it was (nothing moved).
    pair = np.array([[CX - R_NUT, CY], [CX + R_NUT, CY]])
    radii = np.full(2, R_NUT)
    history = PushHistory()
    first = algorithm1(pair, radii, TRAY, GRIPPER, _rng(), history=history)
    assert first.method == "outsweep" and "useless" not in first.reason
    second = algorithm1(pair, radii, TRAY, GRIPPER, _rng(), history=history)
    assert history.useless_pushes == 1
    assert "1 useless push" in second.reason
    # Not the same push again: the other policy first (break-off), or a direction > 35° away.
    same_dir = float(first.direction @ second.direction) > math.cos(AVOID_ANGLE_RAD)
    assert second.method != first.method or not same_dir
    assert second.method == "breakoff"
    with pytest.raises(SingulationError, match="changed nothing"):
        algorithm1(pair, radii, TRAY, GRIPPER, _rng(), history=history)
    assert history.useless_pushes == 2
    # The dispatcher turns that into "no push" (the cell reflows, the experiment stops).
    assert plan("algorithm1", pair, radii, TRAY, GRIPPER, _rng(), history=history) is None


def test_progress_check_keeps_going_when_the_push_helped() -> None:
    pair = np.array(
        [[CX - R_NUT, CY], [CX + R_NUT, CY], [CX + 0.03, CY + 0.03], [CX + 0.03 + 2 * R_NUT, CY + 0.03]]
    )
    radii = np.full(4, R_NUT)
    history = PushHistory()
    algorithm1(pair, radii, TRAY, GRIPPER, _rng(), history=history)
    # One pair spread apart, the other still touching: progress, no failure remembered.
    spread = pair.copy()
    spread[0, 0] -= 0.006
    spread[1, 0] += 0.006
    p = algorithm1(spread, radii, TRAY, GRIPPER, _rng(), history=history)
    assert history.useless_pushes == 0 and not history.failed
    assert p.cluster == (2, 3)


def test_progress_check_leaves_a_lone_part_at_the_wall_for_reflow() -> None:
    # One nut against the +x wall: singulated already, ungraspable only because of the wall.
    x_wall = CX + TRAY.inner_size_m[0] / 2
    lone = np.array([[x_wall - R_NUT - 0.0005, CY]])
    radii = np.array([R_NUT])
    assert plan("algorithm1", lone, radii, TRAY, GRIPPER, _rng()) is not None  # without history
    with pytest.raises(SingulationError):
        algorithm1(lone, radii, TRAY, GRIPPER, _rng(), history=PushHistory())


def test_check_push_refuses_pushes_off_the_tray_below_the_floor_and_out_of_reach() -> None:
    good = PushPlan("breakoff", (CX, CY - 0.02), (CX, CY + 0.02), 0.0, 0.003, 0.003, FLOOR_Z, (0,), "")
    assert check_push(good, TRAY, 0.01, gripper=GRIPPER) is None
    off = PushPlan("breakoff", (CX, CY), (CX, CY - 0.07), 0.0, 0.003, 0.003, FLOOR_Z, (0,), "")
    assert "end" in (check_push(off, TRAY, 0.01, gripper=GRIPPER) or "")
    low = PushPlan("breakoff", (CX, CY - 0.02), (CX, CY + 0.02), 0.0, 0.003, 0.003, FLOOR_Z - 0.01, (0,), "")
    assert "below" in (check_push(low, TRAY, 0.01, gripper=GRIPPER) or "")
    wide = PushPlan("outsweep", (CX, CY - 0.02), (CX, CY), 0.0, 0.003, 0.05, FLOOR_Z, (0, 1), "")
    assert "aperture" in (check_push(wide, TRAY, 0.01, gripper=GRIPPER) or "")
    reach = check_push(
        good, TRAY, 0.01, gripper=GRIPPER, workspace_min_m=(0.5, -1, 0), workspace_max_m=(1, 1, 1)
    )
    assert "reach" in (reach or "")


def test_plan_dispatches_by_name() -> None:
    pts, radii = _blob(4, seed=5)
    for method in METHODS:
        p = plan(method, pts, radii, TRAY, GRIPPER, _rng())
        assert p is not None
        assert p.method == ("breakoff" if method == "algorithm1" else method)
    with pytest.raises(ValueError, match="unknown"):
        plan("shove", pts, radii, TRAY, GRIPPER, _rng())


@st.composite
def _layouts(draw: st.DrawFn) -> tuple[np.ndarray, np.ndarray, int]:
    n = draw(st.integers(2, 20))
    hx, hy = TRAY.inner_size_m[0] / 2 - 0.004, TRAY.inner_size_m[1] / 2 - 0.004
    xs = draw(st.lists(st.floats(-hx, hx), min_size=n, max_size=n))
    ys = draw(st.lists(st.floats(-hy, hy), min_size=n, max_size=n))
    rs = draw(st.lists(st.floats(0.003, 0.008), min_size=n, max_size=n))
    seed = draw(st.integers(0, 2**16))
    return np.column_stack([np.array(xs) + CX, np.array(ys) + CY]), np.array(rs), seed


@settings(max_examples=40, deadline=None)
@given(_layouts())
def test_no_plan_leaves_the_tray(layout: tuple[np.ndarray, np.ndarray, int]) -> None:
    pts, radii, seed = layout
    for method in METHODS:
        p = plan(method, pts, radii, TRAY, GRIPPER, _rng(seed))
        if p is None:
            continue
        # The dispatcher may cut the wall margin as a last resort; the fingers still stay inside.
        margin = MIN_WALL_MARGIN_M
        assert check_push(p, TRAY, margin, gripper=GRIPPER) is None
        widest = max(p.aperture_start_m, p.aperture_end_m)
        for xy, ap in ((p.start_xy_m, p.aperture_start_m), (p.end_xy_m, widest)):
            for x, y in footprint_corners(xy, p.direction, ap, GRIPPER):
                assert TRAY.contains_xy(x, y, margin - 1e-9)


def test_sim_outsweep_separates_a_touching_pair() -> None:
    """One short sim trial: two touching M6 nuts, one outsweep, and both become graspable."""
    # sim_backend first: it picks MuJoCo's headless GL backend before mujoco is imported.
    pytest.importorskip("sim_backend.world", reason="the sim world is not importable")
    from cell.app.experiments.singulation import SingulationBench, feasible_grasp
    from cell.runtime.motions import singulation_steps

    bench = SingulationBench(ROOT / "config" / "sim.yaml")
    # Corner to corner along x (yaw 0 puts the across-flats along y), one 1 mm to the side, so
    # about 0.5 mm apart: each one's fingers would land on the other. (Exactly corner to corner,
    # a finger's safety margin only touches the other's footprint: graspable or not by rounding.)
    bench.world.place_on_tray([("m6_nut", CX - R_NUT, CY, 0.0), ("m6_nut", CX + R_NUT, CY + 0.001, 0.0)])
    parts = bench.sense()
    assert len(parts) == 2
    assert all(feasible_grasp(parts, k, bench.tray, bench.gripper) is None for k in range(2))
    centres = np.array([p.xy_m for p in parts])
    radii = np.array([p.radius_m for p in parts])
    push = plan_outsweep(centres, radii, bench.tray, bench.gripper, _rng())
    assert push is not None and check_push(push, TRAY, default_margin_m(radii), gripper=GRIPPER) is None
    assert bench._run(singulation_steps(bench.cell, push, speeds=bench.speeds), "outsweep") == ""
    bench.cell.clock.advance(0.3)
    after = bench.sense()
    assert len(after) == 2, "a part left the tray"
    gap_m = float(np.linalg.norm(after[0].xy_m - after[1].xy_m)) - 2 * R_NUT
    assert gap_m > 0.008
    assert all(feasible_grasp(after, k, bench.tray, bench.gripper) is not None for k in range(2))


def test_sensing_counts_a_rolled_pin_as_lying_flat() -> None:
    """Pushed pins roll about their axis; they still lie flat and can be grasped (the first
    check, on the part frame's up axis, left rolled pins as "stuck" on an empty tray)."""
    pytest.importorskip("sim_backend.world", reason="the sim world is not importable")
    from cell.app.experiments.singulation import SingulationBench, feasible_grasp
    from cell.base.geometry import rot_z
    from sim_backend.scene import flat_rotation, quat_from_matrix

    bench = SingulationBench(ROOT / "config" / "sim.yaml")
    bench.world.place_on_tray([("pin_4x16", CX, CY, 0.3)])
    (pin,) = [s for s in bench.world.part_states() if s.container == "tray"]
    spec = bench.cell.library["pin_4x16"]
    roll = 1.2  # rad about the pin's long axis (world x before the yaw)
    c, s = math.cos(roll), math.sin(roll)
    rolled = np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]]) @ flat_rotation(spec)
    bench.world.put_part(pin.index, pin.position_m, np.array(quat_from_matrix(rot_z(0.3) @ rolled)))
    bench.world.step_for(0.3)
    (part,) = bench.sense()
    assert part.lying_flat
    assert feasible_grasp([part], 0, bench.tray, bench.gripper) is not None
    assert abs(math.remainder(part.yaw_rad - 0.3, math.pi)) < 0.05


def test_perception_trial_plans_its_pushes_from_the_segmentation() -> None:
    """A `--perception` trial on the sim: every look goes through the tray camera and the cell's
    perception, and each push is planned on the segmented centres of the look before it (which
    are not the true centres)."""
    pytest.importorskip("sim_backend.world", reason="the sim world is not importable")
    from cell.app.experiments.singulation import PERCEPTION, SingulationBench, budget_for, trial_specs

    bench = SingulationBench(ROOT / "config" / "sim.yaml")
    looks: list = []
    pushed_on: list[tuple[np.ndarray, list]] = []
    look, push_once = bench.look, bench._push_once

    def spy_look():  # type: ignore[no-untyped-def]
        seen = look()
        looks.append(seen)
        return seen

    def spy_push(spec, centres, radii, *rest):  # type: ignore[no-untyped-def]
        pushed_on.append((centres, [p.xy_m for p in bench.sense()]))
        return push_once(spec, centres, radii, *rest)

    bench.look, bench._push_once = spy_look, spy_push  # type: ignore[method-assign]
    (spec,) = trial_specs([2], 1, ["algorithm1"], 0, mode=PERCEPTION)
    result = bench.run_trial(spec, budget=budget_for(2))
    assert result.mode == PERCEPTION and result.looks == len(looks) >= 2
    assert result.actions >= 1 and pushed_on
    centres, truth = pushed_on[0]
    assert centres is looks[0].centres_xy_m  # the first look saw the cluster unsingulated
    # Close to the truth (the camera works), but not the truth: the planner got perception's view.
    gaps_m = [min(float(np.linalg.norm(c - t)) for t in truth) for c in centres]
    assert max(gaps_m) < 0.002 and min(gaps_m) > 1e-6
    assert result.picks + result.remaining + result.lost == 2


def test_perception_trial_repeats_on_one_bench() -> None:
    """The camera's noise restarts from the trial seed: a trial's record does not depend on the
    trials its worker ran before."""
    pytest.importorskip("sim_backend.world", reason="the sim world is not importable")
    from dataclasses import asdict

    from cell.app.experiments.singulation import PERCEPTION, SingulationBench, budget_for, trial_specs

    bench = SingulationBench(ROOT / "config" / "sim.yaml")
    specs = trial_specs([3], 1, ["baseline", "algorithm1"], 1, mode=PERCEPTION)
    first = [asdict(bench.run_trial(s, budget=budget_for(3))) for s in specs]
    again = asdict(bench.run_trial(specs[-1], budget=budget_for(3)))
    drop = {"wall_s"}
    assert {k: v for k, v in again.items() if k not in drop} == {
        k: v for k, v in first[-1].items() if k not in drop
    }


def _result(mode: str, method: str, size: int, trial: int, actions: int) -> object:
    from cell.app.experiments.singulation import TrialResult

    return TrialResult(method, size, trial, 100 + trial, mode, actions=actions, picks=size, looks=3)


def test_results_keep_each_modes_trials_and_the_report_shows_both(tmp_path: Path) -> None:
    """A ground-truth run and a perception run into one folder: trials.csv holds both, the summary
    has a block per mode with its targets, and the report's Fig. 7 section has both rows."""
    from cell.app.experiments.singulation import GROUND_TRUTH, PERCEPTION, read_csv, save_outputs
    from cell.app.report.document import render_markdown
    from cell.app.report.sections import _singulation_blocks

    def run(mode: str, actions: dict[str, int]) -> list:
        return [_result(mode, m, s, t, a * s) for s in (2, 10) for t in range(2) for m, a in actions.items()]

    truth = run(GROUND_TRUTH, {"baseline": 2, "outsweep": 1, "breakoff": 1, "algorithm1": 1})
    save_outputs(truth, tmp_path, 10.0, {"trials": 2})  # type: ignore[arg-type]
    seen = run(PERCEPTION, {"baseline": 3, "outsweep": 2, "breakoff": 2, "algorithm1": 1})
    summary = save_outputs(seen, tmp_path, 20.0, {"trials": 2})  # type: ignore[arg-type]
    rows = read_csv(tmp_path / "trials.csv")
    assert [r.mode for r in rows] == [GROUND_TRUTH] * len(truth) + [PERCEPTION] * len(seen)
    modes = summary["modes"]
    assert modes[GROUND_TRUTH]["wall_s"] == 10.0 and modes[PERCEPTION]["wall_s"] == 20.0
    assert modes[GROUND_TRUTH]["targets"]["a1_over_baseline_mean_ratio"] == 0.5
    assert modes[PERCEPTION]["targets"]["a1_over_baseline_mean_ratio"] == pytest.approx(0.333, abs=1e-3)
    assert modes[PERCEPTION]["perception_scoring"]["algorithm1"]["looks"] == 12
    md = render_markdown(_singulation_blocks(tmp_path))
    assert "| ground truth | algorithm1 | 2.0 | 10.0 |" in md
    assert "| perception (tray camera) | baseline | 6.0 | 30.0 |" in md
    assert "ground truth 0.50×" in md and "perception (tray camera) 0.33×" in md
    # Rerunning one mode replaces its trials and keeps the other's.
    save_outputs(truth[:4], tmp_path, 5.0)  # type: ignore[arg-type]
    again = read_csv(tmp_path / "trials.csv")
    assert sum(r.mode == GROUND_TRUTH for r in again) == 4 and sum(r.mode == PERCEPTION for r in again) == 16


def test_trials_written_before_the_modes_read_as_ground_truth(tmp_path: Path) -> None:
    from cell.app.experiments.singulation import GROUND_TRUTH, mode_summaries, read_csv

    path = tmp_path / "trials.csv"
    path.write_text(
        "method,size,trial,seed,actions,picks,pick_failures,lost,remaining,exhausted,stuck,policies,"
        "rejected_plans,useless_pushes,sim_s,wall_s\nbaseline,2,0,7,1,2,0,0,0,False,,baseline:1,0,0,9.5,0.8\n"
    )
    (row,) = read_csv(path)
    assert row.mode == GROUND_TRUTH and row.actions == 1 and row.looks == 0
    old = {"mean_actions": {"baseline": {"2": 1.0}}, "trials": 1}
    assert mode_summaries(old) == {GROUND_TRUTH: old}
