"""`cell eval grasps`: fine-stage segmentation and grasp detection against simulator truth.

A composition root: it builds the sim cell, lays out tray scenes through the world's ground-truth
interface, looks at them through the HAL camera, runs `perception.segmentation.segment` and
`perception.grasps.detect_grasps`, and executes the best feasible grasp through the HAL and
`cell.runtime.motions` — the same calls the tree makes. After the lift, the world says which parts are
in the gripper.

Scenes cycle through four kinds (scene i has kind i mod 4), each with 1–20 parts of random
library types (with `random_parts`, of random catalogue parts added to the library:
`cell.app.synth.catalogue_parts`, a new set every `RANDOM_SCENES_PER_SET` scenes):

- `isolated`: parts scattered with at least `ISOLATION_M` between footprints;
- `touching`: clusters of 2–4 parts laid flank to flank (gap 0–1 mm);
- `overlapping`: clusters laid 25–45 % into each other; the settle pushes them apart or
  stacks them, as a rough grab's drop does;
- `mixed`: some isolated parts and some clusters.

Metrics:

- `instance_count_accuracy`: scenes whose instance count equals the ground truth's;
- `mask_iou_mean`: over ground-truth parts, the IoU of the best-matching instance (0 if none),
  against the part's footprint: its visible pixels plus the tray seen through its bore, which the
  segmentation fills too (`_footprint`);
- `type_accuracy`: over parts matched with IoU ≥ 0.5, the instance's type is the part's;
- `feasible_precision`: executed feasible grasps that lifted exactly one part / executed;
- `feasible_recall`: scenes with a ground-truth isolated part (no other part within
  `ISOLATION_M` of its silhouette, and `WALL_CLEARANCE_M` from the walls) where the detector
  found a feasible grasp / such scenes.
"""

from __future__ import annotations

import logging
import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from cell.base.config import LoadedConfig
from cell.base.errors import CellError
from cell.base.parts import PartSpec, load_library
from cell.runtime.config_loading import load_config, with_sim_overrides
from cell.runtime.factory import Cell, build_cell
from cell.runtime.motions import MotionRunner, RunState, Speeds, detected_grasp_steps
from perception.container_registration import registered
from perception.grasps import Grasp, best_feasible, detect_grasps
from perception.part_types import PartClassifier
from perception.segmentation import Segmentation, segment
from perception.views import ContainerView, view_of

log = logging.getLogger(__name__)

KINDS = ("isolated", "touching", "overlapping", "mixed")
ISOLATION_M = 0.008
WALL_CLEARANCE_M = 0.007
TRAY_CAMERA = "tray_camera"
_GRASP_TIMEOUT_S = 20.0
_AFTER_LIFT_S = 0.3


@dataclass
class _Tally:
    scenes: int = 0
    count_correct: int = 0
    gt_parts: int = 0
    iou_sum: float = 0.0
    typed: int = 0
    typed_correct: int = 0
    scenes_with_isolated: int = 0
    scenes_with_isolated_found: int = 0
    scenes_with_feasible: int = 0
    executed: int = 0
    lifted_one: int = 0
    lifted_one_target: int = 0
    lifted_none: int = 0
    lifted_several: int = 0
    motion_errors: int = 0
    detect_ms: list[float] = field(default_factory=list)
    failures: list[dict[str, Any]] = field(default_factory=list)
    confusion: dict[str, dict[str, int]] = field(default_factory=dict)
    by_kind: dict[str, dict[str, int]] = field(default_factory=dict)

    def kind(self, kind: str) -> dict[str, int]:
        return self.by_kind.setdefault(
            kind, {"scenes": 0, "typed": 0, "typed_correct": 0, "executed": 0, "lifted_one": 0}
        )

    def ratio(self, num: int | float, den: int) -> float | None:
        return None if den == 0 else float(num) / den


def _support_half_m(spec: PartSpec, yaw: float, direction: float) -> float:
    """Half-extent of the part's footprint rectangle along `direction` (both base-frame yaws)."""
    length, width = spec.flat_footprint_m
    a = direction - yaw
    return 0.5 * (length * abs(math.cos(a)) + width * abs(math.sin(a)))


