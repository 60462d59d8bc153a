"""Steps 1–3 of the tray segmentation (`perception.segmentation`): parts found from depth alone.

Foreground is what stands above the tray floor, with small enclosed floor patches (the bore of
a nut or washer) filled so a blob is a part's outline; height steps between foreground pixels and
grooves cut each blob into cores; the distance transform of the cores has one ridge or peak per
part, and those peaks seed a watershed that splits touching parts along their neck. The part
library is not used here: where depth alone cannot tell (a bolt's head over its shank, two nuts
flat to flat), `perception.segmentation` merges or splits the labels this leaves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from perception.views import ContainerView

# Pixels this close to a wall see the wall's foot (half a pixel of it reads about 1 mm high).
_RIM_M = 0.001
# The floor's colour is read on this share of a crop's farthest pixels; a hole pixel this close
# to it (RGB distance, 8-bit) is floor.
_FLOOR_DEPTH_SHARE = 0.3
_FLOOR_SAMPLE_PX = 3
_FLOOR_COLOUR_DN = 40.0


@dataclass(frozen=True)
class _ViewCache:
    slope: np.ndarray  # z_base = depth * slope + origin_z, per pixel
    xy_per_z: np.ndarray  # H×W×2: (x, y)_base = origin_xy + (z_base − origin_z) · this, per pixel
    region: np.ndarray
    inner: np.ndarray  # the region less `_RIM_M` along the walls, where parts are looked for
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1 of the region


_CACHE: dict[tuple[object, ...], _ViewCache] = {}


def view_cache(view: ContainerView) -> _ViewCache:
    key = (view.intrinsics, view.t_base_cam.tobytes(), view.floor_center_m, view.inner_size_m)
    cached = _CACHE.get(key)
    if cached is not None:
        return cached
    intr = view.intrinsics
    u = (np.arange(intr.width, dtype=np.float32) - intr.cx) / intr.fx
    v = (np.arange(intr.height, dtype=np.float32) - intr.cy) / intr.fy
    rot = view.t_base_cam[:3, :3]
    slope = (rot[2, 0] * u[None, :] + rot[2, 1] * v[:, None] + rot[2, 2]).astype(np.float32)
    ray_x = rot[0, 0] * u[None, :] + rot[0, 1] * v[:, None] + rot[0, 2]
    ray_y = rot[1, 0] * u[None, :] + rot[1, 1] * v[:, None] + rot[1, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy_per_z = np.stack([ray_x / slope, ray_y / slope], axis=-1)
    region = view.region_mask()
    ys, xs = np.nonzero(region)
    bbox = (
        (0, 0, 0, 0) if xs.size == 0 else (int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1)
    )
    if len(_CACHE) > 16:
        _CACHE.clear()
    cache = _ViewCache(slope, xy_per_z, region, view.region_mask(_RIM_M), bbox)
    _CACHE[key] = cache
    return cache


def height_map_m(depth_m: np.ndarray, view: ContainerView, color: np.ndarray | None = None) -> np.ndarray:
    """Height above the floor (float32 H×W) inside the bounding box of the container's floor,
    0 outside it; `ContainerView.height_above_floor_m` of the cleaned depth (`clean_depth_m`,
    with the colour frame when given) there, with the per-pixel rays cached."""
    cache = view_cache(view)
    x0, y0, x1, y1 = cache.bbox
    out = np.zeros(depth_m.shape, np.float32)
    crop_color = None if color is None else color[y0:y1, x0:x1]
    d = clean_depth_m(depth_m[y0:y1, x0:x1], crop_color)
    # `d · slope + origin` (float32) written straight into the box, 0 where the depth is invalid.
    z = np.multiply(d, cache.slope[y0:y1, x0:x1], out=out[y0:y1, x0:x1])
    np.add(z, np.float32(view.t_base_cam[2, 3] - view.floor_z_m), out=z)
    z[~(d > 0)] = 0.0
    return out


def clean_depth_m(depth_m: np.ndarray, color: np.ndarray | None = None) -> np.ndarray:
    """A stereo depth crop of a container floor with its holes filled and its flying pixels and
    grain smoothed.

    A stereo camera loses depth in two kinds of hole: the band beside a near edge where the floor
    is hidden from its second imager or its projector, and a highlight that saturates the IR
    image on a shiny part. The first must read the floor, the second the part — and the colour
    image, which has no such holes, tells them apart: a hole pixel whose colour is the floor's
    (the median colour of the crop's farthest pixels, so exposure and white balance follow each
    frame) takes the farther of the depths found left and right of it on its row, any other the
    nearer. Without colour, each hole takes the depth on its left (librealsense's
    `fill_from_left`: the D400's band lies left of near edges). A 3×3 median then removes most of
    the grain and the pixels that read a depth between a part and the floor, without moving
    edges. Flying pixels are not snapped to either side: a pixel between a part's top and the
    floor may as well be the part's side seen in perspective, which the fingers must clear."""
    d = np.ascontiguousarray(depth_m, dtype=np.float32)
    valid = d > 0
    if not valid.all() and valid.any():
        holes = set_pixels(~valid)
        from_left, from_right = _fill_from_sides(d, holes)
        # 0 where a row has no valid pixel on that side
        far = np.maximum(from_left, from_right)
        near = np.where((from_left > 0) & (from_right > 0), np.minimum(from_left, from_right), far)
        if color is None:
            fill = np.where(from_left > 0, from_left, from_right)
        else:
            fill = np.where(_floor_coloured(color, d, valid, holes), far, near)
        if np.may_share_memory(d, depth_m):  # the caller's frame: fill a copy
            d = d.copy()
        d[holes] = fill
    return cv2.medianBlur(d, 3)


def _floor_coloured(
    color: np.ndarray, depth_m: np.ndarray, valid: np.ndarray, holes: tuple[np.ndarray, np.ndarray]
) -> np.ndarray:
    """bool per hole pixel: its colour is within `_FLOOR_COLOUR_DN` of the floor's, the median
    colour of the valid pixels in the farthest `_FLOOR_DEPTH_SHARE` of the crop's depths (read on
    every `_FLOOR_SAMPLE_PX`-th pixel: the floor is most of a container's frame)."""
    step = _FLOOR_SAMPLE_PX
    d_s, ok_s = depth_m[::step, ::step], valid[::step, ::step]
    depths = d_s[ok_s]
    if depths.size == 0:
        return np.ones(len(holes[0]), bool)
    far = ok_s & (d_s >= np.percentile(depths, 100.0 * (1.0 - _FLOOR_DEPTH_SHARE)))
    floor = np.median(color[::step, ::step][far], axis=0).astype(np.float32)
    diff = color[holes].astype(np.float32) - floor
    return np.einsum("ij,ij->i", diff, diff) < np.float32(_FLOOR_COLOUR_DN**2)


def _fill_from_sides(d: np.ndarray, holes: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """For the invalid pixels `holes` (rows, columns in raster order, every invalid pixel of `d`):
    the value of the nearest valid pixel to their left and to their right on their row, 0 where
    there is none.

    The holes of a row come in runs of consecutive columns; the pixels just outside a run are
    valid (or off the row), so a run's two values are read once and repeated over its pixels."""
    rows, cols = holes
    n = rows.size
    if n == 0:
        empty = np.zeros(0, np.float32)
        return empty, empty
    starts_run = np.empty(n, bool)
    starts_run[0] = True
    np.not_equal(cols[1:], cols[:-1] + 1, out=starts_run[1:])
    starts_run[1:] |= rows[1:] != rows[:-1]
    first = np.flatnonzero(starts_run)
    last = np.r_[first[1:], n] - 1
    run_rows = rows[first]
    left, right = cols[first] - 1, cols[last] + 1
    width = d.shape[1]
    zero = np.float32(0.0)
    from_left = np.where(left >= 0, d[run_rows, np.maximum(left, 0)], zero)
    from_right = np.where(right < width, d[run_rows, np.minimum(right, width - 1)], zero)
    run_px = np.diff(np.r_[first, n])
    return np.repeat(from_left, run_px), np.repeat(from_right, run_px)


def set_pixels(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows and columns of the set pixels of a bool image, in raster order: `np.nonzero`, by
    OpenCV's scan (several times faster on a sparse mask)."""
    found = cv2.findNonZero(mask.view(np.uint8))
    if found is None:
        empty = np.zeros(0, np.intp)
        return empty, empty
    found = found.reshape(-1, 2).astype(np.intp)
    return found[:, 1], found[:, 0]


def _fill_small_holes(fg: np.ndarray, max_hole_px: int) -> np.ndarray:
    """Fill background components (4-connected) of at most `max_hole_px` pixels that do not
    touch the image border. Label 1 (the first background pixel in raster order) is normally
    the background around everything, touching the border: then only the pixels of the other
    labels are counted and, when all of them are holes, filled with one comparison.
    (`connectedComponentsWithStats` costs 5× `connectedComponents` here; a full-image bincount
    and lookup more than the rest together.)"""
    # 16-bit labels (the faster) when there cannot be more components: at most one per two pixels
    ltype = cv2.CV_16U if fg.size <= 2 * (2**16 - 1) else cv2.CV_32S
    n, lab = cv2.connectedComponentsWithAlgorithm((~fg).view(np.uint8), 4, ltype, cv2.CCL_DEFAULT)
    if n <= 2 and n > 1 and _touches_border(lab, 1):
        return fg
    border = np.zeros(n, bool)
    border[lab[0]] = border[lab[-1]] = border[lab[:, 0]] = border[lab[:, -1]] = True
    if n > 1 and border[1]:
        beyond_1 = lab > 1
        area = np.bincount(lab[beyond_1], minlength=n)
        inner = (area <= max_hole_px) & ~border
        inner[:2] = False
        if inner[2:].all():
            return fg | beyond_1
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
    h = np.ascontiguousarray(h, dtype=np.float32)
    fg_u8 = fg.view(np.uint8)
    # `np.where(fg, h, 0)` and `np.where(fg, h, 1)`, bit for bit: OpenCV's masked copy zeroes the
    # pixels off the mask of the array it allocates, and keeps those of a given one.
    masked = cv2.copyTo(h, fg_u8)
    kernel = np.ones((3, 3), np.uint8)
    hi = cv2.dilate(masked, kernel)
    lo = cv2.erode(cv2.copyTo(h, fg_u8, np.ones(h.shape, np.float32)), kernel)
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


def _same_blob_pairs(blob_of: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every pair (a, b), a < b, of indices with the same `blob_of`: blob by blob in the order
    their first index comes, each blob's pairs in lexicographic order."""
    _, first_at, blob_rank = np.unique(blob_of, return_index=True, return_inverse=True)
    appearance = np.empty(first_at.size, np.intp)
    appearance[np.argsort(first_at)] = np.arange(first_at.size)
    key = appearance[blob_rank]
    # Indices grouped by blob, blobs in order of their first index, indices ascending within.
    order = np.argsort(key, kind="stable")
    grouped = key[order]
    # Each grouped position pairs with the later positions of its group.
    partners = np.searchsorted(grouped, grouped, side="right") - np.arange(order.size) - 1
    total = int(partners.sum())
    if total == 0:
        empty = np.zeros(0, np.intp)
        return empty, empty
    a_pos = np.repeat(np.arange(order.size), partners)
    b_pos = np.arange(total) - np.repeat(np.cumsum(partners) - partners, partners) + a_pos + 1
    return order[a_pos], order[b_pos]


def _part_numbers(n: int, rep_id: np.ndarray, merged: list[tuple[int, int]]) -> np.ndarray:
    """int32 map from peak label (0…n−1) to part number: the `merged` pairs of labels joined,
    the parts numbered 1, 2, … in the order of their first label in `rep_id`."""
    remap = np.zeros(n, np.int32)
    if not merged:
        remap[rep_id] = np.arange(1, rep_id.size + 1)
        return remap
    uf = _UnionFind(n)
    for a, b in merged:
        uf.union(a, b)
    root = np.array(uf.parent)
    while not np.array_equal(up := root[root], root):  # every label's root, all at once
        root = up
    roots = root[rep_id]
    _, first_at, part_rank = np.unique(roots, return_index=True, return_inverse=True)
    number = np.empty(first_at.size, np.int32)
    number[np.argsort(first_at)] = np.arange(1, first_at.size + 1)
    remap[rep_id] = number[part_rank]
    return remap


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
    peaks = dist >= np.subtract(local_max, np.float32(0.5), out=local_max)
    peaks &= dist >= min_peak_px
    n, peak_lab = cv2.connectedComponents(
        cv2.dilate(peaks.view(np.uint8), np.ones((3, 3), np.uint8)), connectivity=8
    )
    out = np.zeros(dist.shape, np.int32)
    if n <= 1:
        empty = np.zeros(0, np.intp)
        return out, empty, empty
    # The highest pixel of each peak plateau represents it (the peaks' own pixels only: a
    # few hundred of the crop's).
    ys, xs = set_pixels(peaks)
    ids = peak_lab[ys, xs]
    vals = dist[ys, xs]
    order = np.lexsort((-vals, ids))
    ordered_ids = ids[order]
    first = np.empty(order.size, bool)
    first[0] = True
    np.not_equal(ordered_ids[1:], ordered_ids[:-1], out=first[1:])
    sel = order[first]
    rep_id, rep_v = ids[sel], vals[sel]
    rep_xy = np.stack([xs[sel], ys[sel]], axis=1).astype(float)
    pa, pb = _same_blob_pairs(blobs[ys[sel], xs[sel]])
    merged: list[tuple[int, int]] = []
    if pa.size:
        # All pairs at once: the distance sampled at ceil(gap) + 1 points along each joining
        # line (`np.linspace(0, 1, steps)`'s values: i · 1/(steps − 1), the last exactly 1).
        a_xy, b_xy = rep_xy[pa], rep_xy[pb]
        gap = np.hypot(a_xy[:, 0] - b_xy[:, 0], a_xy[:, 1] - b_xy[:, 1])
        near = np.nonzero(gap <= max_pair_px)[0]
        if near.size:
            steps = np.maximum(2, np.ceil(gap[near]).astype(int) + 1)
            ends = np.cumsum(steps)
            starts = ends - steps
            group = np.repeat(np.arange(near.size), steps)
            i = np.arange(group.size) - starts[group]
            t = i * (1.0 / (steps - 1))[group]
            t[ends - 1] = 1.0
            pts = a_xy[near][group] * (1 - t[:, None]) + b_xy[near][group] * t[:, None]
            along = dist[np.round(pts[:, 1]).astype(int), np.round(pts[:, 0]).astype(int)]
            lowest = np.minimum.reduceat(along, starts)
            lower = np.minimum(rep_v[pa[near]], rep_v[pb[near]])
            one = near[lowest >= saddle_fraction * lower]
            merged = list(zip(rep_id[pa[one]].tolist(), rep_id[pb[one]].tolist(), strict=True))
    remap = _part_numbers(n, rep_id, merged)
    out[ys, xs] = remap[ids]  # every id has a root: nonzero exactly at the peaks
    return out, ys, xs


def _flood(markers: np.ndarray, dist: np.ndarray, fg: np.ndarray, sparse_below_px: int = 250) -> np.ndarray:
    """Marker-controlled watershed on the inverted distance, by flooding levels of 1 px.

    Seeds grow into the foreground from the highest distance level down; where two seeds meet
    at a neck the boundary follows the neck. (OpenCV's `watershed` ranks pixels by colour
    difference, not by the relief, so it does not cut at the saddle of a distance map.)

    Once at most `sparse_below_px` pixels of a level are left to reach, its passes visit those
    pixels only (reading their four neighbours in the flat label image) instead of dilating
    the whole image: the same labels, for a fraction of the work of the long last passes.
    """
    hgt, wid = markers.shape
    row = wid + 2  # one background pixel all round: every pixel has its four neighbours
    # labels as OpenCV dilates them exactly: uint16 where they fit (the faster), else float32
    lab = np.zeros((hgt + 2, row), np.uint16 if int(markers.max(initial=0)) < 2**16 else np.float32)
    lab[1:-1, 1:-1] = markers
    flat = lab.ravel()
    grown = np.empty_like(lab)
    cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
    neighbours = np.array([-1, 1, -row, row])
    top = int(math.ceil(float(dist.max())))
    dist_fg = np.full(lab.shape, -1.0, np.float32)
    np.copyto(dist_fg[1:-1, 1:-1], dist, where=fg)
    for level in range(top, -1, -1):
        allowed = (dist_fg >= level) & (lab == 0)
        left = np.count_nonzero(allowed)
        at = None  # flat indices of the pixels left to reach, once few
        for _ in range(256):
            if not left:
                break
            # Allowed pixels take their largest 4-neighbour label; those with none stay 0, so
            # copying over all allowed pixels is the same as over the newly reached ones.
            if at is None and left > sparse_below_px:
                cv2.dilate(lab, cross, dst=grown)
                np.copyto(lab, grown, where=allowed)
                allowed &= lab == 0
                now = np.count_nonzero(allowed)
            else:
                if at is None:
                    at = np.flatnonzero(allowed)
                reached = flat[at[:, None] + neighbours].max(axis=1)
                flat[at] = reached
                at = at[reached == 0]
                now = at.size
            if now == left:
                break
            left = now
    return lab[1:-1, 1:-1].astype(np.int32)


def _assign(
    markers: np.ndarray,
    dist: np.ndarray,
    fg: np.ndarray,
    blobs: np.ndarray,
    boxes: list[tuple[slice, slice] | None] | None = None,
    seeded_at: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray, dict[int, list[int]]]:
    """Label every foreground pixel with a seed: a blob with one seed is that part, a blob with
    several is flooded (in its own bounding box). `blobs` are the 8-connected components of
    `fg` (0 exactly off the foreground); `seeded_at`, when known, `np.nonzero(markers)`.
    Returns the labels, the blobs holding several seeds (ascending) and the seeds of each of
    those (ascending): the flood keeps every seed, so exactly the blobs of several labels and
    their labels."""
    n_blobs = int(blobs.max()) + 1
    sy, sx = set_pixels(markers > 0) if seeded_at is None else seeded_at  # seeds are sparse
    seed_ids = markers[sy, sx]
    stride = int(seed_ids.max(initial=0)) + 1
    keys = np.unique(blobs[sy, sx].astype(np.int64) * stride + seed_ids)
    pairs = np.stack([keys // stride, keys % stride], axis=1)
    seeds_per_blob = np.bincount(pairs[:, 0], minlength=n_blobs)
    blob_to_seed = np.zeros(n_blobs, np.int32)
    single = seeds_per_blob[pairs[:, 0]] == 1
    blob_to_seed[pairs[single, 0]] = pairs[single, 1]
    lab = np.take(blob_to_seed, blobs)  # blob 0 (off the foreground) maps to 0
    multi = np.nonzero(seeds_per_blob > 1)[0]
    seeds_of: dict[int, list[int]] = {}
    for blob, seed in pairs[~single].tolist():
        seeds_of.setdefault(blob, []).append(seed)
    if multi.size:
        if boxes is None:
            boxes = ndimage.find_objects(blobs)
        _flood_blobs(lab, markers, dist, fg, blobs, [(int(b), boxes[b - 1]) for b in multi])
    return lab, multi, seeds_of


def _flood_blobs(
    lab: np.ndarray,
    markers: np.ndarray,
    dist: np.ndarray,
    fg: np.ndarray,
    blobs: np.ndarray,
    boxed: list[tuple[int, tuple[slice, slice] | None]],
) -> None:
    """`_flood` each blob of `boxed` (blob, its box) in its box and write its labels into `lab`.

    The boxes are laid out on one sheet, one background row or column apart, and flooded
    together: blobs are 8-connected components, so no blob touches another's pixels, and a blob
    whose flood has settled (or whose top lies below the current level) stays as it is while the
    others go on, so each blob's labels are those of its own flood, for the cost of one (the
    flood's dozens of passes of small array operations are paid once, not once per blob)."""
    tiles = []
    for b, sl in boxed:
        assert sl is not None
        tiles.append((sl, blobs[sl] == b))
    at, (height_px, width_px) = _pack(np.array([inside.shape for _, inside in tiles]))
    m_all = np.zeros((height_px, width_px), np.int32)
    d_all = np.zeros((height_px, width_px), np.float32)
    f_all = np.zeros((height_px, width_px), bool)
    placed = []
    for (sl, inside), (y, x) in zip(tiles, at.tolist(), strict=True):
        tile = (slice(y, y + inside.shape[0]), slice(x, x + inside.shape[1]))
        m_all[tile] = np.where(inside, markers[sl], 0)
        d_all[tile] = dist[sl]
        f_all[tile] = fg[sl] & inside
        placed.append((sl, inside, tile))
    flooded = _flood(m_all, d_all, f_all)
    for sl, inside, tile in placed:
        lab[sl][inside] = flooded[tile][inside]


def _pack(shapes_px: np.ndarray) -> tuple[np.ndarray, tuple[int, int]]:
    """Top-left corners (N×2 rows, columns) for boxes of `shapes_px` (N×2 heights, widths) laid
    in shelves, tallest first, one empty row and column between any two; and the sheet's shape."""
    heights, widths = shapes_px[:, 0], shapes_px[:, 1]
    shelf_px = max(int(widths.max()), int(math.sqrt(float((heights * widths).sum())) * 1.25))
    at = np.zeros((len(shapes_px), 2), np.int64)
    y = x = shelf_h = sheet_w = 0
    for i in np.argsort(-heights, kind="stable").tolist():
        if x and x + widths[i] > shelf_px:
            y, x, shelf_h = y + shelf_h + 1, 0, 0
        at[i] = (y, x)
        x += int(widths[i]) + 1
        shelf_h = max(shelf_h, int(heights[i]))
        sheet_w = max(sheet_w, x - 1)
    return at, (y + shelf_h, sheet_w)


@dataclass(frozen=True)
class DepthInstances:
    """What depth alone finds in the tray's bounding box (all arrays over that box).

    Attributes:
        h: the median-filtered height above the floor (metres).
        blobs: the foreground's 8-connected components (0 = background).
        blob_boxes: `ndimage.find_objects(blobs)`.
        lab: the watershed labels, one per seed (0 = background).
        multi_seed_blobs: the blobs that hold more than one seed.
        multi_blob_seeds: by blob of `multi_seed_blobs`, its seeds' labels (ascending).
    """

    h: np.ndarray
    blobs: np.ndarray
    blob_boxes: list[tuple[slice, slice] | None]
    lab: np.ndarray
    multi_seed_blobs: np.ndarray
    multi_blob_seeds: dict[int, list[int]]


def depth_instances(
    full_h: np.ndarray,
    inner: np.ndarray,
    bbox: tuple[int, int, int, int],
    mpp: float,
    min_width_m: float,
    *,
    min_height_m: float,
    step_m: float,
    valley_m: float,
    saddle_fraction: float,
) -> DepthInstances:
    """Steps 1–3 over `bbox` (x0, y0, x1, y1) of the full-frame height map `full_h`, inside the
    tray region `inner`; the box of `full_h` is replaced by its median-filtered heights.
    `min_width_m` (the narrowest part) sets the smallest distance-transform peak that seeds a part;
    the other arguments are `perception.segmentation.segment`'s."""
    x0, y0, x1, y1 = bbox
    # Largest bore to fill: 9 mm across (an M8 nut's is 8 mm; gaps between parts are rarely enclosed).
    max_hole_px = int(math.pi / 4 * (0.009 / mpp) ** 2)
    region = inner[y0:y1, x0:x1]
    # The median suppresses speckle. The box of `full_h` holds it from here on, and the steps and
    # grooves below are cut on it as well.
    h = cv2.medianBlur(full_h[y0:y1, x0:x1], 3)
    full_h[y0:y1, x0:x1] = h
    fg_raw = (h > min_height_m) & region
    fg = _fill_small_holes(fg_raw, max_hole_px) & region
    # Steps and grooves only cut inside a blob: at its rim they would just notch the core.
    interior = cv2.erode(fg.view(np.uint8), np.ones((5, 5), np.uint8)).view(bool)
    cuts = _steps_and_valleys(h, fg_raw, step_m, valley_m) & interior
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

    blob_boxes = _blob_boxes(fg, blobs, n_blobs - 1)
    lab, multi_seed_blobs, multi_blob_seeds = _assign(markers, dist, fg, blobs, blob_boxes, seeded_at)
    return DepthInstances(h, blobs, blob_boxes, lab, multi_seed_blobs, multi_blob_seeds)


def _blob_boxes(fg: np.ndarray, blobs: np.ndarray, n: int) -> list[tuple[slice, slice] | None]:
    """`ndimage.find_objects(blobs)` for the `n` 8-connected components `blobs` of `fg`, from the
    components' outer borders (OpenCV's two-level contours: outer borders on top, holes below):
    an outer border holds a component's extreme pixels, and it is traced in a fraction of the
    full scan's time. Falls back to the scan if the borders do not name every component once."""
    contours, hierarchy = cv2.findContours(fg.view(np.uint8), cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    boxes: list[tuple[slice, slice] | None] = [None] * n
    if hierarchy is not None:
        for contour, parent in zip(contours, hierarchy[0, :, 3].tolist(), strict=True):
            if parent != -1:
                continue  # a hole's border
            x, y, w, h = cv2.boundingRect(contour)
            u, v = contour[0, 0]
            label = int(blobs[v, u])
            if label < 1 or boxes[label - 1] is not None:
                return ndimage.find_objects(blobs)
            boxes[label - 1] = (slice(y, y + h), slice(x, x + w))
    if any(box is None for box in boxes):
        return ndimage.find_objects(blobs)
    return boxes


def label_boxes(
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
