"""Instance and semantic segmentation of tray RGB-D frames, from depth.

The parts are small and metallic: their colour and highlights depend on the light, their depth
does not. Everything here works on the height above the tray floor:

1. foreground = height above `min_height_m`, inside the tray region less a 1 mm rim (the
   wall's foot); small enclosed floor patches (the bore of a nut or washer) are filled, so a
   mask is the part's outline;
2. height steps *between* foreground pixels (a part lying on another, touching parts of
   different heights) and grooves (two rolled pins side by side) cut the foreground into cores,
   inside blobs only;
3. the distance transform of the cores has one ridge or peak per part; peaks whose connecting
   line stays within `saddle_fraction` of the lower peak are one part (the ridge of a pin), the
   others seed a watershed (flooding the inverted distance level by level), which splits
   touching parts along their neck;
4. the part library arbitrates what depth alone cannot: pieces of one blob that match no part
   but whose union does are merged (a bolt's head stands higher than its shank, a cut the steps
   make), and a blob that matches no part is split by k-means into the fewest pieces that all
   match one (two nuts flat to flat leave no neck);
5. each instance gets descriptors (silhouette rectangle, area, height, tilt of its top) and a
   part type from `perception.part_types`.

Masks are stored as a crop (`Instance.mask`) at `Instance.bbox_px` = (x0, y0, width, height)
in full-frame pixels; `Instance.full_mask(shape)` expands one; `Segmentation.labels` is the
full-frame label image.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy import ndimage

from cell.base.geometry import pixel_to_plane
from cell.base.hal import RGBDFrame
from cell.base.parts import PartSpec
from perception.part_types import Descriptor, PartClassifier, TypeMatch
from perception.views import ContainerView

# Default part scale when no library is given: the smallest part the gripper is meant for.
_DEFAULT_MIN_WIDTH_M = 0.004
_DEFAULT_MIN_AREA_M2 = 20e-6
# A split of an unrecognised blob is accepted only when every piece fits a part this well.
_SPLIT_MAX_D2 = 4.0
# An instance is covered by another when at least this many of its neighbours' pixels along its
# outline stand this much above its top.
_OCCLUDER_ABOVE_M = 0.001
_MIN_OCCLUDER_PX = 4
# Pieces whose tops differ more than this are never merged into one part: the library's largest
# step within one part is a bolt's head over its shank (1.5 mm propped level, ~2.1 mm measured
# on a settled bolt, whose shank tilts down to the floor); a nut lying on a washer is two.
_MAX_MERGE_STEP_M = 0.0025
_SAME_TOP_M = 0.0008
# Pixels this close to a wall see the wall's foot (half a pixel of it reads ~1 mm high).
_RIM_M = 0.001


@dataclass(frozen=True)
class Instance:
    """One segmented part.

    Attributes:
        index: its label in `Segmentation.labels`.
        bbox_px: (x0, y0, width, height) of the mask crop in full-frame pixels.
        mask: bool crop (height × width of `bbox_px`), holes filled.
        contour_px: N×2 float (u, v) outer boundary in full-frame pixels.
        centroid_px: (u, v) of the mask.
        area_px: mask pixel count.
        height_m: maximum height above the tray floor (95th percentile, robust to noise).
        part_type: library name, or None when unrecognised or when no library was given.
        type_confidence: posterior of `part_type` over the library (0 when None).
        centre_base_m: (x, y, z) of the part's centre in the base frame: the centroid's ray
            intersected with the plane at half the part's height.
        tilt_rad: slope of the plane fitted to the heights inside the mask: about 0 for a
            flat-topped part lying flat, large for one leaning on another (only measured when
            `flat_top`; 0 for curved tops, where it would mean nothing: a rolled pin, a bolt).
        flat_top: the matched pose has a flat top (nut, washer, spacer on end), so `tilt_rad`
            tells whether it lies flat.
        occluded: another instance lies over its edge, so its silhouette is a lower bound of
            the part's (the type is classified accordingly).
        descriptor: the measured silhouette length, width, height and area (mm).
        match_distance2: scaled squared distance to the matched library pose (inf without
            a library); large values mean the instance may be several parts.
        central_moments_px: (mu20, mu02, mu11) of the mask (`cv2.moments`), which the grasp
            detector's PCA reuses; None when not measured.
        min_rect_px: (width, height, angle in degrees) of `cv2.minAreaRect` of the contour
            (they do not change with a shift by whole pixels), for the grasp detector; None
            when not measured.
    """

    index: int
    bbox_px: tuple[int, int, int, int]
    mask: np.ndarray
    contour_px: np.ndarray
    centroid_px: tuple[float, float]
    area_px: int
    height_m: float
    part_type: str | None
    type_confidence: float
    centre_base_m: tuple[float, float, float]
    descriptor: Descriptor
    match_distance2: float
    tilt_rad: float = 0.0
    flat_top: bool = False
    occluded: bool = False
    central_moments_px: tuple[float, float, float] | None = None
    min_rect_px: tuple[float, float, float] | None = None

    def full_mask(self, shape: tuple[int, int]) -> np.ndarray:
        """The mask as a full-frame bool image of `shape` (H, W)."""
        out = np.zeros(shape, bool)
        x0, y0, w, h = self.bbox_px
        out[y0 : y0 + h, x0 : x0 + w] = self.mask
        return out


@dataclass(frozen=True)
class Segmentation:
    """The instances of one tray frame.

    Attributes:
        labels: int32 H×W, −1 background, else the instance's index.
        instances: by index (`instances[i].index == i`).
        height_m: float32 H×W height above the floor (0 where depth is invalid or outside the
            tray's bounding box); the grasp detector's collision map.
        region: bool H×W, pixels on the tray floor inside the walls.
        roi_px: (x0, y0, x1, y1), set by `segment`: the bounding box of `region`, outside
            which `labels` is −1 and `height_m` 0, and inside which `labels == i` exactly on
            `instances[i].mask` (the grasp detector slices its maps from it); None when unknown.
    """

    labels: np.ndarray
    instances: list[Instance]
    height_m: np.ndarray
    region: np.ndarray
    roi_px: tuple[int, int, int, int] | None = None


@dataclass(frozen=True)
class _ViewCache:
    slope: np.ndarray  # z_base = depth * slope + origin_z, per pixel
    region: np.ndarray
    inner: np.ndarray  # the region less `_RIM_M` along the walls, where parts are looked for
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1 of the region


_CACHE: dict[tuple[object, ...], _ViewCache] = {}


def _view_cache(view: ContainerView) -> _ViewCache:
    key = (view.intrinsics, view.t_base_cam.tobytes(), view.floor_center_m, view.inner_size_m)
    cached = _CACHE.get(key)
    if cached is not None:
        return cached
    intr = view.intrinsics
    u = (np.arange(intr.width, dtype=np.float32) - intr.cx) / intr.fx
    v = (np.arange(intr.height, dtype=np.float32) - intr.cy) / intr.fy
    rot = view.t_base_cam[:3, :3]
    slope = (rot[2, 0] * u[None, :] + rot[2, 1] * v[:, None] + rot[2, 2]).astype(np.float32)
    region = view.region_mask()
    ys, xs = np.nonzero(region)
    bbox = (
        (0, 0, 0, 0) if xs.size == 0 else (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
    )
    if len(_CACHE) > 16:
        _CACHE.clear()
    cache = _ViewCache(slope, region, view.region_mask(_RIM_M), bbox)
    _CACHE[key] = cache
    return cache


def height_map_m(depth_m: np.ndarray, view: ContainerView) -> np.ndarray:
    """Height above the floor (float32 H×W) inside the bounding box of the container's floor,
    0 outside it and where depth is invalid; `ContainerView.height_above_floor_m` there, with
    the per-pixel rays cached."""
    cache = _view_cache(view)
    x0, y0, x1, y1 = cache.bbox
    out = np.zeros(depth_m.shape, np.float32)
    d = depth_m[y0:y1, x0:x1]
    z = d * cache.slope[y0:y1, x0:x1] + np.float32(view.t_base_cam[2, 3] - view.floor_z_m)
    out[y0:y1, x0:x1] = np.where(d > 0, z, 0.0)
    return out


def _fill_small_holes(fg: np.ndarray, max_hole_px: int) -> np.ndarray:
    """Fill background components (4-connected) of at most `max_hole_px` pixels that do not
    touch the image border. Label 1 (the first background pixel in raster order) is normally
    the background around everything, touching the border: then only the pixels of the other
    labels are counted and, when all of them are holes, filled with one comparison.
    (`connectedComponentsWithStats` costs 5× `connectedComponents` here; a full-image bincount
    and lookup more than the rest together.)"""
    n, lab = cv2.connectedComponents((~fg).view(np.uint8), connectivity=4)
    if n <= 2 and n > 1 and _touches_border(lab, 1):
        return fg
    border = np.zeros(n, bool)
    border[lab[0]] = border[lab[-1]] = border[lab[:, 0]] = border[lab[:, -1]] = True
    if n > 1 and border[1]:
        rest = lab[lab > 1]
        area = np.bincount(rest, minlength=n)
        inner = (area <= max_hole_px) & ~border
        inner[:2] = False
        if inner[2:].all():
            return fg | (lab > 1)
    else:
        area = np.bincount(lab.ravel(), minlength=n)
        inner = (area <= max_hole_px) & ~border
        inner[0] = False  # label 0 is the foreground itself
    if not inner.any():
        return fg
    return fg | inner[lab]


def _touches_border(lab: np.ndarray, label: int) -> bool:
    return bool(
        (lab[0] == label).any()
        or (lab[-1] == label).any()
        or (lab[:, 0] == label).any()
        or (lab[:, -1] == label).any()
    )


def _steps_and_valleys(h: np.ndarray, fg: np.ndarray, step_m: float, valley_m: float) -> np.ndarray:
    """Foreground pixels next to a foreground pixel more than `step_m` higher or lower (a height
    step), or more than `valley_m` below the 5×5 closing of the heights (the bottom of a groove
    narrower than ~2 mm)."""
    masked = np.where(fg, h, np.float32(0.0)).astype(np.float32, copy=False)
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(masked, kernel)
    lo = cv2.erode(np.where(fg, h, np.float32(1.0)).astype(np.float32, copy=False), kernel)
    ellipse = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (5, 5))
    closed = cv2.morphologyEx(masked, cv2.MORPH_CLOSE, ellipse)
    # In place (float32 throughout, as the expressions `hi - h > step_m` etc. compute).
    cut = np.subtract(hi, h, out=hi) > step_m
    cut |= np.subtract(h, lo, out=lo) > step_m
    cut |= np.subtract(closed, h, out=closed) > valley_m
    cut &= fg
    return cut


class _UnionFind:
    def __init__(self, n: int) -> None:
        self.parent = list(range(n))

    def find(self, i: int) -> int:
        while self.parent[i] != i:
            self.parent[i] = self.parent[self.parent[i]]
            i = self.parent[i]
        return i

    def union(self, a: int, b: int) -> None:
        self.parent[self.find(a)] = self.find(b)


def _seed_markers(
    dist: np.ndarray,
    blobs: np.ndarray,
    *,
    min_peak_px: float,
    max_pair_px: float,
    saddle_fraction: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """int32 marker image: one positive id per part seed, 0 elsewhere; and the rows and columns
    of its nonzero pixels (in `np.nonzero` order)."""
    k = max(3, 2 * int(round(min_peak_px)) + 1)
    local_max = cv2.dilate(dist, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    peaks = (dist >= local_max - 0.5) & (dist >= min_peak_px)
    n, peak_lab = cv2.connectedComponents(
        cv2.dilate(peaks.view(np.uint8), np.ones((3, 3), np.uint8)), connectivity=8
    )
    out = np.zeros(dist.shape, np.int32)
    if n <= 1:
        empty = np.zeros(0, np.intp)
        return out, empty, empty
    # The highest pixel of each peak plateau represents it (the peaks' own pixels only: a
    # few hundred of the crop's).
    ys, xs = np.nonzero(peaks)
    ids = peak_lab[ys, xs]
    vals = dist[ys, xs]
    order = np.lexsort((-vals, ids))
    first = np.r_[True, ids[order][1:] != ids[order][:-1]]
    sel = order[first]
    rep_id, rep_v = ids[sel], vals[sel]
    rep_xy = np.stack([xs[sel], ys[sel]], axis=1).astype(float)
    rep_blob = blobs[ys[sel], xs[sel]]
    uf = _UnionFind(n)
    by_blob: dict[int, list[int]] = {}
    for r, blob in enumerate(rep_blob.tolist()):
        by_blob.setdefault(blob, []).append(r)
    pairs = [(a, b) for reps in by_blob.values() for i, a in enumerate(reps) for b in reps[i + 1 :]]
    if pairs:
        # All pairs at once: the distance sampled at ceil(gap) + 1 points along each joining
        # line (`np.linspace(0, 1, steps)`'s values: i · 1/(steps − 1), the last exactly 1).
        pa, pb = np.array(pairs).T
        a_xy, b_xy = rep_xy[pa], rep_xy[pb]
        gap = np.hypot(a_xy[:, 0] - b_xy[:, 0], a_xy[:, 1] - b_xy[:, 1])
        near = np.nonzero(gap <= max_pair_px)[0]
        if near.size:
            steps = np.maximum(2, np.ceil(gap[near]).astype(int) + 1)
            starts = np.r_[0, np.cumsum(steps)[:-1]]
            group = np.repeat(np.arange(near.size), steps)
            i = np.arange(group.size) - starts[group]
            t = i * (1.0 / (steps - 1))[group]
            t[starts + steps - 1] = 1.0
            pts = a_xy[near][group] * (1 - t[:, None]) + b_xy[near][group] * t[:, None]
            along = dist[np.round(pts[:, 1]).astype(int), np.round(pts[:, 0]).astype(int)]
            lowest = np.minimum.reduceat(along, starts)
            lower = np.minimum(rep_v[pa[near]], rep_v[pb[near]])
            for q in np.nonzero(lowest >= saddle_fraction * lower)[0].tolist():
                uf.union(int(rep_id[pa[near[q]]]), int(rep_id[pb[near[q]]]))
    remap = np.zeros(n, np.int32)
    roots: dict[int, int] = {}
    for i in rep_id:
        r = uf.find(int(i))
        remap[i] = roots.setdefault(r, len(roots) + 1)
    out[ys, xs] = remap[ids]  # every id has a root: nonzero exactly at the peaks
    return out, ys, xs


def _flood(markers: np.ndarray, dist: np.ndarray, fg: np.ndarray) -> np.ndarray:
    """Marker-controlled watershed on the inverted distance, by flooding levels of 1 px.

    Seeds grow into the foreground from the highest distance level down; where two seeds meet
    at a neck the boundary follows the neck. (OpenCV's `watershed` ranks pixels by colour
    difference, not by the relief, so it does not cut at the saddle of a distance map.)
    """
    lab = markers.astype(np.float32)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    top = int(math.ceil(float(dist.max())))
    dist_fg = np.where(fg, dist, np.float32(-1.0))
    for level in range(top, -1, -1):
        allowed = (dist_fg >= level) & (lab == 0)
        left = np.count_nonzero(allowed)
        for _ in range(256):
            if not left:
                break
            # Allowed pixels take their largest 4-neighbour label; those with none stay 0, so
            # copying over all allowed pixels is the same as over the newly reached ones.
            np.copyto(lab, cv2.dilate(lab, cross), where=allowed)
            allowed &= lab == 0
            now = np.count_nonzero(allowed)
            if now == left:
                break
            left = now
    return lab.astype(np.int32)


def _assign(
    markers: np.ndarray,
    dist: np.ndarray,
    fg: np.ndarray,
    blobs: np.ndarray,
    boxes: list[tuple[slice, slice] | None] | None = None,
    seeded_at: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Label every foreground pixel with a seed: a blob with one seed is that part, a blob with
    several is flooded (in its own bounding box). `blobs` are the 8-connected components of
    `fg` (0 exactly off the foreground); `seeded_at`, when known, `np.nonzero(markers)`.
    Returns the labels and the blobs holding several seeds (ascending): the flood keeps every
    seed, so exactly the blobs of several labels."""
    n_blobs = int(blobs.max()) + 1
    sy, sx = np.nonzero(markers) if seeded_at is None else seeded_at  # seeds are sparse
    seed_ids = markers[sy, sx]
    stride = int(seed_ids.max(initial=0)) + 1
    keys = np.unique(blobs[sy, sx].astype(np.int64) * stride + seed_ids)
    pairs = np.stack([keys // stride, keys % stride], axis=1)
    seeds_per_blob = np.bincount(pairs[:, 0], minlength=n_blobs)
    blob_to_seed = np.zeros(n_blobs, np.int32)
    single = seeds_per_blob[pairs[:, 0]] == 1
    blob_to_seed[pairs[single, 0]] = pairs[single, 1]
    lab = blob_to_seed[blobs]  # blob 0 (off the foreground) maps to 0
    multi = np.nonzero(seeds_per_blob > 1)[0]
    if multi.size and boxes is None:
        boxes = ndimage.find_objects(blobs)
    for b in multi:
        sl = boxes[b - 1]
        inside = blobs[sl] == b
        flooded = _flood(np.where(inside, markers[sl], 0), dist[sl], fg[sl] & inside)
        lab[sl][inside] = flooded[inside]
    return lab, multi


def segment(
    frame: RGBDFrame,
    view: ContainerView,
    library: dict[str, PartSpec] | None = None,
    *,
    min_height_m: float = 0.0008,
    step_m: float = 0.0012,
    valley_m: float = 0.0006,
    saddle_fraction: float = 0.72,
    classifier: PartClassifier | None = None,
) -> Segmentation:
    """Segment the parts on a tray seen from above.

    Args:
        frame: aligned colour + depth; only depth is used.
        view: the tray camera's view of the manipulation tray.
        library: the part library, for the size scale and the type of each instance.
        min_height_m: a pixel this far above the floor is part of something.
        step_m: a height step this large between neighbouring foreground pixels separates
            two parts (an overlap, or touching parts of different heights).
        valley_m: a foreground pixel this far below the morphological closing of the height
            map lies in a groove between two parts (rolled pins side by side).
        saddle_fraction: two distance-transform peaks are one part when the distance along
            the line joining them stays above this fraction of the lower peak.
        classifier: a prebuilt classifier (built from `library` when None).

    Returns:
        The label image and the instances, indexed 0…n−1.
    """
    cache = _view_cache(view)
    full_h = height_map_m(frame.depth_m, view)
    shape = full_h.shape
    labels_full = np.full(shape, -1, np.int32)
    x0, y0, x1, y1 = cache.bbox
    if x1 <= x0 or y1 <= y0:
        return Segmentation(labels_full, [], full_h, cache.region)
    if classifier is None and library:
        classifier = PartClassifier(library)

    mpp = view.metres_per_pixel()
    min_width_m = classifier.min_width_mm() * 1e-3 if classifier else _DEFAULT_MIN_WIDTH_M
    min_area_m2 = classifier.min_area_mm2() * 1e-6 if classifier else _DEFAULT_MIN_AREA_M2
    # Largest bore to fill: 9 mm across (an M8 nut's is 8 mm; gaps between parts are rarely enclosed).
    max_hole_px = int(math.pi / 4 * (0.009 / mpp) ** 2)
    min_area_px = max(8, int(0.35 * min_area_m2 / mpp**2))

    h = full_h[y0:y1, x0:x1]
    region = cache.inner[y0:y1, x0:x1]
    # The median suppresses speckle for the foreground test; a groove between two rolled pins
    # can be one pixel wide, which the median would erase, so cuts read the raw heights.
    h_raw = h
    h = cv2.medianBlur(h, 3)
    full_h[y0:y1, x0:x1] = h
    fg_raw = (h > min_height_m) & region
    fg = _fill_small_holes(fg_raw, max_hole_px) & region
    # Steps and grooves only cut inside a blob: at its rim they would just notch the core.
    interior = cv2.erode(fg.view(np.uint8), np.ones((5, 5), np.uint8)).view(bool)
    cuts = _steps_and_valleys(h_raw, fg_raw, step_m, valley_m) & interior
    # A diagonal cut is only 8-connected: thicken it so a 4-connected flood cannot cross it.
    cuts = cv2.dilate(cuts.view(np.uint8), cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))).view(bool)
    core = fg & ~cuts
    dist = cv2.distanceTransform(core.view(np.uint8), cv2.DIST_L2, 3)
    n_blobs, blobs = cv2.connectedComponents(fg.view(np.uint8), connectivity=8)
    min_peak_px = max(1.5, 0.35 * min_width_m / mpp)
    markers, my, mx = _seed_markers(
        dist, blobs, min_peak_px=min_peak_px, max_pair_px=0.045 / mpp, saddle_fraction=saddle_fraction
    )
    # Foreground blobs without a seed (thin slivers) seed themselves.
    # Every blob label > 0 is foreground; those no seed lies in:
    unseeded = np.nonzero(np.bincount(blobs[my, mx], minlength=n_blobs)[1:] == 0)[0] + 1
    seeded_at: tuple[np.ndarray, np.ndarray] | None = (my, mx)
    if unseeded.size:
        seeded_at = None
        extra = np.isin(blobs, unseeded) & fg
        markers = np.where(extra, blobs + markers.max() + 1, markers).astype(np.int32)
        _, markers = np.unique(markers, return_inverse=True)
        markers = markers.reshape(fg.shape).astype(np.int32)

    blob_boxes = ndimage.find_objects(blobs)
    lab, multi_seed_blobs = _assign(markers, dist, fg, blobs, blob_boxes, seeded_at)

    # What the merge measured of the final labels of the blobs it looked at (blob-box crops).
    merged: dict[int, tuple[tuple[slice, slice], _Measure]] = {}
    if classifier is not None:
        _merge_by_library(lab, blobs, h, view, classifier, blob_boxes, multi_seed_blobs.tolist(), merged)

    # Pieces first (an unrecognised blob may split into several), then the label image, then
    # the instances: whether another part covers a piece's edge needs its neighbours' labels.
    pieces: list[tuple[tuple[slice, slice], np.ndarray, _Measure]] = []
    # The match without occlusion of each unsplit piece, which `_describe` reuses.
    plain_matches: dict[int, TypeMatch | None] = {}
    for seed, sl in enumerate(_label_boxes(lab, blobs, blob_boxes, multi_seed_blobs), start=1):
        if sl is None:
            continue
        sub = lab[sl] == seed
        area = int(sub.sum())
        if area < min_area_px:
            continue
        known = merged.get(seed)
        if known is None:
            measure = _measure(sub, sl, h, view)
        else:  # the same pixels, measured in the blob's box: only the contour's origin moves
            blob_sl, measure = known
            shift = (blob_sl[1].start - sl[1].start, blob_sl[0].start - sl[0].start)
            measure = replace(measure, contour_px=measure.contour_px + np.array(shift, np.int32))
        plain = classifier.classify(measure.desc) if classifier is not None else None
        if plain is not None and plain.part_type is None and area >= 2 * min_area_px:
            split = _split_by_library(sub, sl, h, view, classifier, min_area_px)
            if split is not None:
                pieces.extend(split)
                continue
        pieces.append((sl, sub, measure))
        plain_matches[len(pieces) - 1] = plain
    crop_labels = labels_full[y0:y1, x0:x1]  # a view: filled in place
    for idx, (sl, sub, _) in enumerate(pieces):
        crop_labels[sl][sub] = idx
    covered = _occluded_all(crop_labels, h, [m.height_m for _, _, m in pieces]) if classifier else None
    instances = [
        _describe(
            idx,
            sub,
            sl,
            measure,
            h,
            crop_labels,
            x0,
            y0,
            view,
            classifier,
            covered[idx] if covered else None,
            plain_matches.get(idx),
        )
        for idx, (sl, sub, measure) in enumerate(pieces)
    ]
    return Segmentation(labels_full, instances, full_h, cache.region, cache.bbox)


def _label_boxes(
    lab: np.ndarray, blobs: np.ndarray, blob_boxes: list[tuple[slice, slice] | None], multi: np.ndarray
) -> list[tuple[slice, slice] | None]:
    """`ndimage.find_objects(lab)` from the blobs' boxes: a blob of one seed is that label's
    box; the labels of the blobs of several seeds are boxed in their blob's box only (`lab` is
    `_assign`'s, merged in those blobs). Falls back to the full scan if a label is in two blobs."""
    n = int(lab.max())
    boxes: list[tuple[slice, slice] | None] = [None] * n
    multi_set = set(multi.tolist())
    for b, sl in enumerate(blob_boxes, start=1):
        if sl is None or b in multi_set:
            continue
        label = int(lab[sl][blobs[sl] == b][0])
        if label <= 0 or boxes[label - 1] is not None:
            return ndimage.find_objects(lab, max_label=n)
        boxes[label - 1] = sl
    for b in multi_set:
        sl = blob_boxes[b - 1]
        assert sl is not None
        inner = ndimage.find_objects(np.where(blobs[sl] == b, lab[sl], 0), max_label=n)
        oy, ox = sl[0].start, sl[1].start
        for i, box in enumerate(inner):
            if box is None:
                continue
            if boxes[i] is not None:
                return ndimage.find_objects(lab, max_label=n)
            boxes[i] = (
                slice(box[0].start + oy, box[0].stop + oy),
                slice(box[1].start + ox, box[1].stop + ox),
            )
    return boxes


def _merge_by_library(
    lab: np.ndarray,
    blobs: np.ndarray,
    h_crop: np.ndarray,
    view: ContainerView,
    classifier: PartClassifier,
    boxes: list[tuple[slice, slice] | None] | None = None,
    multi: list[int] | None = None,
    measures: dict[int, tuple[tuple[slice, slice], _Measure]] | None = None,
) -> None:
    """Merge (in place) touching seeds of one blob when their union matches a part well and
    better than the two pieces do together: a bolt's head stands higher than its shank, a step
    the segmentation cuts at (the shank alone looks like a screw, the head like a nut on its side).

    `measures`, when given, receives for each label left in those blobs its blob's box and the
    `_measure` of its final pixels in that box."""
    if multi is None:  # the blobs of several labels
        seeded = lab > 0
        stride = int(lab.max()) + 1
        keys = np.unique(blobs[seeded].astype(np.int64) * stride + lab[seeded])
        blob_of = keys // stride
        multi = [b for b in np.unique(blob_of) if (blob_of == b).sum() > 1]
    if not multi:
        return
    if boxes is None:
        boxes = ndimage.find_objects(blobs)
    kernel = np.ones((3, 3), np.uint8)

    def fit(mask: np.ndarray, sl: tuple[slice, slice]) -> tuple[float, float, _Measure]:
        """Squared distance to the best common pose (inf when no part matches), the top, and
        the measure."""
        measure = _measure(mask, sl, h_crop, view)
        match = classifier.classify(measure.desc, common_only=True)
        return (match.distance2 if match.part_type is not None else math.inf), measure.height_m, measure

    for b in multi:
        sl = boxes[int(b) - 1]
        sub = lab[sl]
        in_blob = blobs[sl] == b
        seeds = [int(v) for v in np.unique(sub[in_blob]) if v > 0]
        masks = {v: sub == v for v in seeds}
        fits = {v: fit(masks[v], sl) for v in seeds}
        d2 = {v: f[0] for v, f in fits.items()}
        top = {v: f[1] for v, f in fits.items()}
        measured = {v: f[2] for v, f in fits.items()}
        if len(seeds) > 2 and any(math.isinf(d2[v]) for v in seeds):
            # A part cut into several pieces (a bolt's head split in two, plus its shank).
            steps_m = max(top.values()) - min(top.values())
            if steps_m <= _MAX_MERGE_STEP_M:
                whole_d2, _, whole = fit(in_blob, sl)
                if whole_d2 <= _SPLIT_MAX_D2:
                    sub[in_blob] = seeds[0]
                    if measures is not None:
                        measures[seeds[0]] = (sl, whole)
                    continue
        # Best merge first (the largest gain over the pieces apart), until none gains.
        while len(seeds) > 1:
            best: tuple[float, int, int, float, float, _Measure] | None = None
            for a, c in [(a, c) for i, a in enumerate(seeds) for c in seeds[i + 1 :]]:
                if abs(top[a] - top[c]) > _MAX_MERGE_STEP_M:
                    continue
                if not (cv2.dilate(masks[a].view(np.uint8), kernel).view(bool) & masks[c]).any():
                    continue
                union, union_top, union_measure = fit(masks[a] | masks[c], sl)
                if math.isinf(d2[a] + d2[c]) and abs(top[a] - top[c]) <= _SAME_TOP_M and math.isinf(union):
                    # Two unrecognised fragments at one height: pieces of one part (a bolt's
                    # head cut in two) before they join what completes them.
                    gain, union = 0.5e6, math.inf
                else:
                    gain = min(d2[a] + d2[c], 1e6) - union
                    if union > _SPLIT_MAX_D2:
                        continue
                if gain > 0 and (best is None or gain > best[0]):
                    best = (gain, a, c, union, union_top, union_measure)
            if best is None:
                break
            _, a, c, d2[a], top[a], measured[a] = best
            sub[masks[c]] = a
            masks[a] = masks[a] | masks.pop(c)
            seeds.remove(c)
        if measures is not None:
            measures.update((v, (sl, measured[v])) for v in seeds)


def _split_by_library(
    sub: np.ndarray,
    sl: tuple[slice, slice],
    h_crop: np.ndarray,
    view: ContainerView,
    classifier: PartClassifier,
    min_area_px: int,
) -> list[tuple[tuple[slice, slice], np.ndarray, _Measure]] | None:
    """Split a blob that matches no library part into k = 2, 3, … pieces (k-means on pixel
    coordinates) and accept the smallest k whose every piece matches a part. Same-height parts
    touching along a straight flank (two nuts flat to flat) leave no neck in the distance
    transform; the library's sizes still tell how many there are."""
    ys, xs = np.nonzero(sub)
    pts = np.stack([xs, ys], axis=1).astype(np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 20, 0.2)
    cv2.setRNGSeed(0)
    for k in range(2, min(6, ys.size // min_area_px) + 1):
        _, assign, _ = cv2.kmeans(pts, k, None, criteria, 2, cv2.KMEANS_PP_CENTERS)
        assign = assign.ravel()
        out = []
        for j in range(k):
            sel = assign == j
            py, px = ys[sel], xs[sel]
            piece_sl = (
                slice(sl[0].start + int(py.min()), sl[0].start + int(py.max()) + 1),
                slice(sl[1].start + int(px.min()), sl[1].start + int(px.max()) + 1),
            )
            piece = np.zeros((int(py.max() - py.min()) + 1, int(px.max() - px.min()) + 1), bool)
            piece[py - py.min(), px - px.min()] = True
            measure = _measure(piece, piece_sl, h_crop, view)
            match = classifier.classify(measure.desc, common_only=True)
            if match.part_type is None or match.distance2 > _SPLIT_MAX_D2:
                break
            out.append((piece_sl, piece, measure))
        else:
            return out
    return None


def _tilt_rad(sub: np.ndarray, h_sub: np.ndarray, m_per_px: float) -> float:
    """Tilt of the least-squares plane through the heights of the mask's interior (sums from
    image moments: the plane's slopes solve the 2×2 normal equations of the centred pixels)."""
    inner = cv2.erode(sub.view(np.uint8), np.ones((5, 5), np.uint8))
    shape_m = cv2.moments(inner, binaryImage=True)
    n = shape_m["m00"]
    if n < 6:
        return 0.0
    height_m = cv2.moments(np.where(inner > 0, h_sub, 0.0).astype(np.float32))
    suu, svv, suv = shape_m["mu20"], shape_m["mu02"], shape_m["mu11"]
    det = suu * svv - suv * suv
    if det <= 1e-9:
        return 0.0
    suz = height_m["m10"] - shape_m["m10"] / n * height_m["m00"]
    svz = height_m["m01"] - shape_m["m01"] / n * height_m["m00"]
    a = (svv * suz - suv * svz) / det
    b = (suu * svz - suv * suz) / det
    return math.atan(math.hypot(a, b) / m_per_px)


@dataclass(frozen=True)
class _Measure:
    """What one mask piece measures: the classifier's descriptor and its parts."""

    desc: Descriptor
    height_m: float
    m_per_px: float
    contour_px: np.ndarray  # in crop pixels (relative to the piece's slice)
    min_rect_px: tuple[float, float, float]  # cv2.minAreaRect's width, height, angle (deg)


def _measure(sub: np.ndarray, sl: tuple[slice, slice], h_crop: np.ndarray, view: ContainerView) -> _Measure:
    heights = h_crop[sl][sub]
    k = int(0.95 * (heights.size - 1))
    height = float(np.partition(heights, k)[k])
    contours, _ = cv2.findContours(sub.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contour = max(contours, key=len).reshape(-1, 2)
    (_, _), (rw, rh), rect_angle_deg = cv2.minAreaRect(contour)
    # Pixel scale at the part's mid-height plane (the silhouette's widest section for most parts).
    cam_above_floor_m = view.t_base_cam[2, 3] - view.floor_z_m
    m_per_px = (cam_above_floor_m - height / 2.0) / view.intrinsics.fx
    mm_per_px = m_per_px * 1e3
    # minAreaRect spans pixel centres: a silhouette is one pixel longer and wider.
    desc = Descriptor(
        length_mm=(max(rw, rh) + 1.0) * mm_per_px,
        width_mm=(min(rw, rh) + 1.0) * mm_per_px,
        height_mm=height * 1e3,
        area_mm2=heights.size * mm_per_px**2,
    )
    return _Measure(desc, height, m_per_px, contour, (rw, rh, rect_angle_deg))


def _occluded(
    sub: np.ndarray, sl: tuple[slice, slice], idx: int, top_m: float, h_crop: np.ndarray, labels: np.ndarray
) -> bool:
    """Whether another instance lies over this one's edge: enough of its pixels along the
    outline stand higher than this part's top."""
    y0, x0 = max(sl[0].start - 1, 0), max(sl[1].start - 1, 0)
    y1, x1 = min(sl[0].stop + 1, labels.shape[0]), min(sl[1].stop + 1, labels.shape[1])
    lab = labels[y0:y1, x0:x1]
    own = (lab == idx).astype(np.uint8)
    ring = cv2.dilate(own, np.ones((3, 3), np.uint8)).astype(bool) & (lab >= 0) & (own == 0)
    return int((h_crop[y0:y1, x0:x1][ring] > top_m + _OCCLUDER_ABOVE_M).sum()) >= _MIN_OCCLUDER_PX


_NEIGHBOURS_8 = np.array([(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx])


def _occluded_all(labels: np.ndarray, h_crop: np.ndarray, tops_m: list[float]) -> list[bool]:
    """`_occluded` of every instance at once: the pixels of other instances 8-adjacent to each
    instance's outline (each counted once per instance), compared with its top + the margin in
    float32 as `_occluded`'s array comparison does."""
    n = len(tops_m)
    if n == 0:
        return []
    hgt, wid = labels.shape
    lab16 = (labels + 1).astype(np.uint16)
    kernel = np.ones((3, 3), np.uint8)
    # Pixels whose 3×3 neighbourhood holds another label (a superset of the outlines that
    # touch another instance).
    edge = (cv2.dilate(lab16, kernel) != cv2.erode(lab16, kernel)) & (labels >= 0)
    ys, xs = np.nonzero(edge)
    if ys.size == 0:
        return [False] * n
    qy = ys[:, None] + _NEIGHBOURS_8[None, :, 0]
    qx = xs[:, None] + _NEIGHBOURS_8[None, :, 1]
    own = np.broadcast_to(labels[ys, xs][:, None], qy.shape)
    inside = (qy >= 0) & (qy < hgt) & (qx >= 0) & (qx < wid)
    qy, qx, own = qy[inside], qx[inside], own[inside]
    other = labels[qy, qx]
    keep = (other >= 0) & (other != own)
    if not keep.any():
        return [False] * n
    size = hgt * wid
    pairs = np.unique(own[keep].astype(np.int64) * size + (qy[keep] * wid + qx[keep]))
    inst, pix = pairs // size, pairs % size
    limit = (np.asarray(tops_m) + _OCCLUDER_ABOVE_M).astype(np.float32)
    high = h_crop.ravel()[pix] > limit[inst]
    return (np.bincount(inst[high], minlength=n) >= _MIN_OCCLUDER_PX).tolist()


def _describe(
    idx: int,
    sub: np.ndarray,
    sl: tuple[slice, slice],
    measure: _Measure,
    h_crop: np.ndarray,
    labels: np.ndarray,
    x0: int,
    y0: int,
    view: ContainerView,
    classifier: PartClassifier | None,
    occluded: bool | None = None,
    plain_match: TypeMatch | None = None,
) -> Instance:
    oy, ox = sl[0].start, sl[1].start
    moments = cv2.moments(sub.view(np.uint8), binaryImage=True)
    cu = moments["m10"] / moments["m00"] + ox + x0
    cv_ = moments["m01"] / moments["m00"] + oy + y0
    height = measure.height_m
    flat_top = False
    if classifier is not None:
        if occluded is None:
            occluded = _occluded(sub, sl, idx, height, h_crop, labels)
        if occluded or plain_match is None:
            match = classifier.classify(measure.desc, occluded=occluded)
        else:  # the same call, made for the piece already
            match = plain_match
        part_type, conf, d2 = match.part_type, match.confidence, match.distance2
        flat_top = match.expected is not None and match.expected.flat_top
    else:
        occluded = False
        part_type, conf, d2 = None, 0.0, math.inf
    centre = pixel_to_plane(cu, cv_, view.floor_z_m + height / 2.0, view.intrinsics, view.t_base_cam)
    return Instance(
        tilt_rad=_tilt_rad(sub, h_crop[sl], measure.m_per_px) if flat_top else 0.0,
        flat_top=flat_top,
        occluded=occluded,
        index=idx,
        bbox_px=(ox + x0, oy + y0, sub.shape[1], sub.shape[0]),
        mask=sub,
        contour_px=measure.contour_px.astype(float) + (ox + x0, oy + y0),
        centroid_px=(cu, cv_),
        area_px=int(moments["m00"]),
        height_m=height,
        part_type=part_type,
        type_confidence=conf,
        centre_base_m=(float(centre[0]), float(centre[1]), float(centre[2])),
        descriptor=measure.desc,
        match_distance2=d2,
        central_moments_px=(moments["mu20"], moments["mu02"], moments["mu11"]),
        min_rect_px=measure.min_rect_px,
    )
