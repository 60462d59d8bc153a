"""Depth segmentation and type classification on synthetic tray frames (no sim)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from cell.app.benchmarks import tray_setup_from_config
from cell.base.hal import RGBDFrame
from perception.part_types import PartClassifier, synthetic_tray_frame
from perception.segmentation import segment


@pytest.fixture(scope="module")
def setup():
    return tray_setup_from_config()


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_two_touching_discs_are_two_instances(setup) -> None:
    view, _, _, _ = setup
    floor = view.floor_depth_m()
    cu, cv_, r = 250, 240, 10
    discs = []
    for du in (-r, r):
        m = np.zeros(floor.shape, np.uint8)
        cv2.circle(m, (cu + du, cv_), r, 1, -1)
        discs.append(m.astype(bool))
    union = discs[0] | discs[1]
    depth = np.where(union, floor - 0.003, floor).astype(np.float32)
    frame = RGBDFrame(np.zeros(floor.shape + (3,), np.uint8), depth, view.intrinsics, 0.0)
    seg = segment(frame, view)
    assert len(seg.instances) == 2
    for disc in discs:
        best = max(_iou(seg.labels == i.index, disc) for i in seg.instances)
        assert best > 0.85


@pytest.mark.parametrize("yaw", [0.0, 1.0, math.pi / 2])
def test_rolled_pins_side_by_side_are_split_by_the_groove(setup, yaw: float) -> None:
    view, library, _, _ = setup
    x, y = view.floor_center_m[0], view.floor_center_m[1]
    pin = library["pin_4x16"]
    other = (pin, x + 0.004 * math.sin(yaw), y - 0.004 * math.cos(yaw), yaw)
    frame, gt = synthetic_tray_frame(view, [(pin, x, y, yaw), other])
    seg = segment(frame, view, library)
    assert len(seg.instances) == 2
    for k in range(2):
        assert max(_iou(seg.labels == i.index, gt == k) for i in seg.instances) > 0.85
    assert {i.part_type for i in seg.instances} == {"pin_4x16"}


def test_every_library_part_is_typed_and_located(setup) -> None:
    view, library, _, _ = setup
    cx, cy, _ = view.floor_center_m
    names = sorted(library)
    placements = [
        (library[n], cx - 0.045 + 0.03 * (k % 4), cy - 0.045 + 0.035 * (k // 4), 0.5 * k)
        for k, n in enumerate(names)
    ]
    frame, gt = synthetic_tray_frame(view, placements)
    seg = segment(frame, view, library)
    assert len(seg.instances) == len(names)
    for inst in seg.instances:
        k = int(np.bincount(gt[seg.labels == inst.index] + 1).argmax()) - 1
        spec, x, y, _ = placements[k]
        assert inst.part_type == spec.name
        assert inst.type_confidence > 0.5
        assert math.hypot(inst.centre_base_m[0] - x, inst.centre_base_m[1] - y) < 0.001
        # the synthetic frame draws each part in one of its resting poses (a spacer on its end)
        assert min(abs(inst.height_m - p.height_m) for p in spec.resting_poses) < 0.0006


def test_bores_are_filled_and_noise_is_ignored(setup) -> None:
    view, library, _, _ = setup
    cx, cy, _ = view.floor_center_m
    frame, gt = synthetic_tray_frame(view, [(library["m8_nut"], cx, cy, 0.2)])
    rng = np.random.default_rng(1)
    noisy = frame.depth_m + rng.normal(0.0, 0.0002, frame.depth_m.shape).astype(np.float32)
    frame = RGBDFrame(frame.color, noisy, frame.intrinsics, 0.0)
    seg = segment(frame, view, library)
    assert len(seg.instances) == 1
    (inst,) = seg.instances
    outline = np.zeros(gt.shape, np.uint8)
    contours, _ = cv2.findContours((gt == 0).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(outline, contours, -1, 1, -1)
    assert _iou(inst.full_mask(gt.shape), outline.astype(bool)) > 0.9
    assert inst.part_type == "m8_nut"


def test_classifier_rejects_a_shape_no_part_has(setup) -> None:
    _, library, _, _ = setup
    from perception.part_types import Descriptor

    clf = PartClassifier(library)
    assert clf.classify(Descriptor(30.0, 4.0, 4.0, 120.0)).part_type is None
    match = clf.classify(Descriptor(9.2, 8.0, 4.0, 55.4))
    assert match.part_type == "m5_nut" and match.confidence > 0.5


def test_an_occluded_pin_is_typed_from_its_width_and_height(setup) -> None:
    _, library, _, _ = setup
    from perception.part_types import Descriptor

    clf = PartClassifier(library)
    # The visible 11 mm of a 16 mm pin whose end lies under another part: as a whole silhouette
    # it is nearest the screw (12 mm long), but the screw's head would stand 5.5 mm high.
    fragment = Descriptor(11.4, 4.7, 3.6, 41.0)
    assert clf.classify(fragment).part_type != "pin_4x16"
    assert clf.classify(fragment, occluded=True).part_type == "pin_4x16"
    # Width and height are not relaxed: a covered nut is still not a pin.
    assert clf.classify(Descriptor(6.0, 6.0, 4.0, 30.0), occluded=True).part_type != "pin_4x16"


def test_occlusion_of_all_instances_at_once_equals_the_per_instance_test(setup) -> None:
    from scipy import ndimage

    from cell.app.benchmarks import scatter_parts
    from perception.segmentation import _occluded, _occluded_all

    view, library, _, _ = setup
    rng = np.random.default_rng(1)
    # Parts scattered densely enough to touch and overlap.
    placements = [
        (p[0], p[1] + rng.normal(0, 0.004), p[2], p[3]) for p in scatter_parts(view, library, 40, 2)
    ]
    frame, _ = synthetic_tray_frame(view, placements)
    seg = segment(frame, view, library)
    x0, y0, x1, y1 = seg.roi_px
    lab, h = seg.labels[y0:y1, x0:x1], seg.height_m[y0:y1, x0:x1]
    boxes = ndimage.find_objects(lab + 1)
    for tops in (
        [inst.height_m for inst in seg.instances],
        rng.uniform(0, 0.006, len(seg.instances)).tolist(),
    ):
        fast = _occluded_all(lab, h, tops)
        slow = [
            _occluded(lab[boxes[i]] == i, boxes[i], i, tops[i], h, lab) for i in range(len(seg.instances))
        ]
        assert fast == slow


def test_flooding_the_blobs_together_equals_flooding_each_alone(setup, monkeypatch) -> None:
    from cell.app.benchmarks import scatter_parts
    from perception import depth_instances

    view, library, _, _ = setup
    rng = np.random.default_rng(3)
    placements = [
        (p[0], p[1] + rng.normal(0, 0.004), p[2], p[3]) for p in scatter_parts(view, library, 40, 5)
    ]
    frame, _ = synthetic_tray_frame(view, placements)
    noisy = frame.depth_m + rng.normal(0.0, 0.0002, frame.depth_m.shape).astype(np.float32)
    frame = RGBDFrame(frame.color, noisy, frame.intrinsics, 0.0)
    together = segment(frame, view, library)
    flooded: list[int] = []

    def flood_each(lab, markers, dist, fg, blobs, boxed):
        for b, sl in boxed:
            inside = blobs[sl] == b
            one = depth_instances._flood(np.where(inside, markers[sl], 0), dist[sl], fg[sl] & inside)
            lab[sl][inside] = one[inside]
            flooded.append(b)

    monkeypatch.setattr(depth_instances, "_flood_blobs", flood_each)
    alone = segment(frame, view, library)
    assert len(flooded) > 3
    assert np.array_equal(together.labels, alone.labels)


@pytest.mark.parametrize("shape", [(120, 160), (400, 400)])  # 16- and 32-bit component labels
def test_only_small_enclosed_floor_patches_are_filled(shape: tuple[int, int]) -> None:
    from perception.depth_instances import _fill_small_holes

    fg = np.zeros(shape, bool)
    fg[20:60, 20:60] = True
    fg[35:45, 35:45] = False  # a bore: filled
    fg[20:60, 80:140] = True
    fg[25:55, 85:135] = False  # a ring around a patch larger than the limit: kept
    fg[0:10, 0:30] = True
    fg[0:5, 10:20] = False  # open to the border: kept
    filled = _fill_small_holes(fg, 200)
    assert filled[35:45, 35:45].all()
    assert not filled[25:55, 85:135].any() and not filled[0:5, 10:20].any()
    bore = np.zeros(shape, bool)
    bore[35:45, 35:45] = True
    assert np.array_equal(filled & ~fg, bore)


def test_blob_boxes_from_the_outer_borders_equal_the_full_scan(setup) -> None:
    """Components touching only at a corner, lying in another's hole, on the image border, one
    pixel wide: the boxes read off the outer borders are `ndimage.find_objects`'s."""
    from scipy import ndimage

    from perception.depth_instances import _blob_boxes

    rng = np.random.default_rng(4)
    masks = [
        rng.random((int(rng.integers(1, 50)), int(rng.integers(1, 50)))) < rng.uniform(0.05, 0.8)
        for _ in range(300)
    ]
    ring = np.zeros((30, 30), bool)
    ring[2:28, 2:28] = True
    ring[6:24, 6:24] = False
    ring[10:20, 10:20] = True  # an island in the ring's hole
    ring[0, 0] = ring[1, 1] = True  # corner to corner: one 8-connected component
    masks.append(ring)
    from cell.app.benchmarks import scatter_parts

    view, library, _, _ = setup
    frame, _ = synthetic_tray_frame(view, scatter_parts(view, library, 30, 1))
    masks.append(segment(frame, view, library).labels >= 0)
    for fg in masks:
        n, blobs = cv2.connectedComponents(fg.view(np.uint8), connectivity=8)
        assert _blob_boxes(fg, blobs, n - 1) == ndimage.find_objects(blobs)


