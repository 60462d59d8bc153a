"""Perception latency benchmarks on the shipped configuration (`cell bench perception`, `cell eval density`).

They time the pure perception functions (segmentation + grasp detection on a tray frame, the
density model on a bin frame) on the views, part library and gripper calibration of the config
files. Reading those files needs the config loaders and the gripper of `cell.runtime`, which
perception must not import, so the benchmarks live here, on top of both; the timed code is
exactly what the cell runs.
"""

from __future__ import annotations

import math
import os
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from cell.base.config import CameraConfig, Container, GripperConfig
from cell.base.hal import RGBDFrame
from cell.base.parts import PartSpec, load_library
from cell.base.yaml_files import read_yaml
from cell.runtime.config_loading import load_config
from cell.runtime.gripper import SoftGripper
from perception.density import DensityModel
from perception.density_checkpoint import load_checkpoint
from perception.grasps import GripperModel, detect_grasps
from perception.part_types import PartClassifier, synthetic_tray_frame
from perception.segmentation import segment
from perception.views import ContainerView, view_of

REPO = Path(__file__).resolve().parents[2]
"""The repository root, where `config/` and `models/` are."""


def nominal_bin_view() -> ContainerView:
    """The bin as seen by the bin camera of `config/cell.yaml` (for benchmarks and defaults)."""
    cfg = load_config(REPO / "config" / "sim.yaml").config
    cam = cfg.cameras["bin_camera"]
    b = cfg.geometry.bin
    return ContainerView(
        intrinsics=cam.intrinsics.to_intrinsics(),
        t_base_cam=cam.t_base_cam,
        floor_center_m=tuple(b.floor_center_m),
        inner_size_m=tuple(b.inner_size_m),
        wall_height_m=b.wall_height_m,
    )


def bench_density_ms(
    model: DensityModel | None = None,
    *,
    part_extents_m: Sequence[float] | None = None,
    repeats: int = 20,
    threads: int = 1,
    view: ContainerView | None = None,
) -> dict[str, float | bool]:
    """Wall time of `DensityModel.predict` on a 640×480 frame: crop, rescale, network, read-back
    (and, for a depth model, the depth frame's heights; where the model holds a count calibration
    for the default part, the calibration's reading of the depth frame).

    The default part is the library's smallest (`config/parts`), whose rescale makes the network's
    input largest: the worst case. One thread by default: on a busy machine with few cores, several
    OpenMP threads thrash and take many times one thread's time.

    Returns:
        {"density_ms": median, "density_p90_ms": 90th percentile, "density_half_turn_average": the
        model's setting (twice the network time when on), "input_px": W×H of the network input,
        "count_calibrated": whether the calibration ran}.
    """
    torch.set_num_threads(threads)
    if model is None:
        model = load_checkpoint(REPO / "models" / "density.pt")
    view = view or nominal_bin_view()
    part_name = None
    if part_extents_m is None:
        library = load_library(REPO / "config" / "parts")
        smallest = min(library.values(), key=lambda p: p.size_m)
        part_extents_m, part_name = smallest.extents_m, smallest.name
    rng = np.random.default_rng(0)
    frame = rng.integers(0, 255, (view.intrinsics.height, view.intrinsics.width, 3), dtype=np.uint8)
    depth_m = view.floor_depth_m() - rng.uniform(0.0, 0.02, frame.shape[:2]).astype(np.float32)
    size_m = max(part_extents_m)
    for _ in range(3):
        res = model.predict(frame, view, size_m, part_extents_m, depth_m, part_name)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = model.predict(frame, view, size_m, part_extents_m, depth_m, part_name)
        times.append((time.perf_counter() - t0) * 1000.0)
    return {
        "density_ms": float(np.median(times)),
        "density_p90_ms": float(np.percentile(times, 90)),
        "density_half_turn_average": model.half_turn_average,
        "input_px": float(res.density.shape[0] * res.density.shape[1]),
        "threads": float(threads),
        "count_calibrated": res.count_features is not None,
    }


