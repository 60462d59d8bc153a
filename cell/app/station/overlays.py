"""Camera images with perception's overlay, drawn with OpenCV on request (never per tick).

Inputs are the blackboard values the run loop copied after its last tick (`Session.perception`):
- bin: the bin frame, the density model's heat map (`DensityRoughEstimator.last_result`) and the
  rough grasp candidates, the one grabbed (or to be grabbed) drawn with its closing axis;
- tray: the tray frame, the segmentation's instance masks and outlines with their part types,
  the grasps (feasible green, others red) with finger footprints, the selected grasp and the
  planned push.

A rendering is cached until one of its inputs is replaced, so polling the image costs nothing
between ticks that changed it.
"""

from __future__ import annotations

import math
import threading
from typing import Any

import cv2
import numpy as np

from cell.base.geometry import project_points
from trees import keys

_FEASIBLE = (60, 220, 60)
_INFEASIBLE = (230, 60, 60)
_SELECTED = (255, 220, 0)
_PUSH = (255, 120, 255)


def _palette(i: int) -> tuple[int, int, int]:
    hue = (i * 47) % 180
    hsv = np.uint8([[[hue, 200, 255]]])
    r, g, b = cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB)[0, 0]
    return int(r), int(g), int(b)


def _pt(uv: Any) -> tuple[int, int]:
    return int(round(float(uv[0]))), int(round(float(uv[1])))


def _axis_px(view: Any, x: float, y: float, z: float, yaw: float, half_m: float) -> tuple[Any, Any]:
    """The two pixel ends of a segment of half length `half_m` through (x, y, z) along `yaw` (base)."""
    dx, dy = math.cos(yaw) * half_m, math.sin(yaw) * half_m
    uv = project_points(
        np.array([[x - dx, y - dy, z], [x + dx, y + dy, z]]), view.intrinsics, view.t_base_cam
    )
    return _pt(uv[0]), _pt(uv[1])


def draw_bin(frame: Any, candidates: Any, attempt: int, density: Any, view: Any) -> np.ndarray:
    img = np.ascontiguousarray(frame.color[..., :3]).copy()
    if density is not None and getattr(density, "density", None) is not None:
        u0, v0, u1, v1 = (int(v) for v in density.roi)
        u1, v1 = min(u1, img.shape[1]), min(v1, img.shape[0])
        if u1 > u0 and v1 > v0:
            d = np.asarray(density.density, dtype=np.float32)
            peak = float(d.max()) if d.size else 0.0
            if peak > 0:
                heat = cv2.resize(d / peak, (u1 - u0, v1 - v0), interpolation=cv2.INTER_LINEAR)
                colour = cv2.applyColorMap(np.uint8(np.clip(heat, 0, 1) * 255), cv2.COLORMAP_JET)[..., ::-1]
                alpha = (np.clip(heat, 0, 1) * 0.6)[..., None]
                roi = img[v0:v1, u0:u1].astype(np.float32)
                img[v0:v1, u0:u1] = (roi * (1 - alpha) + colour * alpha).astype(np.uint8)
    if candidates:
        chosen = min(max(attempt - 1, 0), len(candidates) - 1)
        for i, cand in enumerate(candidates):
            colour = _SELECTED if i == chosen else (255, 255, 255)
            centre = _pt(cand.pixel)
            cv2.circle(img, centre, 6 if i == chosen else 4, colour, 2, cv2.LINE_AA)
            cv2.putText(img, f"{cand.expected_count:.1f}", (centre[0] + 6, centre[1] - 6),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)  # fmt: skip
            if i == chosen and view is not None:
                a, b = _axis_px(view, cand.x_m, cand.y_m, view.floor_z_m, cand.yaw_rad, 0.02)
                cv2.line(img, a, b, _SELECTED, 2, cv2.LINE_AA)
    return img