def test_seed_pairs_and_part_numbers_equal_the_plain_loops() -> None:
    """The vectorised pairing of peaks within a blob and the numbering of the joined peaks give
    the pairs (in order) and numbers of the plain loops over the peaks."""
    from perception.depth_instances import _part_numbers, _same_blob_pairs, _UnionFind

    rng = np.random.default_rng(6)
    for _ in range(500):
        blob_of = rng.integers(0, int(rng.integers(1, 8)), int(rng.integers(1, 30)))
        by_blob: dict[int, list[int]] = {}
        for r, blob in enumerate(blob_of.tolist()):
            by_blob.setdefault(blob, []).append(r)
        pairs = [(a, b) for reps in by_blob.values() for i, a in enumerate(reps) for b in reps[i + 1 :]]
        pa, pb = _same_blob_pairs(blob_of)
        assert list(zip(pa.tolist(), pb.tolist(), strict=True)) == pairs
        n = blob_of.size + 1
        rep_id = np.arange(1, n)
        merged = [(int(a), int(b)) for a, b in rng.integers(1, n, (int(rng.integers(0, 6)), 2))]
        uf = _UnionFind(n)
        for a, b in merged:
            uf.union(a, b)
        expected = np.zeros(n, np.int32)
        roots: dict[int, int] = {}
        for i in rep_id.tolist():
            expected[i] = roots.setdefault(uf.find(i), len(roots) + 1)
        assert np.array_equal(_part_numbers(n, rep_id, merged), expected)


