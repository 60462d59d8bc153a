"""Per-part count calibration from the depth frame: the teach-in's last step.

The density U-Net counts a part type it never saw within a few per cent (docs/density.md), and
how it errs depends on the pile: for one part type it may over-count a sparse single layer and
under-count a deep pile, for another nearly the other way round. Three numbers the cell has for
every bin frame follow that regime:

- `cover`: the fraction of the bin floor's pixels whose height, smoothed over 7 × 7 pixels and taken
  above the frame's own floor reference (its 1st percentile inside the floor region, so a floor
  that sits millimetres off its calibrated height changes nothing), is over 3 mm;
- `fill`: the network's count × the part's footprint (its two largest extents) / the bin's floor
  area: how many layers the network itself says there are;
- `thickness`: the covered pixels' mean height above that reference, in the part's smallest
  extents (1 for a flat single layer, more where parts stack, lean or stand).

For one part type the network's relative error is nearly linear in them, so the count is corrected
by the factor `1 + b · (1, cover, fill, thickness)`, four numbers fit by least squares on the
relative error over rendered scenes of that part alone, half of them settled piles and half frozen
ones (`cell synth density --parts P --random-shapes 0 --frozen-fraction 0.5`, then
`cell calibrate density`), against the renderer's true count of each scene. It is a teach-in on
rendered, labelled scenes (the labels come from the renderer; no camera image is labelled), and
the network is not retrained. The factor scales the whole density map, so the grasp point does
not move.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from cell.base.errors import PerceptionError
from perception.views import ContainerView

COVER_HEIGHT_M = 0.003
"""A floor pixel is covered where its smoothed height is this far above the floor reference."""
COVER_SMOOTH_PX = 7
"""Box filter over valid floor pixels before the threshold (frame pixels; ~4 mm at the bin floor).
A smaller filter and threshold (5 px, 2 mm) calibrate clean depth slightly better, but depth noise
the calibration has not seen costs them several times more than this pair (docs/density.md,
*Count calibration per part*)."""
FLOOR_PERCENTILE = 1.0
"""The floor reference: this percentile of the smoothed heights inside the floor region."""
MIN_FLOOR_PX = 200
MIN_SCENES = 8
"""Fewer calibration scenes of one part than this are refused (4 coefficients; 60 recommended)."""
FACTOR_BOUNDS = (0.5, 1.5)
"""The correction factor is clipped to this range, so a frame far outside the calibration's cannot
turn the count upside down."""
RIDGE = 1e-3
FEATURES = ("one", "cover", "fill", "thickness")
MAKE_ONE = (
    "calibrate it: `cell synth density --out data/calib_PART --parts PART --random-shapes 0 --scenes 60"
    " --seed 200 --frozen-fraction 0.5` then `cell calibrate density --model MODEL --data data/calib_PART`"
)


class DepthUnusableError(PerceptionError):
    """The depth frame cannot give the calibration's inputs (wrong size, almost no valid floor)."""


class StaleCalibrationError(PerceptionError):
    """A stored calibration reads other inputs than this code's `FEATURES` (made by an older version)."""


@dataclass(frozen=True)
class CountFeatures:
    cover: float
    fill: float
    thickness: float

    def vector(self) -> np.ndarray:
        return np.array([1.0, self.cover, self.fill, self.thickness])