def bench_fine_detect_ms(
    n_parts: int = 20,
    repeats: int = 30,
    *,
    frame: RGBDFrame | None = None,
    view: ContainerView | None = None,
    library: dict[str, PartSpec] | None = None,
    gripper: GripperModel | None = None,
    gripper_config: GripperConfig | None = None,
    seed: int = 0,
) -> dict[str, float | int | str]:
    """Latency of segmentation + grasp detection on one tray frame.

    Without `frame`, draws a synthetic 640×480 depth frame (`perception.part_types.
    synthetic_tray_frame`) of `n_parts` library parts scattered on the tray of
    `config/cell.yaml`. Reports the wall-clock median (and best, p90) over `repeats` after one
    warm-up, the median CPU time of this process, and the machine's load average (on a shared
    machine wall time grows with the load; CPU time much less).
    """
    source = "given frame"
    if frame is None or view is None or library is None or gripper is None or gripper_config is None:
        view, library, gripper, gripper_config = tray_setup_from_config()
        frame = None
    if frame is None:
        frame, _ = synthetic_tray_frame(view, scatter_parts(view, library, n_parts, seed))
        source = "synthetic depth frame (drawn from the part library, no sim)"
    classifier = PartClassifier(library)
    seg_ms: list[float] = []
    total_ms: list[float] = []
    cpu_ms: list[float] = []
    n_inst = n_feasible = 0
    load_before = os.getloadavg()[0]
    for k in range(repeats + 1):
        c0 = time.process_time()
        t0 = time.perf_counter()
        seg = segment(frame, view, library, classifier=classifier)
        t1 = time.perf_counter()
        grasps = detect_grasps(frame, view, seg, gripper, gripper_config, library)
        t2 = time.perf_counter()
        c2 = time.process_time()
        if k == 0:
            n_inst = len(seg.instances)
            n_feasible = sum(g.feasible for g in grasps)
            continue
        seg_ms.append((t1 - t0) * 1e3)
        total_ms.append((t2 - t0) * 1e3)
        cpu_ms.append((c2 - c0) * 1e3)
    ordered = sorted(total_ms)
    return {
        "fine_detect_ms": statistics.median(total_ms),
        "fine_detect_best_ms": ordered[0],
        "fine_detect_p90_ms": ordered[int(0.9 * (len(ordered) - 1))],
        "segment_ms": statistics.median(seg_ms),
        "grasps_ms": statistics.median(t - s for t, s in zip(total_ms, seg_ms, strict=True)),
        # CPU time of this process: what the code costs when the machine's cores are shared.
        "fine_detect_cpu_ms": statistics.median(cpu_ms),
        "load_average_1min": round(max(load_before, os.getloadavg()[0]), 2),
        "cpus": os.cpu_count() or 0,
        "n_parts": n_parts,
        "instances": n_inst,
        "feasible": n_feasible,
        "frame": f"{frame.depth_m.shape[1]}x{frame.depth_m.shape[0]} {source}",
        "repeats": repeats,
    }


def tray_setup_from_config() -> tuple[ContainerView, dict[str, PartSpec], GripperModel, GripperConfig]:
    """The tray view, part library and gripper of `config/cell.yaml` (for the benchmark).

    Reads the sections it needs directly, so no device backend is imported.
    """
    config_dir = REPO / "config"
    data = read_yaml(config_dir / "cell.yaml")
    cam = CameraConfig.model_validate(data["cameras"]["tray_camera"])
    tray = Container.model_validate(data["geometry"]["manipulation_tray"])
    gripper_config = GripperConfig.model_validate(data["gripper"])
    view = view_of(cam.intrinsics.to_intrinsics(), cam.t_base_cam, tray)
    library = load_library(config_dir / data.get("parts_dir", "parts"))
    # Only the calibration is used: no setpoint is ever sent.
    gripper = SoftGripper(None, gripper_config)  # type: ignore[arg-type]
    return view, library, gripper, gripper_config


def scatter_parts(
    view: ContainerView, library: dict[str, PartSpec], n_parts: int, seed: int
) -> list[tuple[PartSpec, float, float, float]]:
    """`n_parts` random library parts at random non-overlapping places on the tray floor."""
    rng = np.random.default_rng(seed)
    names = sorted(library)
    cx, cy, _ = view.floor_center_m
    hx, hy = view.inner_size_m[0] / 2 - 0.012, view.inner_size_m[1] / 2 - 0.012
    placed: list[tuple[PartSpec, float, float, float]] = []
    for _ in range(n_parts * 200):
        if len(placed) == n_parts:
            break
        spec = library[names[int(rng.integers(len(names)))]]
        x, y = cx + rng.uniform(-hx, hx), cy + rng.uniform(-hy, hy)
        r = spec.size_m / 2
        if all(math.hypot(x - px, y - py) > r + q.size_m / 2 + 0.001 for q, px, py, _ in placed):
            placed.append((spec, x, y, float(rng.uniform(0, math.pi))))
    return placed


def bench_sensor_model_ms(camera: Any, repeats: int = 30) -> dict[str, float | str]:
    """Wall time of a sim camera's sensor model on its current exact render (median and 90th
    percentile over `repeats`, after one warm-up): the cost the realistic profile adds to every
    capture, the renders excluded."""
    model = camera.sensor_model
    if model is None:
        return {f"sensor_model_{camera.name}_ms": 0.0, f"sensor_model_{camera.name}_p90_ms": 0.0}
    rgb, depth, material = camera.render_exact()
    times = []
    for k in range(repeats + 1):
        t0 = time.perf_counter()
        model.apply(rgb, depth, material)
        if k:
            times.append((time.perf_counter() - t0) * 1e3)
    ordered = sorted(times)
    return {
        f"sensor_model_{camera.name}_ms": statistics.median(times),
        f"sensor_model_{camera.name}_p90_ms": ordered[int(0.9 * (len(ordered) - 1))],
    }