def test_steps_and_valleys_equal_the_masked_maps_made_with_numpy() -> None:
    """The cut finder masks the heights with OpenCV's masked copies: the same cuts as the heights
    masked with `np.where` (0 off the foreground for the dilation and closing, 1 for the erosion)."""
    from perception.depth_instances import _steps_and_valleys

    rng = np.random.default_rng(8)
    kernel = np.ones((3, 3), np.uint8)
    ellipse = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    for _ in range(20):
        shape = (int(rng.integers(5, 80)), int(rng.integers(5, 80)))
        h = rng.uniform(-0.001, 0.006, shape).astype(np.float32)
        fg = h > 0.0008
        masked = np.where(fg, h, np.float32(0.0))
        cut = cv2.dilate(masked, kernel) - h > 0.0012
        cut |= h - cv2.erode(np.where(fg, h, np.float32(1.0)), kernel) > 0.0012
        cut |= cv2.morphologyEx(masked, cv2.MORPH_CLOSE, ellipse) - h > 0.0006
        assert np.array_equal(_steps_and_valleys(h, fg, 0.0012, 0.0006), cut & fg)


def test_the_flood_visiting_the_pixels_left_equals_the_whole_image_dilation() -> None:
    """`_flood` turns to visiting only the pixels left to reach once they are few: every switch
    point (never, at once, the default) gives the labels of dilating the whole image each pass,
    with 16-bit and float labels."""
    from perception.depth_instances import _flood

    rng = np.random.default_rng(9)
    for k in range(150):
        shape = (int(rng.integers(1, 60)), int(rng.integers(1, 60)))
        fg = rng.random(shape) < rng.uniform(0.4, 0.98)
        # distances as in the tray: background all round the sheet
        dist = cv2.distanceTransform(np.pad(fg, 1).view(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
        markers = np.zeros(shape, np.int32)
        ys, xs = np.nonzero(fg)
        picked = rng.choice(ys.size, min(int(rng.integers(1, 7)), ys.size), replace=False) if ys.size else []
        markers[ys[picked], xs[picked]] = np.arange(1, len(picked) + 1) * (70_000 if k % 5 == 0 else 1)
        dense = _flood(markers, dist, fg, sparse_below_px=0)
        assert np.array_equal(_flood(markers, dist, fg), dense)
        assert np.array_equal(_flood(markers, dist, fg, sparse_below_px=10**9), dense)
