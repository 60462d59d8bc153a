"""Grasp detection on synthetic tray depth maps with known answers (no sim)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from cell.app.benchmarks import tray_setup_from_config
from cell.base.config import SafetyLimits
from cell.base.yaml_files import read_yaml
from perception.grasps import best_feasible, detect_grasps
from perception.part_types import synthetic_tray_frame
from perception.segmentation import segment


@pytest.fixture(scope="module")
def setup():
    return tray_setup_from_config()


def _frame_with(view, draw, height_m: float = 0.004):
    """A tray frame whose height map is `height_m` wherever `draw(mask)` paints 1."""
    mask = np.zeros((view.intrinsics.height, view.intrinsics.width), np.uint8)
    draw(mask)
    floor = view.floor_depth_m()
    depth = np.where(mask > 0, floor - height_m, floor).astype(np.float32)
    from cell.base.hal import RGBDFrame

    frame = RGBDFrame(np.zeros(depth.shape + (3,), np.uint8), depth, view.intrinsics, 0.0, "tray_camera")
    return frame, mask.astype(bool)


def _tray_centre_px(view):
    from cell.base.geometry import project_points

    uv = project_points(np.array([view.floor_center_m]), view.intrinsics, view.t_base_cam)[0]
    return float(uv[0]), float(uv[1])


def _angle_diff_deg(a_rad: float, b_rad: float) -> float:
    """Difference of two line directions, modulo 180°."""
    d = math.degrees(a_rad - b_rad) % 180.0
    return min(d, 180.0 - d)


@pytest.mark.parametrize("angle_deg", [0.0, 20.0, 45.0, 70.0, 112.0, 160.0])
def test_ellipse_theta_contacts_and_centre(setup, angle_deg: float) -> None:
    view, _, gripper, gcfg = setup
    cu, cv_ = _tray_centre_px(view)
    a_px, b_px = 16.0, 6.0
    frame, mask = _frame_with(
        view,
        lambda m: cv2.ellipse(m, ((cu, cv_), (2 * a_px, 2 * b_px), angle_deg), 1, -1),
    )
    seg = segment(frame, view)
    assert len(seg.instances) == 1
    (grasp,) = detect_grasps(frame, view, seg, gripper, gcfg)
    assert grasp.feasible, grasp.reason
    # The closing axis is perpendicular to the major axis (p · s1s2 = 0).
    assert _angle_diff_deg(grasp.theta_img_rad, math.radians(angle_deg + 90.0)) < 2.0
    assert math.hypot(grasp.center_px[0] - cu, grasp.center_px[1] - cv_) < 1.0
    s1, s2 = (np.array(s) for s in grasp.contacts_px)
    chord = s2 - s1
    major = np.array([math.cos(math.radians(angle_deg)), math.sin(math.radians(angle_deg))])
    assert abs(float(chord @ major)) / np.linalg.norm(chord) < math.sin(math.radians(2.0))
    # cv2 paints the boundary pixels too: the raster's minor width is 2b + 1.
    assert abs(np.linalg.norm(chord) - (2 * b_px + 1)) < 1.5
    # Both contacts lie on the drawn mask's boundary (within a pixel of its outline).
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    for s in (s1, s2):
        assert abs(cv2.pointPolygonTest(contours[0], (float(s[0]), float(s[1])), True)) <= 1.0
    # Eq. 4: θ = arccos(s1s2 · ι / |s1s2|) with s1s2 pointing towards +v.
    assert chord[1] >= 0
    assert grasp.theta_img_rad == pytest.approx(math.acos(chord[0] / np.linalg.norm(chord)), abs=1e-9)


@pytest.mark.parametrize("angle_deg", [10.0, 35.0, 90.0, 145.0])
def test_rectangle_theta_within_2_degrees(setup, angle_deg: float) -> None:
    view, _, gripper, gcfg = setup
    cu, cv_ = _tray_centre_px(view)
    box = cv2.boxPoints(((cu, cv_), (36.0, 10.0), angle_deg))
    frame, _ = _frame_with(view, lambda m: cv2.fillConvexPoly(m, np.round(box).astype(np.int32), 1))
    seg = segment(frame, view)
    (grasp,) = detect_grasps(frame, view, seg, gripper, gcfg)
    assert grasp.feasible, grasp.reason
    assert _angle_diff_deg(grasp.theta_img_rad, math.radians(angle_deg + 90.0)) < 2.0
    assert math.hypot(grasp.center_px[0] - cu, grasp.center_px[1] - cv_) < 1.0
    assert abs(math.dist(*grasp.contacts_px) - 11.0) < 1.5


def test_isolated_part_is_feasible_with_a_pose_on_it(setup) -> None:
    view, library, gripper, gcfg = setup
    x, y = view.floor_center_m[0] + 0.01, view.floor_center_m[1] - 0.02
    frame, _ = synthetic_tray_frame(view, [(library["m6_nut"], x, y, 0.3)])
    seg = segment(frame, view, library)
    grasps = detect_grasps(frame, view, seg, gripper, gcfg, library)
    best = best_feasible(grasps)
    assert best is not None and best.part_type == "m6_nut"
    assert math.hypot(best.pose.x - x, best.pose.y - y) < 0.0005
    assert best.pose.z == pytest.approx(view.floor_z_m - 0.0005)
    # Across the flats (10 mm) or at most across the corners (11.5 mm).
    assert 0.0095 <= best.width_m <= 0.0118
    assert best.open_aperture_m > best.width_m
    assert best.open_pressure_kpa < best.close_pressure_kpa


def _footprint_overlaps(grasp, mask: np.ndarray) -> bool:
    canvas = np.zeros(mask.shape, np.uint8)
    for corners in grasp.fingers_px:
        cv2.fillConvexPoly(canvas, np.round(corners).astype(np.int32), 1)
    return bool((canvas.astype(bool) & mask).any())


def test_touching_pins_have_no_feasible_grasp(setup) -> None:
    view, library, gripper, gcfg = setup
    x, y = view.floor_center_m[0], view.floor_center_m[1]
    pin = library["pin_4x16"]
    frame, _ = synthetic_tray_frame(view, [(pin, x, y, math.pi / 2), (pin, x + 0.004, y, math.pi / 2)])
    seg = segment(frame, view, library)
    assert len(seg.instances) == 2
    grasps = detect_grasps(frame, view, seg, gripper, gcfg, library)
    assert [g.feasible for g in grasps] == [False, False]
    assert all("touches" in g.reason for g in grasps)


def test_touching_nuts_no_finger_between_them(setup) -> None:
    view, library, gripper, gcfg = setup
    x, y = view.floor_center_m[0], view.floor_center_m[1]
    nut = library["m6_nut"]
    # Flat to flat along x: any finger between them would have to enter a zero gap.
    frame, _ = synthetic_tray_frame(view, [(nut, x, y, 0.0), (nut, x + 0.010, y, 0.0)])
    seg = segment(frame, view, library)
    assert len(seg.instances) == 2
    grasps = detect_grasps(frame, view, seg, gripper, gcfg, library)
    assert len(grasps) == 2
    # Only isolated parts survive (paper §III-C): a touching neighbour rules a part out, even
    # with the fingers along the seam; the PCA candidate would put a finger in the seam.
    assert not any(g.feasible for g in grasps)
    assert all("touches" in g.reason for g in grasps)


def test_a_near_part_turns_the_fingers_away(setup) -> None:
    view, library, gripper, gcfg = setup
    x, y = view.floor_center_m[0], view.floor_center_m[1]
    pin, nut = library["pin_4x16"], library["m5_nut"]
    # A nut 3 mm beside the pin's flank: the PCA grasp (across the pin) would land a finger on
    # it; turning does not help an elongated part, shifting along the pin does.
    frame, _ = synthetic_tray_frame(
        view, [(pin, x, y, 0.0), (nut, x + 0.005, y + 0.002 + 0.003 + 0.004, 0.0)]
    )
    seg = segment(frame, view, library)
    assert len(seg.instances) == 2
    pin_idx = next(i.index for i in seg.instances if i.part_type == "pin_4x16")
    (g,) = [g for g in detect_grasps(frame, view, seg, gripper, gcfg, library) if g.instance == pin_idx]
    assert g.feasible, g.reason
    assert not _footprint_overlaps(g, seg.labels == 1 - pin_idx)
    # Still across the pin (base y), shifted away from the nut (towards −x).
    assert abs(abs(g.yaw_rad) - math.pi / 2) < math.radians(35)
    assert g.pose.x < x - 0.001


def test_isolated_beats_crowded(setup) -> None:
    view, library, gripper, gcfg = setup
    x, y = view.floor_center_m[0], view.floor_center_m[1]
    nut = library["m5_nut"]
    placements = [(nut, x - 0.03, y, 0.0), (nut, x + 0.02, y, 0.0), (nut, x + 0.0285, y, 0.0)]
    frame, _ = synthetic_tray_frame(view, placements)
    seg = segment(frame, view, library)
    best = best_feasible(detect_grasps(frame, view, seg, gripper, gcfg, library))
    assert best is not None
    assert abs(best.pose.x - (x - 0.03)) < 0.001


def test_part_against_the_wall_is_infeasible(setup) -> None:
    view, library, gripper, gcfg = setup
    cx, cy, _ = view.floor_center_m
    spec = library["m5_nut"]
    x = cx + view.inner_size_m[0] / 2 - 0.0045  # nut flat 0.5 mm from the wall
    frame, _ = synthetic_tray_frame(view, [(spec, x, cy, 0.0)])
    seg = segment(frame, view, library)
    (grasp,) = detect_grasps(frame, view, seg, gripper, gcfg, library)
    # Closing along the wall (yaw ±90°) is fine; closing towards it is not.
    if grasp.feasible:
        assert abs(abs(grasp.yaw_rad) - math.pi / 2) < math.radians(35)
    else:
        assert "outside the tray" in grasp.reason


def test_pins_end_to_end_are_split_and_grasped_clear_of_each_other(setup) -> None:
    view, library, gripper, gcfg = setup
    x, y = view.floor_center_m[0], view.floor_center_m[1]
    pin = library["pin_4x16"]
    # End to end: one 32 mm rod in depth; the library's pin length tells it is two.
    frame, _ = synthetic_tray_frame(view, [(pin, x - 0.008, y, 0.0), (pin, x + 0.008, y, 0.0)])
    seg = segment(frame, view, library)
    assert [i.part_type for i in seg.instances] == ["pin_4x16", "pin_4x16"]
    # Touching end to end: neither is isolated.
    assert not any(g.feasible for g in detect_grasps(frame, view, seg, gripper, gcfg, library))


def test_foreign_object_is_never_feasible(setup) -> None:
    view, library, gripper, gcfg = setup
    cu, cv_ = _tray_centre_px(view)
    box = cv2.boxPoints(((cu, cv_), (60.0, 30.0), 20.0))
    frame, _ = _frame_with(view, lambda m: cv2.fillConvexPoly(m, np.round(box).astype(np.int32), 1), 0.003)
    seg = segment(frame, view, library)
    grasps = detect_grasps(frame, view, seg, gripper, gcfg, library)
    # Whether it stays one unknown blob or splits into part-sized pieces that touch, no grasp.
    assert grasps and not any(g.feasible for g in grasps)
    assert all(any(w in g.reason for w in ("no library part", "collides", "touches")) for g in grasps)


def test_pressure_map_monotonic_and_within_regulator_range(setup) -> None:
    view, library, gripper, gcfg = setup
    from pathlib import Path

    data = read_yaml(Path(__file__).resolve().parents[1] / "config" / "cell.yaml")
    safety = SafetyLimits.model_validate(data["safety"])
    cx, cy, _ = view.floor_center_m
    names = ["m3_nut", "m4_nut", "m5_nut", "m6_nut", "m8_nut"]
    placements = [(library[n], cx - 0.045 + 0.022 * k, cy, 0.0) for k, n in enumerate(names)]
    frame, _ = synthetic_tray_frame(view, placements)
    seg = segment(frame, view, library)
    grasps = [g for g in detect_grasps(frame, view, seg, gripper, gcfg, library) if g.feasible]
    assert len(grasps) == len(names)
    grasps.sort(key=lambda g: g.width_m)
    close = [g.close_pressure_kpa for g in grasps]
    opened = [g.open_pressure_kpa for g in grasps]
    assert all(b < a for a, b in zip(close, close[1:], strict=False))
    assert all(b < a for a, b in zip(opened, opened[1:], strict=False))
    for g in grasps:
        for p in (g.open_pressure_kpa, g.close_pressure_kpa):
            assert safety.pressure_min_kpa <= p <= safety.pressure_max_kpa
        # Linear through the calibration: the close pressure is the table's value at width − squeeze.
        assert g.close_pressure_kpa == pytest.approx(
            gripper.pressure_for_aperture(g.width_m - gcfg.squeeze_m)
        )
    widths = np.linspace(gripper.min_aperture_m, gripper.max_aperture_m, 50)
    pressures = [gripper.pressure_for_aperture(float(w)) for w in widths]
    assert all(b < a for a, b in zip(pressures, pressures[1:], strict=False))


def test_leaning_part_is_not_feasible(setup) -> None:
    view, library, gripper, gcfg = setup
    cx, cy, _ = view.floor_center_m
    frame, _ = synthetic_tray_frame(view, [(library["m6_washer"], cx, cy, 0.0)])
    # Lean the washer 20° about the base y axis (as if propped on a neighbour): its top rises
    # towards +x; the heights above the floor are what the camera would measure.
    seg_flat = segment(frame, view, library)
    (flat,) = detect_grasps(frame, view, seg_flat, gripper, gcfg, library)
    assert flat.feasible, flat.reason
    floor = view.floor_depth_m()
    on_part = frame.depth_m < floor - 1e-4
    u = np.arange(floor.shape[1])[None, :] - _tray_centre_px(view)[0]
    rise = np.tan(math.radians(20.0)) * (u * view.metres_per_pixel() + 0.006)
    depth = np.where(on_part, frame.depth_m - rise, floor).astype(np.float32)
    from cell.base.hal import RGBDFrame

    leaning = RGBDFrame(frame.color, depth, frame.intrinsics, 0.0)
    seg = segment(leaning, view, library)
    grasps = detect_grasps(leaning, view, seg, gripper, gcfg, library)
    assert grasps and not any(g.feasible for g in grasps)
    assert any("tilted" in g.reason for g in grasps), [g.reason for g in grasps]


def test_pose_from_xyz_yaw_closed_form_matches_the_generic_rotation() -> None:
    from cell.base.geometry import matrix_to_rotvec, pose_from_xyz_yaw, rot_z, yaw_of_pose

    for yaw in np.linspace(-4.0, 4.0, 161):
        pose = pose_from_xyz_yaw(0.1, 0.2, 0.3, float(yaw))
        generic = matrix_to_rotvec(rot_z(float(yaw)) @ np.diag([1.0, -1.0, -1.0]))
        np.testing.assert_allclose(pose.rotvec, generic, rtol=0, atol=1e-12)
        assert abs(math.remainder(yaw_of_pose(pose) - yaw, 2 * math.pi)) < 1e-9


def test_frame_obstacle_map_crops_equal_the_per_instance_crops(setup) -> None:
    from cell.app.benchmarks import scatter_parts
    from perception.grasp_obstacles import ObstacleMap, obstacle_crop
    from perception.grasps import GraspParams

    view, library, _, _ = setup
    frame, _ = synthetic_tray_frame(view, scatter_parts(view, library, 20, 3))
    seg = segment(frame, view, library)
    params = GraspParams()
    obstacles = ObstacleMap.build(seg, params)
    assert obstacles is not None and seg.instances
    for inst in seg.instances:
        for pad in (0, 5, 34):
            fast = obstacles.crop(inst, pad)
            assert fast is not None
            slow = obstacle_crop(inst, seg.labels, seg.height_m, seg.region, pad_px=pad, params=params)
            assert fast[1:] == slow[1:]
            np.testing.assert_array_equal(fast[0], slow[0])


def test_footprint_bits_equal_those_of_footprints_drawn_on_the_whole_map(setup, monkeypatch) -> None:
    """`Fingers.under` draws the footprints in their bounding box only and reads the map's bits by
    and-ing: the bits (and, when asked, the canvas) are those of the footprints drawn on the whole
    crop, on a crowded tray where fingers land on parts and off the floor."""
    from cell.app.benchmarks import scatter_parts
    from perception.grasp_fingers import Fingers

    view, library, gripper, gcfg = setup
    rng = np.random.default_rng(2)
    placements = [
        (p[0], p[1] + rng.normal(0, 0.004), p[2], p[3]) for p in scatter_parts(view, library, 40, 4)
    ]
    cx, cy, _ = view.floor_center_m
    wall_x = cx + view.inner_size_m[0] / 2 - 0.0045  # nuts 0.5 mm from the wall
    placements += [(library["m5_nut"], wall_x, cy + dy, 0.0) for dy in (-0.03, 0.0, 0.03)]
    frame, _ = synthetic_tray_frame(view, placements)
    seg = segment(frame, view, library)
    seen: list[int] = []
    drawn = Fingers.under

    def checked(self, fingers, whole=False):
        bits = drawn(self, fingers, whole)
        canvas = np.zeros(self.codes.shape, np.uint8)
        corners = [[(round((u - self.ox) * 4), round((v - self.oy) * 4)) for u, v in f] for f in fingers]
        cv2.fillPoly(canvas, np.array(corners, np.int32), 1, cv2.LINE_8, 2)
        assert bits == int(np.bitwise_or.reduce(self.codes[canvas > 0], initial=0))
        if whole:
            assert np.array_equal(self.canvas > 0, canvas > 0)
        seen.append(bits)
        return bits

    monkeypatch.setattr(Fingers, "under", checked)
    detect_grasps(frame, view, seg, gripper, gcfg, library)
    assert {0, 1} <= set(seen) and {2, 3} & set(seen)  # clear, on a part, off the floor


def test_grasp_eval_scores_masks_against_footprints_with_the_bore_filled() -> None:
    """The sim draws a washer as a ring; its footprint (what the segmentation reports, bores
    filled) is the disc, and a part seen through the bore stays that part's."""
    from cell.app.experiments.grasp_eval import _footprint

    gt = np.full((60, 60), -1, np.int32)
    cv2.circle(gt, (30, 30), 20, 0, thickness=-1)
    cv2.circle(gt, (30, 30), 10, -1, thickness=-1)  # the bore: tray seen through it
    gt[28:32, 28:32] = 1  # another part's corner showing in the bore
    foot = _footprint(gt, 0)
    disc = np.zeros_like(gt, np.uint8)
    cv2.circle(disc, (30, 30), 20, 1, thickness=-1)
    assert foot[30, 20] and foot[22, 30]  # bore pixels belong to the footprint
    assert not foot[29, 29] and not foot[0, 0]  # the other part's pixels and the tray outside do not
    assert foot.sum() == disc.sum() - 16