def count_features(
    depth_m: np.ndarray, view: ContainerView, count: float, part_extents_m: Sequence[float]
) -> CountFeatures:
    """`cover`, `fill` and `thickness` (module docstring) of one bin frame and the network's count.

    Raises:
        DepthUnusableError: the depth frame is the wrong size or shows almost none of the bin floor.
    """
    shape = (view.intrinsics.height, view.intrinsics.width)
    if depth_m.shape != shape:
        raise DepthUnusableError(
            f"the count calibration needs the aligned depth frame {shape}, got {depth_m.shape}"
        )
    region = view.region_mask()
    rows, cols = np.flatnonzero(region.any(axis=1)), np.flatnonzero(region.any(axis=0))
    if len(rows) == 0:
        raise DepthUnusableError("the bin floor is not in the camera's view: check the bin camera's pose")
    v0, v1, u0, u1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1  # the floor's bounding box only
    depth = np.asarray(depth_m[v0:v1, u0:u1], np.float32)
    valid = region[v0:v1, u0:u1] & (depth > 0)
    if int(valid.sum()) < MIN_FLOOR_PX:
        raise DepthUnusableError(
            f"the depth frame shows {int(valid.sum())} valid pixels of the bin floor (needs {MIN_FLOOR_PX}):"
            " check the depth stream and the bin camera's pose"
        )
    heights = np.where(valid, view.height_above_floor_m(depth, (int(u0), int(v0))), 0.0).astype(np.float32)
    k = (COVER_SMOOTH_PX, COVER_SMOOTH_PX)
    weight = cv2.boxFilter(valid.astype(np.float32), -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    total = cv2.boxFilter(heights, -1, k, normalize=False, borderType=cv2.BORDER_CONSTANT)
    smooth = total / np.maximum(weight, 1.0)  # the mean over the valid floor pixels around each
    floor_heights = smooth[valid]
    above = floor_heights - float(np.percentile(floor_heights, FLOOR_PERCENTILE))
    covered = above > COVER_HEIGHT_M
    e = sorted((float(v) for v in part_extents_m), reverse=True)
    return CountFeatures(
        cover=float(np.mean(covered)),
        fill=float(count) * e[0] * e[1] / (view.inner_size_m[0] * view.inner_size_m[1]),
        thickness=float(above[covered].mean() / e[2]) if covered.any() else 0.0,
    )


@dataclass(frozen=True)
class PartCalibration:
    """One part type's count correction (module docstring), as stored in a density checkpoint."""

    coefficients: tuple[float, ...]
    """b for `FEATURES`: (1, cover, fill, thickness)."""
    extents_m: tuple[float, float, float]
    """The part's bounding box when calibrated: a part edited since is refused (`check_part`)."""
    scenes: int
    error_before: float
    """Mean relative count error of the network alone on the calibration scenes."""
    error_after_loo: float
    """The same with the correction, each scene's correction fit on the other scenes."""
    data: tuple[str, ...] = ()
    """The calibration folders and their manifest hashes ("DIR@HASH")."""
    depth_noise_m: tuple[float, ...] = (0.0,)
    """The Gaussian noise σ added to the rendered depth when fitting, the camera's ideally; with
    several, each scene was read at each."""

    def factor(self, features: CountFeatures) -> float:
        return float(np.clip(1.0 + features.vector() @ np.asarray(self.coefficients), *FACTOR_BOUNDS))

    def check_part(self, part: str, extents_m: Sequence[float] | None) -> None:
        """Raise `PerceptionError` if the part's bounding box differs from the calibrated one by > 2 %."""
        if extents_m is None:
            return
        now = sorted((float(v) for v in extents_m), reverse=True)
        then = sorted(self.extents_m, reverse=True)
        if any(abs(a - b) > 0.02 * max(b, 1e-6) for a, b in zip(now, then, strict=True)):
            raise PerceptionError(
                f"the density model's count calibration for '{part}' was made for extents"
                f" {[round(v * 1000, 2) for v in then]} mm, the part now has"
                f" {[round(v * 1000, 2) for v in now]} mm; {MAKE_ONE.replace('PART', part)}"
            )

    def to_meta(self) -> dict:
        d = asdict(self)
        d["features"] = list(FEATURES)
        return d

    @classmethod
    def from_meta(cls, d: dict) -> PartCalibration:
        if list(d.get("features", FEATURES)) != list(FEATURES):
            raise StaleCalibrationError(
                f"it reads {d.get('features')}, this code {list(FEATURES)}: not applied; make it again with"
                " `cell calibrate density`"
            )
        return cls(
            coefficients=tuple(float(v) for v in d["coefficients"]),  # type: ignore[arg-type]
            extents_m=tuple(float(v) for v in d["extents_m"]),  # type: ignore[arg-type]
            scenes=int(d["scenes"]),
            error_before=float(d["error_before"]),
            error_after_loo=float(d["error_after_loo"]),
            data=tuple(d.get("data", ())),
            depth_noise_m=tuple(float(v) for v in np.atleast_1d(d.get("depth_noise_m", 0.0))),
        )


def _solve(x: np.ndarray, pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """b minimising Σ ((pred (1 + x b) − gt) / gt)² (+ a small ridge)."""
    w = pred / gt
    a = x * w[:, None]
    y = (gt / pred - 1.0) * w
    return np.linalg.solve(a.T @ a + RIDGE * np.eye(x.shape[1]), a.T @ y)


def _errors(x: np.ndarray, pred: np.ndarray, gt: np.ndarray, b: np.ndarray) -> np.ndarray:
    factor = np.clip(1.0 + x @ b, *FACTOR_BOUNDS)
    return np.abs(pred * factor - gt) / gt


def fit_part_calibration(
    part: str,
    extents_m: Sequence[float],
    features: Sequence[CountFeatures],
    count_pred: Sequence[float],
    count_gt: Sequence[float],
    data: Sequence[str] = (),
    depth_noise_m: Sequence[float] = (0.0,),
    scene_ids: Sequence[str] | None = None,
) -> PartCalibration:
    """Fit one part's correction on its calibration scenes (the network's uncalibrated counts).

    `scene_ids`: which scene each row is, where a scene gives several rows (read at several depth
    noises); the leave-one-out error then leaves a whole scene out. Default: one row per scene.

    Raises:
        PerceptionError: fewer than `MIN_SCENES` usable scenes (ground-truth count ≥ 1).
    """
    pred = np.asarray(count_pred, float)
    gt = np.asarray(count_gt, float)
    x = np.array([f.vector() for f in features]).reshape(-1, len(FEATURES))
    ids = np.asarray(scene_ids if scene_ids is not None else np.arange(len(pred)).astype(str))
    ok = (gt >= 1.0) & (pred > 0)
    x, pred, gt, ids = x[ok], pred[ok], gt[ok], ids[ok]
    scenes = list(dict.fromkeys(ids.tolist()))
    if len(scenes) < MIN_SCENES:
        raise PerceptionError(
            f"'{part}': {len(scenes)} usable calibration scenes, at least {MIN_SCENES} needed;"
            f" {MAKE_ONE.replace('PART', part)}"
        )
    b = _solve(x, pred, gt)
    loo = []  # each scene's error with the correction fit on the other scenes
    for scene in scenes:
        out = ids == scene
        b_other = _solve(x[~out], pred[~out], gt[~out])
        loo.extend(_errors(x[out], pred[out], gt[out], b_other))
    e = sorted((float(v) for v in extents_m), reverse=True)
    return PartCalibration(
        coefficients=tuple(float(v) for v in b),
        extents_m=(e[0], e[1], e[2]),
        scenes=len(scenes),
        error_before=float(np.mean(np.abs(pred - gt) / gt)),
        error_after_loo=float(np.mean(loo)),
        data=tuple(data),
        depth_noise_m=tuple(float(v) for v in depth_noise_m),
    )