class SceneMaker:
    """Random tray layouts of the four kinds, within the world's pool of parts per type."""

    def __init__(self, library: dict[str, PartSpec], tray: Any, pool: dict[str, int]) -> None:
        self.library = library
        self.cx, self.cy = tray.floor_center_m[0], tray.floor_center_m[1]
        self.hx, self.hy = tray.inner_size_m[0] / 2, tray.inner_size_m[1] / 2
        self.pool = {k: v for k, v in pool.items() if k in library and v > 0}

    def _inside(self, spec: PartSpec, x: float, y: float, yaw: float) -> bool:
        margin = 0.002
        return (
            abs(x - self.cx) + _support_half_m(spec, yaw, 0.0) <= self.hx - margin
            and abs(y - self.cy) + _support_half_m(spec, yaw, math.pi / 2) <= self.hy - margin
        )

    @staticmethod
    def _clear(
        spec: PartSpec, x: float, y: float, placed: list[tuple[PartSpec, float, float]], gap: float
    ) -> bool:
        r = spec.size_m / 2
        return all(math.hypot(x - px, y - py) >= r + q.size_m / 2 + gap for q, px, py in placed)

    def make(
        self, rng: np.random.Generator, kind: str, n_parts: int
    ) -> list[tuple[str, float, float, float]]:
        """A layout of up to `n_parts` parts for a scene of `kind`, as (part, x, y, yaw) tuples.

        Steps: `isolated` scenes scatter every part with room round it; the others first scatter
        some isolated parts (`mixed` only), then lay clusters of 2–4 parts (a last single part
        is scattered alone) until the count is reached or nothing more fits."""
        draft = _SceneDraft(self, rng)
        if kind == "isolated":
            self._scatter_isolated(draft, n_parts)
        else:
            self._lay_clusters(draft, kind, n_parts)
        return draft.layout

    @staticmethod
    def _scatter_isolated(draft: _SceneDraft, n_parts: int) -> None:
        for _ in range(n_parts):
            spec = draft.draw()
            if spec is None or not draft.scatter_one(spec, ISOLATION_M + 0.004):
                break

    @staticmethod
    def _lay_clusters(draft: _SceneDraft, kind: str, n_parts: int) -> None:
        layout = draft.layout
        n_isolated = int(draft.rng.integers(0, n_parts // 2 + 1)) if kind == "mixed" else 0
        for _ in range(n_isolated):
            spec = draft.draw()
            if spec is not None:
                draft.scatter_one(spec, ISOLATION_M + 0.004)
        while len(layout) < n_parts:
            before = len(layout)
            size = min(int(draft.rng.integers(2, 5)), n_parts - len(layout))
            if size < 2:
                spec = draft.draw()
                if spec is None or not draft.scatter_one(spec, ISOLATION_M):
                    break
                continue
            draft.cluster(size, overlap=(kind == "overlapping"))
            if len(layout) == before:
                break


_Member = tuple[PartSpec, float, float, float]
"""A cluster member: its spec, x, y and yaw."""


class _SceneDraft:
    """One layout being drawn by a `SceneMaker`: the parts left per type, and those placed."""

    def __init__(self, maker: SceneMaker, rng: np.random.Generator) -> None:
        self.maker = maker
        self.rng = rng
        self.left = dict(maker.pool)
        self.names = sorted(self.left)
        self.layout: list[tuple[str, float, float, float]] = []
        self.placed: list[tuple[PartSpec, float, float]] = []

    def draw(self) -> PartSpec | None:
        """A random type among those with parts left (one fewer left), or None when none are."""
        avail = [n for n in self.names if self.left[n] > 0]
        if not avail:
            return None
        name = avail[int(self.rng.integers(len(avail)))]
        self.left[name] -= 1
        return self.maker.library[name]

    def put(self, spec: PartSpec, x: float, y: float, yaw: float) -> None:
        self.layout.append((spec.name, x, y, yaw))
        self.placed.append((spec, x, y))

    def scatter_one(self, spec: PartSpec, gap: float) -> bool:
        """Place `spec` at a random pose inside the tray, `gap` clear of every placed part."""
        m = self.maker
        for _ in range(200):
            yaw = float(self.rng.uniform(0, math.pi))
            x = m.cx + float(self.rng.uniform(-m.hx, m.hx))
            y = m.cy + float(self.rng.uniform(-m.hy, m.hy))
            if m._inside(spec, x, y, yaw) and m._clear(spec, x, y, self.placed, gap):
                self.put(spec, x, y, yaw)
                return True
        return False

    def cluster(self, size: int, overlap: bool) -> None:
        """Scatter one isolated part, then attach up to `size - 1` more to the cluster's members."""
        first = self.draw()
        if first is None or not self.scatter_one(first, ISOLATION_M):
            return
        members: list[_Member] = [(first, *self.placed[-1][1:], self.layout[-1][3])]
        for _ in range(size - 1):
            spec = self.draw()
            if spec is None:
                return
            self._attach(spec, members, overlap)

    def _attach(self, spec: PartSpec, members: list[_Member], overlap: bool) -> None:
        """Up to 60 tries to lay `spec` against (or, with `overlap`, into) a random member."""
        m = self.maker
        for _ in range(60):
            base, bx, by, byaw = members[int(self.rng.integers(len(members)))]
            direction = float(self.rng.uniform(0, 2 * math.pi))
            yaw = float(self.rng.uniform(0, math.pi))
            reach = _support_half_m(base, byaw, direction) + _support_half_m(spec, yaw, direction)
            dist = (
                reach * float(self.rng.uniform(0.55, 0.75))
                if overlap
                else reach + float(self.rng.uniform(0, 1e-3))
            )
            x, y = bx + dist * math.cos(direction), by + dist * math.sin(direction)
            others = [p for p in self.placed if (p[1], p[2]) not in {(q[1], q[2]) for q in members}]
            if m._inside(spec, x, y, yaw) and m._clear(spec, x, y, others, 0.004):
                if overlap or _clear_of_members(spec, x, y, yaw, members, base):
                    self.put(spec, x, y, yaw)
                    members.append((spec, x, y, yaw))
                    break


def _clear_of_members(
    spec: PartSpec, x: float, y: float, yaw: float, members: list[_Member], base: PartSpec
) -> bool:
    """`spec` at (x, y, yaw) does not reach into any member's footprint but `base`'s (2 % slack)."""
    return all(
        math.hypot(x - mx, y - my)
        >= 0.98
        * (
            _support_half_m(m, myaw, math.atan2(y - my, x - mx))
            + _support_half_m(spec, yaw, math.atan2(y - my, x - mx))
        )
        or (m is base)
        for m, mx, my, myaw in members
    )


def _isolated_parts(gt: np.ndarray, region: np.ndarray, tray_ids: list[int], m_per_px: float) -> list[int]:
    """Ground-truth parts with no other part within `ISOLATION_M` and clear of the walls."""
    iso_px = ISOLATION_M / m_per_px
    wall_px = WALL_CLEARANCE_M / m_per_px
    ys, xs = np.nonzero(region)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    sub = gt[y0:y1, x0:x1]
    to_wall = cv2.distanceTransform(region[y0:y1, x0:x1].astype(np.uint8), cv2.DIST_L2, 5)
    out = []
    for k in tray_ids:
        mine = sub == k
        if not mine.any() or to_wall[mine].min() < wall_px:
            continue
        others = (sub >= 0) & ~mine
        if not others.any():
            out.append(k)
            continue
        to_other = cv2.distanceTransform((~others).astype(np.uint8), cv2.DIST_L2, 5)
        if to_other[mine].min() >= iso_px:
            out.append(k)
    return out


def _footprint(gt: np.ndarray, k: int) -> np.ndarray:
    """Part `k`'s pixels with its bore filled: background (-1) enclosed by its outer contour.

    The sim draws nuts and washers with their hole, and the segmentation fills bores by design;
    another part seen through a bore stays that part's."""
    mine = (gt == k).astype(np.uint8)
    contours, _ = cv2.findContours(mine, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    outline = cv2.drawContours(np.zeros_like(mine), contours, -1, 1, thickness=cv2.FILLED)
    return (mine > 0) | ((outline > 0) & (gt == -1))


def _match(seg: Segmentation, gt: np.ndarray, tray_ids: list[int]) -> dict[int, tuple[int, float]]:
    """For each ground-truth part, (best instance, IoU with its footprint); instance −1 when
    nothing overlaps."""
    out: dict[int, tuple[int, float]] = {}
    for k in tray_ids:
        mine = _footprint(gt, k)
        labels = seg.labels[mine]
        labels = labels[labels >= 0]
        if labels.size == 0:
            out[k] = (-1, 0.0)
            continue
        best, best_iou = -1, 0.0
        for idx in np.unique(labels):
            inst = seg.labels == idx
            iou = float((inst & mine).sum() / (inst | mine).sum())
            if iou > best_iou:
                best, best_iou = int(idx), iou
        out[k] = (best, best_iou)
    return out


def _execute(cell: Cell, grasp: Grasp, speeds: Speeds, tick_s: float) -> None:
    steps = detected_grasp_steps(cell, grasp, speeds=speeds, label="eval")
    runner = MotionRunner(cell, steps, name="eval grasp")
    runner.start()
    t0 = cell.clock.now_s()
    while runner.poll() is RunState.RUNNING:
        if cell.clock.now_s() - t0 > _GRASP_TIMEOUT_S:
            runner.cancel()
            raise CellError(f"the grasp did not finish within {_GRASP_TIMEOUT_S} s of sim time")
        cell.clock.advance(tick_s)
    cell.clock.advance(_AFTER_LIFT_S)


RANDOM_SCENES_PER_SET = 25
"""With random parts: a new set of catalogue parts, one of each family, every 25 scenes."""


@dataclass
class _SceneSet:
    """Scenes `indices`, laid out from `names` (None: every library part) on the cell of `loaded`."""

    loaded: LoadedConfig
    indices: range
    names: tuple[str, ...] | None = None


def run_grasp_eval(
    config_path: Path,
    *,
    scenes: int,
    seed: int,
    on_scene: Callable[[int, dict[str, Any]], None] | None = None,
    camera_profile: str | None = None,
    sim_overrides: dict[str, Any] | None = None,
    random_parts: bool = False,
) -> dict[str, Any]:
    """Render, detect, execute and score `scenes` tray scenes; returns the summary (JSON-able).

    `sim_overrides` replaces fields of the config's `sim:` section (`with_sim_overrides`, e.g.
    `calibration_error` or `camera_noise_scale` for a sensing sweep); `camera_profile` replaces
    `sim.camera_profile` (and wins over one in `sim_overrides`). The summary records both, and how
    far each simulated camera's true pose is from its configured extrinsics (`camera_pose_error`).

    `random_parts`: the scenes are laid out from random catalogue parts instead of the library's
    (`cell.app.synth.catalogue_parts`, drawn from `seed`): every `RANDOM_SCENES_PER_SET` scenes
    a new set of one part per family, added to the library as a user adds a part, so the cell
    knows the library's parts too; the summary lists the parts (`random_parts`)."""
    wall0 = time.perf_counter()
    overrides = dict(sim_overrides or {})
    if camera_profile is not None:
        overrides["camera_profile"] = camera_profile
    loaded = with_sim_overrides(load_config(config_path), **overrides)
    rng = np.random.default_rng(seed)
    tally = _Tally()
    drawn: dict[str, Any] | None = None
    with tempfile.TemporaryDirectory(prefix="cell-random-parts-") as tmp:
        if random_parts:
            sets, drawn = _random_part_sets(config_path, loaded, scenes, seed, Path(tmp), overrides)
        else:
            sets = [_SceneSet(loaded, range(scenes))]
        for scene_set in sets:
            pose_error = _run_scene_set(scene_set, config_path, seed, rng, tally, on_scene)
    summary = _summary(tally, scenes, seed, config_path, time.perf_counter() - wall0)
    summary["sim_overrides"] = overrides
    summary["camera_pose_error"] = pose_error
    summary["random_parts"] = drawn
    return summary


def _random_part_sets(
    config_path: Path, loaded: LoadedConfig, scenes: int, seed: int, tmp: Path, overrides: dict[str, Any]
) -> tuple[list[_SceneSet], dict[str, Any]]:
    """The scene sets of a random-parts evaluation, each with its catalogue parts written into a
    library of its own under `tmp` (the config's parts and the drawn ones), and what was drawn."""
    from cell.app.synth.catalogue_parts import (
        FAMILIES,
        config_with_library,
        draw_catalogue_parts,
        part_limits_check,
        write_library,
    )

    base = loaded.resolve(loaded.config.parts_dir)
    library = load_library(base)
    check = part_limits_check(loaded.config)
    sets, records, refusals = [], [], {}
    for k, first in enumerate(range(0, scenes, RANDOM_SCENES_PER_SET)):
        draw = draw_catalogue_parts(
            len(FAMILIES), seed, library=library, check=check, start=k * len(FAMILIES)
        )
        folder = write_library(tmp / f"set_{k}", [p.spec for p in draw.parts], base=base)
        config = config_with_library(config_path, tmp / f"set_{k}.yaml", folder)
        indices = range(first, min(first + RANDOM_SCENES_PER_SET, scenes))
        names = tuple(p.spec.name for p in draw.parts)
        sets.append(_SceneSet(with_sim_overrides(load_config(config), **overrides), indices, names))
        records.append(
            {"scenes": [indices.start, indices.stop - 1], "parts": [p.to_json() for p in draw.parts]}
        )
        for reason, n in draw.refusal_counts().items():
            refusals[reason] = refusals.get(reason, 0) + n
    return sets, {"sets": records, "refused_draws": refusals}


def _run_scene_set(
    scene_set: _SceneSet,
    config_path: Path,
    seed: int,
    rng: np.random.Generator,
    tally: _Tally,
    on_scene: Callable[[int, dict[str, Any]], None] | None,
) -> dict[str, dict[str, float]]:
    """Lay out, score and tally the set's scenes on a cell of its own; the cameras' pose errors."""
    cfg = scene_set.loaded.config
    cell = build_cell(scene_set.loaded, seed=seed, bin_count=0)
    if cell.sim is None:
        raise CellError(f"{config_path}: `cell eval grasps` needs the sim backend for every device")
    world = cell.sim.world
    cell.connect()
    try:
        pose_error = camera_pose_error(cell)
        cam = cfg.cameras[TRAY_CAMERA]
        view: ContainerView = view_of(
            cam.intrinsics.to_intrinsics(), cam.t_base_cam, cfg.geometry.manipulation_tray
        )
        region = view.region_mask()
        m_per_px = view.metres_per_pixel()
        library = cell.library
        classifier = PartClassifier(library)
        names = scene_set.names
        pool = world.pool if names is None else {k: v for k, v in world.pool.items() if k in names}
        maker = SceneMaker(library, cfg.geometry.manipulation_tray, pool)
        speeds = Speeds.from_cell(cell, 1.0)
        base = world.save_state()
        for i in scene_set.indices:
            kind = KINDS[i % len(KINDS)]
            n_parts = int(rng.integers(1, 21))
            layout = maker.make(rng, kind, n_parts)
            world.restore_state(base)
            world.place_on_tray(layout)
            record = _score_scene(
                cell,
                view,
                region,
                m_per_px,
                library,
                classifier,
                speeds,
                cfg.sim.tick_s,
                tally,
                scene=i,
                kind=kind,
            )
            record.update(scene=i, kind=kind, placed=len(layout))
            if on_scene is not None:
                on_scene(i, record)
        world.restore_state(base)
    finally:
        cell.close()
    return pose_error


def camera_pose_error(cell: Cell) -> dict[str, dict[str, float]]:
    """Per camera, how far the sim's true optical frame is from the configured extrinsics: the
    distance between the optical centres (mm) and the angle between the orientations (degrees)."""
    assert cell.sim is not None
    out = {}
    for name, cam in cell.config.cameras.items():
        true = cell.sim.world.camera_t_base_cam(name)
        configured = cam.t_base_cam
        turn = true[:3, :3] @ configured[:3, :3].T
        cos = float(np.clip((np.trace(turn) - 1.0) / 2.0, -1.0, 1.0))
        out[name] = {
            "translation_mm": round(1e3 * float(np.linalg.norm(true[:3, 3] - configured[:3, 3])), 4),
            "rotation_deg": round(math.degrees(math.acos(cos)), 4),
        }
    return out


def _score_scene(
    cell: Cell,
    view: ContainerView,
    region: np.ndarray,
    m_per_px: float,
    library: dict[str, PartSpec],
    classifier: PartClassifier,
    speeds: Speeds,
    tick_s: float,
    tally: _Tally,
    *,
    scene: int,
    kind: str,
) -> dict[str, Any]:
    """Score one laid-out scene into `tally`; returns the scene's record.

    Steps: capture the tray and its ground truth, segment and detect grasps (timed), score the
    segmentation against the truth, check recall on isolated parts, then execute the best
    feasible grasp (if any) and score what it lifted."""
    assert cell.sim is not None
    frame, gt, states, tray_ids = _observe_tray(cell, region)
    view = registered(view, frame.depth_m)  # as the cell's Sense leaf does
    seg, grasps = _detect(cell, frame, view, library, classifier, tally)

    tally.scenes += 1
    per_kind = tally.kind(kind)
    per_kind["scenes"] += 1
    _score_segmentation(seg, gt, tray_ids, states, tally, per_kind)
    isolated = _isolated_parts(gt, region, tray_ids, m_per_px)
    best = best_feasible(grasps)
    if isolated:
        tally.scenes_with_isolated += 1
        tally.scenes_with_isolated_found += int(best is not None)
    record: dict[str, Any] = {
        "parts": len(tray_ids),
        "instances": len(seg.instances),
        "isolated": len(isolated),
        "feasible": sum(g.feasible for g in grasps),
    }
    if best is None:
        if isolated:
            record["missed"] = [g.reason for g in grasps]
        return record
    tally.scenes_with_feasible += 1
    _execute_and_score(cell, best, seg, gt, states, speeds, tick_s, tally, per_kind, record, scene)
    return record


def _observe_tray(cell: Cell, region: np.ndarray) -> tuple[Any, np.ndarray, dict[int, Any], list[int]]:
    """A tray camera frame, the instance masks of the parts on the tray (others and pixels off
    the tray region −1), all part states by index, and the indices of the parts seen on the tray."""
    assert cell.sim is not None
    world = cell.sim.world
    frame = cell.cameras[TRAY_CAMERA].capture()
    gt = world.instance_masks(TRAY_CAMERA)
    states = {s.index: s for s in world.part_states()}
    tray_ids = [k for k, s in states.items() if s.container == "tray" and (gt == k).any()]
    gt = np.where(np.isin(gt, tray_ids) & region, gt, -1)
    return frame, gt, states, tray_ids


def _detect(
    cell: Cell,
    frame: Any,
    view: ContainerView,
    library: dict[str, PartSpec],
    classifier: PartClassifier,
    tally: _Tally,
) -> tuple[Segmentation, list[Grasp]]:
    """Segment the frame and detect grasps, timing both into `tally.detect_ms`."""
    t0 = time.perf_counter()
    seg = segment(frame, view, library, classifier=classifier)
    grasps = detect_grasps(frame, view, seg, cell.gripper, cell.config.gripper, library)
    tally.detect_ms.append((time.perf_counter() - t0) * 1e3)
    return seg, grasps


def _score_segmentation(
    seg: Segmentation,
    gt: np.ndarray,
    tray_ids: list[int],
    states: dict[int, Any],
    tally: _Tally,
    per_kind: dict[str, int],
) -> None:
    """Instance count, mask IoU and type (with its confusion row) against the ground truth."""
    tally.count_correct += int(len(seg.instances) == len(tray_ids))
    matches = _match(seg, gt, tray_ids)
    tally.gt_parts += len(tray_ids)
    for k, (idx, iou) in matches.items():
        tally.iou_sum += iou
        if idx >= 0 and iou >= 0.5:
            tally.typed += 1
            truth, guess = states[k].part, seg.instances[idx].part_type or "none"
            tally.typed_correct += int(guess == truth)
            per_kind["typed"] += 1
            per_kind["typed_correct"] += int(guess == truth)
            row = tally.confusion.setdefault(truth, {})
            row[guess] = row.get(guess, 0) + 1


def _grasp_target(seg: Segmentation, gt: np.ndarray, best: Grasp) -> int:
    """The ground-truth part under most of the grasped instance's pixels (−1 if none)."""
    inst_mask = seg.labels == best.instance
    under = gt[inst_mask]
    under = under[under >= 0]
    return int(np.bincount(under).argmax()) if under.size else -1


def _execute_and_score(
    cell: Cell,
    best: Grasp,
    seg: Segmentation,
    gt: np.ndarray,
    states: dict[int, Any],
    speeds: Speeds,
    tick_s: float,
    tally: _Tally,
    per_kind: dict[str, int],
    record: dict[str, Any],
    scene: int,
) -> None:
    """Execute the grasp, add what the gripper holds to `record`, and tally the lift (a failure
    record when it did not hold exactly one part)."""
    assert cell.sim is not None
    world = cell.sim.world
    target = _grasp_target(seg, gt, best)
    tally.executed += 1
    per_kind["executed"] += 1
    try:
        _execute(cell, best, speeds, tick_s)
    except CellError as exc:
        tally.motion_errors += 1
        record["error"] = str(exc)
    held = [s.index for s in world.part_states() if s.container == "gripper"]
    record.update(target=target, held=held, part_type=best.part_type, width_mm=round(best.width_m * 1e3, 2))
    _tally_lift(tally, per_kind, held, target)
    if len(held) != 1:
        tally.failures.append(_failure(scene, best, seg, states, held, target, record))


def _tally_lift(tally: _Tally, per_kind: dict[str, int], held: list[int], target: int) -> None:
    if len(held) == 1:
        tally.lifted_one += 1
        per_kind["lifted_one"] += 1
        tally.lifted_one_target += int(held[0] == target)
    elif not held:
        tally.lifted_none += 1
    else:
        tally.lifted_several += 1


def _failure(
    scene: int,
    best: Grasp,
    seg: Segmentation,
    states: dict[int, Any],
    held: list[int],
    target: int,
    record: dict[str, Any],
) -> dict[str, Any]:
    """What a grasp that did not lift exactly one part was aiming at, for the summary."""
    inst = seg.instances[best.instance]
    return {
        "scene": scene,
        "held": len(held),
        "part_type": best.part_type,
        "truth": states[target].part if target in states else None,
        "width_mm": round(best.width_m * 1e3, 2),
        "yaw_deg": round(math.degrees(best.yaw_rad), 1),
        "error": record.get("error"),
        "match_d2": round(inst.match_distance2, 2),
        "tilt_deg": round(math.degrees(inst.tilt_rad), 1),
        "height_mm": round(inst.height_m * 1e3, 2),
    }


def _summary(tally: _Tally, scenes: int, seed: int, config_path: Path, wall_s: float) -> dict[str, Any]:
    r = tally.ratio
    ms = sorted(tally.detect_ms)
    return {
        "scenes": scenes,
        "seed": seed,
        "config": str(config_path),
        "instance_count_accuracy": r(tally.count_correct, tally.scenes),
        "mask_iou_mean": r(tally.iou_sum, tally.gt_parts),
        "type_accuracy": r(tally.typed_correct, tally.typed),
        "feasible_precision": r(tally.lifted_one, tally.executed),
        "feasible_precision_target_part": r(tally.lifted_one_target, tally.executed),
        "feasible_recall": r(tally.scenes_with_isolated_found, tally.scenes_with_isolated),
        "counts": {
            "gt_parts": tally.gt_parts,
            "typed_parts": tally.typed,
            "scenes_with_isolated_part": tally.scenes_with_isolated,
            "scenes_with_isolated_part_and_feasible_grasp": tally.scenes_with_isolated_found,
            "scenes_with_feasible_grasp": tally.scenes_with_feasible,
            "executed": tally.executed,
            "lifted_exactly_one": tally.lifted_one,
            "lifted_the_targeted_part": tally.lifted_one_target,
            "lifted_none": tally.lifted_none,
            "lifted_several": tally.lifted_several,
            "motion_errors": tally.motion_errors,
        },
        "by_kind": {
            k: {
                **v,
                "type_accuracy": r(v["typed_correct"], v["typed"]),
                "feasible_precision": r(v["lifted_one"], v["executed"]),
            }
            for k, v in tally.by_kind.items()
        },
        "detect_ms_median": ms[len(ms) // 2] if ms else None,
        "type_confusion": tally.confusion,
        "failures": tally.failures[:20],
        "wall_s": round(wall_s, 1),
    }
