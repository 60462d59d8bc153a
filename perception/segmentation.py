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
5. each instance gets descriptors (silhouette rectangle and area as seen straight from above:
   each outline pixel is taken back to the height it measured, so a tall part away from the
   camera's axis does not grow by its side walls; height; tilt of its top) and a part type from
   `perception.part_types`.

Steps 1–3 use depth alone and live in `perception.depth_instances`; this module adds the
library's merges and splits (4) and the descriptors and types (5).

Masks are stored as a crop (`Instance.mask`) at `Instance.bbox_px` = (x0, y0, width, height)
in full-frame pixels; `Instance.full_mask(shape)` expands one; `Segmentation.labels` is the
full-frame label image.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from cell.base.geometry import pixel_to_plane
from cell.base.hal import RGBDFrame
from cell.base.parts import PartSpec
from perception.depth_instances import (
    DepthInstances,
    depth_instances,
    height_map_m,
    label_boxes,
    set_pixels,
    view_cache,
)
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
# step within one part is a bolt's head over its shank (more than the head's own step on a settled
# bolt, whose shank tilts down to the floor); a nut lying on a washer is two.
_MAX_MERGE_STEP_M = 0.0025
_SAME_TOP_M = 0.0008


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
        frame: aligned colour + depth; colour only tells what a depth hole hides.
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
    cache = view_cache(view)
    full_h = height_map_m(frame.depth_m, view, frame.color)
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
    min_area_px = max(8, int(0.35 * min_area_m2 / mpp**2))
    found = depth_instances(
        full_h,
        cache.inner,
        cache.bbox,
        mpp,
        min_width_m,
        min_height_m=min_height_m,
        step_m=step_m,
        valley_m=valley_m,
        saddle_fraction=saddle_fraction,
    )
    h = found.h
    pieces, plain_matches = _pieces(found, view, classifier, min_area_px)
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


def _pieces(
    found: DepthInstances, view: ContainerView, classifier: PartClassifier | None, min_area_px: int
) -> tuple[list[tuple[tuple[slice, slice], np.ndarray, _Measure]], dict[int, TypeMatch | None]]:
    """Step 4: the library's merges and splits of the depth labels, as (box, mask, measure) pieces
    in label order, and the match without occlusion of each unsplit piece (by piece index)."""
    lab, blobs, blob_boxes, h = found.lab, found.blobs, found.blob_boxes, found.h
    multi_seed_blobs = found.multi_seed_blobs
    # What the merge measured of the final labels of the blobs it looked at (blob-box crops).
    merged: dict[int, tuple[tuple[slice, slice], _Measure]] = {}
    if classifier is not None:
        _merge_by_library(
            lab,
            blobs,
            h,
            view,
            classifier,
            blob_boxes,
            multi_seed_blobs.tolist(),
            merged,
            found.multi_blob_seeds,
        )

    # Pieces first (an unrecognised blob may split into several), then (in `segment`) the label
    # image, then the instances: whether another part covers a piece's edge needs its neighbours' labels.
    pieces: list[tuple[tuple[slice, slice], np.ndarray, _Measure]] = []
    # The match without occlusion of each unsplit piece, which `_describe` reuses.
    plain_matches: dict[int, TypeMatch | None] = {}
    for seed, sl in enumerate(label_boxes(lab, blobs, blob_boxes, multi_seed_blobs), start=1):
        if sl is None:
            continue
        sub = lab[sl] == seed
        area = np.count_nonzero(sub)
        if area < min_area_px:
            continue
        known = merged.get(seed)
        if known is None:
            measure = _measure(sub, sl, h, view)
        else:  # the same pixels, measured in the blob's box: only the contour's origin moves
            blob_sl, measure = known
            shift = np.array((blob_sl[1].start - sl[1].start, blob_sl[0].start - sl[0].start), np.int32)
            contour = measure.contour_px + shift
            measure = _Measure(measure.desc, measure.height_m, measure.m_per_px, contour, measure.min_rect_px)
        plain = classifier.classify(measure.desc) if classifier is not None else None
        if plain is not None and plain.part_type is None and area >= 2 * min_area_px:
            split = _split_by_library(sub, sl, h, view, classifier, min_area_px)
            if split is not None:
                pieces.extend(split)
                continue
        pieces.append((sl, sub, measure))
        plain_matches[len(pieces) - 1] = plain
    return pieces, plain_matches


def _merge_by_library(
    lab: np.ndarray,
    blobs: np.ndarray,
    h_crop: np.ndarray,
    view: ContainerView,
    classifier: PartClassifier,
    boxes: list[tuple[slice, slice] | None] | None = None,
    multi: list[int] | None = None,
    measures: dict[int, tuple[tuple[slice, slice], _Measure]] | None = None,
    seeds_of: dict[int, list[int]] | None = None,
) -> None:
    """Merge (in place) touching seeds of one blob when their union matches a part well and
    better than the two pieces do together: a bolt's head stands higher than its shank, a step
    the segmentation cuts at (the shank alone looks like a screw, the head like a nut on its side).

    1. `_multi_seed_blobs`: the blobs of several seeds (unless `multi` lists them);
    2. per blob, `_library_fit` of each seed;
    3. `_merge_whole`: a part cut into several pieces (more than two, one of them matching no
       part, tops within `_MAX_MERGE_STEP_M`) becomes one when the whole blob matches a part;
    4. otherwise `_merge_pairs`: the best merge of two touching pieces first, until none gains.

    `measures`, when given, receives for each label left in those blobs its blob's box and the
    `_measure` of its final pixels in that box; `seeds_of`, when given, holds each blob's seeds
    (ascending; found in the labels otherwise)."""
    if multi is None:
        multi = _multi_seed_blobs(lab, blobs)
    if not multi:
        return
    if boxes is None:
        boxes = ndimage.find_objects(blobs)
    fit = functools.partial(_library_fit, h_crop=h_crop, view=view, classifier=classifier)
    for b in multi:
        sl = boxes[int(b) - 1]
        sub = lab[sl]
        in_blob = blobs[sl] == b
        if seeds_of is None:
            seeds = [int(v) for v in np.unique(sub[in_blob]) if v > 0]
        else:
            seeds = list(seeds_of[int(b)])
        masks = {v: sub == v for v in seeds}
        h_box = h_crop[sl]
        heights = {v: h_box[masks[v]] for v in seeds}
        top = {v: _top_m(heights[v]) for v in seeds}
        fits = _PieceFits(masks, sl, fit)
        fits.reuse({v: (heights[v], top[v]) for v in seeds})
        if _merge_whole(sub, in_blob, sl, seeds, top, fits.d2, fit, measures):
            continue
        d2 = {v: fits.d2(v) for v in seeds}
        measured = {v: fits.measure(v) for v in seeds}
        _merge_pairs(sub, sl, seeds, masks, d2, top, measured, fit)
        if measures is not None:
            measures.update((v, (sl, measured[v])) for v in seeds)


class _PieceFits:
    """The `_library_fit` of each seed's piece of one blob, made when first asked for: a blob
    merged whole needs the fit of one unrecognised piece only."""

    def __init__(
        self,
        masks: dict[int, np.ndarray],
        sl: tuple[slice, slice],
        fit: Callable[..., tuple[float, float, _Measure]],
    ) -> None:
        self._masks, self._sl, self._fit = masks, sl, fit
        self._known: dict[int, tuple[np.ndarray, float]] | None = None
        self._done: dict[int, tuple[float, float, _Measure]] = {}

    def reuse(self, known: dict[int, tuple[np.ndarray, float]]) -> None:
        """Fit the pieces on their heights and tops already read (`known`, by seed)."""
        self._known = known

    def _of(self, seed: int) -> tuple[float, float, _Measure]:
        done = self._done.get(seed)
        if done is None:
            if self._known is None:
                done = self._fit(self._masks[seed], self._sl)
            else:
                done = self._fit(self._masks[seed], self._sl, heights=self._known[seed])
            self._done[seed] = done
        return done

    def d2(self, seed: int) -> float:
        return self._of(seed)[0]

    def measure(self, seed: int) -> _Measure:
        return self._of(seed)[2]


def _multi_seed_blobs(lab: np.ndarray, blobs: np.ndarray) -> list[int]:
    """Step 1: the blobs that hold more than one seed label."""
    seeded = lab > 0
    stride = int(lab.max()) + 1
    keys = np.unique(blobs[seeded].astype(np.int64) * stride + lab[seeded])
    blob_of = keys // stride
    return [b for b in np.unique(blob_of) if (blob_of == b).sum() > 1]


def _library_fit(
    mask: np.ndarray,
    sl: tuple[slice, slice],
    *,
    h_crop: np.ndarray,
    view: ContainerView,
    classifier: PartClassifier,
    heights: tuple[np.ndarray, float] | None = None,
) -> tuple[float, float, _Measure]:
    """Step 2: the squared distance to the best common pose (inf when no part matches), the top,
    and the measure of `mask` (in the box `sl`; `heights`: its pixels' heights and top, when
    already read)."""
    measure = _measure(mask, sl, h_crop, view, heights)
    match = classifier.classify(measure.desc, common_only=True)
    return (match.distance2 if match.part_type is not None else math.inf), measure.height_m, measure


def _merge_whole(
    sub: np.ndarray,
    in_blob: np.ndarray,
    sl: tuple[slice, slice],
    seeds: list[int],
    top: dict[int, float],
    fitted_d2: Callable[[int], float],
    fit: Callable[[np.ndarray, tuple[slice, slice]], tuple[float, float, _Measure]],
    measures: dict[int, tuple[tuple[slice, slice], _Measure]] | None,
) -> bool:
    """Step 3: relabel the whole blob as its first seed when it is a part cut into several pieces
    (a bolt's head split in two, plus its shank); whether it did. `fitted_d2(seed)` is the
    piece's `_library_fit` distance (inf: it matches no part), asked for only as far as needed."""
    if len(seeds) > 2 and max(top.values()) - min(top.values()) <= _MAX_MERGE_STEP_M:
        if any(math.isinf(fitted_d2(v)) for v in seeds):
            whole_d2, _, whole = fit(in_blob, sl)
            if whole_d2 <= _SPLIT_MAX_D2:
                sub[in_blob] = seeds[0]
                if measures is not None:
                    measures[seeds[0]] = (sl, whole)
                return True
    return False


def _merge_pairs(
    sub: np.ndarray,
    sl: tuple[slice, slice],
    seeds: list[int],
    masks: dict[int, np.ndarray],
    d2: dict[int, float],
    top: dict[int, float],
    measured: dict[int, _Measure],
    fit: Callable[[np.ndarray, tuple[slice, slice]], tuple[float, float, _Measure]],
) -> None:
    """Step 4: best merge first (the largest gain over the pieces apart), until none gains;
    `sub`, `seeds` and the per-seed dicts are updated in place.

    Whether two pieces touch and the fit of their union are kept from round to round: a merge
    changes one piece and removes another, so only their pairs are measured again."""
    kernel = np.ones((3, 3), np.uint8)
    grown: dict[int, np.ndarray] = {}  # each piece's mask dilated by one pixel
    unions: dict[tuple[int, int], tuple[float, float, _Measure] | None] = {}  # None: not touching
    while len(seeds) > 1:
        best: tuple[float, int, int, float, float, _Measure] | None = None
        for a, c in [(a, c) for i, a in enumerate(seeds) for c in seeds[i + 1 :]]:
            if abs(top[a] - top[c]) > _MAX_MERGE_STEP_M:
                continue
            if (a, c) not in unions:
                if a not in grown:
                    grown[a] = cv2.dilate(masks[a].view(np.uint8), kernel).view(bool)
                touching = bool((grown[a] & masks[c]).any())
                unions[a, c] = fit(masks[a] | masks[c], sl) if touching else None
            fitted = unions[a, c]
            if fitted is None:
                continue
            union, union_top, union_measure = fitted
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
        grown.pop(a, None)
        grown.pop(c, None)
        unions = {pair: u for pair, u in unions.items() if a not in pair and c not in pair}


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


_TILT_MIN_PX = 12
_TILT_MIN_SPREAD_PX = 2.0


def _tilt_rad(sub: np.ndarray, h_sub: np.ndarray, m_per_px: float, top_m: float) -> float:
    """Tilt of the least-squares plane through the heights of the mask's interior (sums from
    image moments: the plane's slopes solve the 2×2 normal equations of the centred pixels).

    Only pixels above half the part's top `top_m` count, and only those off the edge of that
    region: the floor seen through a nut's or a washer's bore is no part of its top face, and the
    bore's rim reads between the two. A part leaning on another keeps its whole top face above
    half its highest point; a fitted bore would tilt a flat nut by several degrees. A top face
    too small to fit (fewer than `_TILT_MIN_PX` pixels, or spread less than `_TILT_MIN_SPREAD_PX`
    across its narrowest direction: the few pixels left of a small nut's ring) reads level, not
    as the slope of its noise (45° on a lone flat M5 nut)."""
    solid = sub & (h_sub > 0.5 * top_m)
    inner = cv2.erode(solid.view(np.uint8), np.ones((3, 3), np.uint8))
    shape_m = cv2.moments(inner, binaryImage=True)
    n = shape_m["m00"]
    if n < _TILT_MIN_PX:
        return 0.0
    cov_uu, cov_vv, cov_uv = shape_m["mu20"] / n, shape_m["mu02"] / n, shape_m["mu11"] / n
    narrowest_var_px2 = (cov_uu + cov_vv) / 2 - math.hypot((cov_uu - cov_vv) / 2, cov_uv)
    if narrowest_var_px2 < _TILT_MIN_SPREAD_PX**2:
        return 0.0
    # The heights on the interior, 0 elsewhere (`np.where(inner > 0, h_sub, 0)`, bit for bit).
    height_m = cv2.moments(cv2.copyTo(np.ascontiguousarray(h_sub, dtype=np.float32), inner))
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


def _top_m(heights: np.ndarray) -> float:
    """A piece's height: the 95th percentile (lower rank) of its pixels' heights, robust to noise."""
    k = int(0.95 * (heights.size - 1))
    return float(np.partition(heights, k)[k])


def _measure(
    sub: np.ndarray,
    sl: tuple[slice, slice],
    h_crop: np.ndarray,
    view: ContainerView,
    heights_top: tuple[np.ndarray, float] | None = None,
) -> _Measure:
    """The descriptor of the piece `sub` (a mask in the box `sl` of `h_crop`); `heights_top`: its
    pixels' heights (`h_crop[sl][sub]`) and their `_top_m`, when already read (only the top is
    used here)."""
    height = _top_m(h_crop[sl][sub]) if heights_top is None else heights_top[1]
    contours, _ = cv2.findContours(sub.view(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    contour = max(contours, key=len).reshape(-1, 2)
    (_, _), (rw, rh), rect_angle_deg = cv2.minAreaRect(contour)
    # Pixel scale at the part's mid-height plane (the silhouette's widest section for most parts).
    cam_above_floor_m = view.t_base_cam[2, 3] - view.floor_z_m
    m_per_px = (cam_above_floor_m - height / 2.0) / view.intrinsics.fx
    length_mm, width_mm, area_mm2 = _footprint_mm(contour, sl, h_crop, view, m_per_px * 1e3)
    desc = Descriptor(length_mm=length_mm, width_mm=width_mm, height_mm=height * 1e3, area_mm2=area_mm2)
    return _Measure(desc, height, m_per_px, contour, (rw, rh, rect_angle_deg))


def _footprint_mm(
    contour: np.ndarray, sl: tuple[slice, slice], h_crop: np.ndarray, view: ContainerView, mm_per_px: float
) -> tuple[float, float, float]:
    """(length, width, area) of a piece's outline seen straight from above, in mm.

    Each outline pixel is taken back along its ray to the height it measured: a part away from
    the camera's axis shows its side walls in perspective, and in the image its silhouette grows
    outwards by its height × its distance from the axis / the camera's height (0.5–1.6 mm for a
    part 6–8 mm high at the tray's edge), while the wall's points lie on the part's true outline.
    The back-projected outline runs through pixel centres: the minimum-area rectangle gets one
    pixel more in each direction and the area the half-pixel band around the outline.
    """
    cache = view_cache(view)
    bx0, by0 = cache.bbox[:2]
    cols, rows = contour[:, 0], contour[:, 1]
    origin = view.t_base_cam[:3, 3]
    dz_m = h_crop[sl][rows, cols] + np.float32(view.floor_z_m - origin[2])
    xy_per_z = cache.xy_per_z[rows + (sl[0].start + by0), cols + (sl[1].start + bx0)]
    xy_mm = ((origin[:2] + dz_m[:, None] * xy_per_z) * 1e3).astype(np.float32)
    (_, _), (w_mm, h_mm), _ = cv2.minAreaRect(xy_mm)
    half_px_mm = mm_per_px / 2.0
    area_mm2 = cv2.contourArea(xy_mm) + cv2.arcLength(xy_mm, True) * half_px_mm + math.pi * half_px_mm**2
    return max(w_mm, h_mm) + mm_per_px, min(w_mm, h_mm) + mm_per_px, float(area_mm2)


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
    lab16 = labels.astype(np.uint16) + np.uint16(1)  # the background (−1) wraps to 0, below every instance
    kernel = np.ones((3, 3), np.uint8)
    # Instance pixels whose 3×3 neighbourhood holds another instance: its largest label there
    # (the background 0 counts for none) or its smallest (the background raised above all)
    # differs from its own.
    labelled = labels >= 0
    above = cv2.dilate(lab16, kernel)
    below = cv2.erode(np.where(labelled, lab16, np.uint16(2**16 - 1)), kernel)
    edge = ((above != lab16) | (below != lab16)) & labelled
    ys, xs = set_pixels(edge)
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
        tilt_rad=_tilt_rad(sub, h_crop[sl], measure.m_per_px, height) if flat_top else 0.0,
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