def draw_tray(frame: Any, seg: Any, grasps: Any, selected: Any, push: Any, view: Any) -> np.ndarray:
    img = np.ascontiguousarray(frame.color[..., :3]).copy()
    if seg is not None and getattr(seg, "labels", None) is not None and seg.labels.shape == img.shape[:2]:
        overlay = img.copy()
        for inst in seg.instances:
            overlay[seg.labels == inst.index] = _palette(inst.index)
        img = cv2.addWeighted(overlay, 0.35, img, 0.65, 0)
        for inst in seg.instances:
            contour = np.round(np.asarray(inst.contour_px)).astype(np.int32).reshape(-1, 1, 2)
            if len(contour) >= 2:
                cv2.polylines(img, [contour], True, _palette(inst.index), 1, cv2.LINE_AA)
            label = inst.part_type or "?"
            cv2.putText(img, label, _pt(inst.centroid_px), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                        (255, 255, 255), 1, cv2.LINE_AA)  # fmt: skip
    for grasp in grasps or []:
        colour = _FEASIBLE if grasp.feasible else _INFEASIBLE
        if grasp.feasible:
            for finger in grasp.fingers_px:
                poly = np.round(np.asarray(finger)).astype(np.int32).reshape(-1, 1, 2)
                if poly.size and np.any(poly):
                    cv2.polylines(img, [poly], True, colour, 1, cv2.LINE_AA)
        s1, s2 = grasp.contacts_px
        cv2.line(img, _pt(s1), _pt(s2), colour, 1, cv2.LINE_AA)
    if selected is not None:
        s1, s2 = selected.contacts_px
        cv2.line(img, _pt(s1), _pt(s2), _SELECTED, 2, cv2.LINE_AA)
        cv2.circle(img, _pt(selected.center_px), 4, _SELECTED, 2, cv2.LINE_AA)
    if push is not None and view is not None:
        z = view.floor_z_m
        uv = project_points(
            np.array([[*push.start_xy_m, z], [*push.end_xy_m, z]]), view.intrinsics, view.t_base_cam
        )
        cv2.arrowedLine(img, _pt(uv[0]), _pt(uv[1]), _PUSH, 2, cv2.LINE_AA, tipLength=0.2)
        cv2.putText(img, push.method, _pt(uv[0]), cv2.FONT_HERSHEY_SIMPLEX, 0.4, _PUSH, 1, cv2.LINE_AA)
    return img


class Overlays:
    """PNGs of the two cameras with their overlays, cached per set of inputs."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._cache: dict[str, tuple[tuple[Any, ...], bytes]] = {}  # inputs held, compared by identity

    def png(self, camera: str, perception: dict[str, Any], views: dict[str, Any]) -> bytes | None:
        """The camera's ("bin" or "tray") latest frame with its overlay as PNG; None before any frame."""
        if camera == "bin":
            inputs = (
                perception.get(keys.BIN_FRAME),
                perception.get(keys.ROUGH_CANDIDATES),
                perception.get(keys.ROUGH_ATTEMPT),
                perception.get("density"),
            )
        else:
            inputs = (
                perception.get(keys.TRAY_FRAME),
                perception.get(keys.TRAY_SEGMENTATION),
                perception.get(keys.GRASPS),
                perception.get(keys.SELECTED_GRASP),
                perception.get(keys.PUSH_PLAN),
            )
        frame = inputs[0]
        if frame is None or getattr(frame, "color", None) is None:
            return None
        with self._lock:
            cached = self._cache.get(camera)
        if cached is not None and all(
            a is b or (isinstance(a, int) and a == b) for a, b in zip(cached[0], inputs, strict=True)
        ):
            return cached[1]
        if camera == "bin":
            _, cands, attempt, density = inputs
            density = density if frame.camera in ("", "bin_camera") else None
            img = draw_bin(frame, cands, int(attempt or 0), density, views.get("bin"))
        else:
            _, seg, grasps, selected, push = inputs
            img = draw_tray(frame, seg, grasps, selected, push, views.get("tray"))
        ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        if not ok:
            return None
        data = buf.tobytes()
        with self._lock:
            self._cache[camera] = (inputs, data)
        return data
