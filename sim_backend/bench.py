"""Physics cost of the cell for several pile sizes: settled, and under a rough grab.

The rough grab is the realistic load: the gripper opens, descends into the pile until its tips
are 1 mm above the bin floor, closes and lifts, waking the parts it touches. Numbers are
measured on this machine each time; nothing is assumed. Wall-clock figures suffer when other
processes share the cores, so each row also gives the process's CPU time per step (what the
same work costs on an idle core) and the load average it ran under.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, dataclass

import numpy as np

from cell.base.config import CellConfig
from cell.base.parts import PartSpec
from sim_backend.world import SimWorld


@dataclass(frozen=True)
class BenchRow:
    parts: int
    part: str
    build_wall_s: float
    settle_sim_s: float
    settle_wall_s: float
    settled_ms_per_step: float
    settled_cpu_ms_per_step: float
    settled_rtf: float
    grab_ms_per_step: float
    grab_cpu_ms_per_step: float
    grab_rtf: float
    grab_cpu_rtf: float
    grab_sim_s: float
    grab_wall_s: float
    grab_peak_awake_dof: int
    parts_grabbed: int
    in_bin_after: int
    load_average_1min: float

    def as_dict(self) -> dict[str, float | int | str]:
        return asdict(self)


def _timed_steps(world: SimWorld, sim_s: float) -> tuple[float, float, int]:
    """(wall s, CPU s, steps) for `sim_s` of simulation."""
    n = int(round(sim_s / world.timestep_s))
    t0, c0 = time.perf_counter(), time.process_time()
    world.step(n)
    return time.perf_counter() - t0, time.process_time() - c0, n


def _run_until_idle(world: SimWorld, max_s: float, peak: list[int]) -> None:
    t0 = world.time_s
    while world.carriage.moving and world.time_s - t0 < max_s:
        world.step(10)
        peak[0] = max(peak[0], int(world.data.nv_awake))


def _dwell(world: SimWorld, sim_s: float, peak: list[int]) -> None:
    for _ in range(int(round(sim_s / world.timestep_s / 10))):
        world.step(10)
        peak[0] = max(peak[0], int(world.data.nv_awake))


def rough_grab(
    world: SimWorld, x_m: float, y_m: float, yaw_rad: float = 0.0, peak: list[int] | None = None
) -> int:
    """Open, descend into the pile at (x, y) until the tips are 1 mm above the bin floor,
    close, lift; returns the parts held after the lift. `peak[0]` gets the most awake dofs."""
    peak = [0] if peak is None else peak
    cfg = world.config
    floor_z = cfg.geometry.bin.floor_center_m[2]
    above = floor_z + cfg.geometry.bin.wall_height_m + cfg.motion.approach_height_m
    speed, accel = cfg.motion.speed_mps, cfg.motion.accel_mps2
    slow = cfg.motion.approach_speed_mps
    cal = cfg.gripper.calibration
    carriage, gas = world.carriage, world.pneumatics.state
    carriage.move_linear(np.array([x_m, y_m, above, yaw_rad]), speed, accel, world.time_s)
    gas.setpoint_kpa = cal[0][0]
    _run_until_idle(world, 3.0, peak)
    _dwell(world, 0.2, peak)
    carriage.move_linear(np.array([x_m, y_m, floor_z + 0.001, yaw_rad]), slow, accel, world.time_s)
    _run_until_idle(world, 3.0, peak)
    gas.setpoint_kpa = cal[-1][0]
    _dwell(world, 0.4, peak)
    carriage.move_linear(np.array([x_m, y_m, above + 0.05, yaw_rad]), slow, accel, world.time_s)
    _run_until_idle(world, 3.0, peak)
    _dwell(world, 0.2, peak)
    return world.count_in("gripper")


def bench_pile(
    config: CellConfig, library: dict[str, PartSpec], parts: int, *, part: str = "m5_nut", seed: int = 0
) -> BenchRow:
    t0 = time.perf_counter()
    world = SimWorld.build(
        config, library, seed=seed, bin_part=part, bin_count=0, tray_pool={}, bin_pool={part: parts}
    )
    build_wall = time.perf_counter() - t0
    t0 = time.perf_counter()
    settle_sim = world.reset_bin(part, parts, seed) if parts else 0.0
    settle_wall = time.perf_counter() - t0
    world.step(50)  # let the carriage settle at home; not part of either measurement
    settled_wall, settled_cpu, settled_n = _timed_steps(world, 1.0)
    cx, cy, _ = config.geometry.bin.floor_center_m
    sim0, t0, c0 = world.time_s, time.perf_counter(), time.process_time()
    peak = [0]
    grabbed = rough_grab(world, cx, cy, 0.0, peak)
    grab_wall = time.perf_counter() - t0
    grab_cpu = time.process_time() - c0
    grab_sim = world.time_s - sim0
    grab_n = int(round(grab_sim / world.timestep_s))
    row = BenchRow(
        parts=parts,
        part=part,
        build_wall_s=build_wall,
        settle_sim_s=settle_sim,
        settle_wall_s=settle_wall,
        settled_ms_per_step=settled_wall / settled_n * 1e3,
        settled_cpu_ms_per_step=settled_cpu / settled_n * 1e3,
        settled_rtf=settled_n * world.timestep_s / settled_wall,
        grab_ms_per_step=grab_wall / max(grab_n, 1) * 1e3,
        grab_cpu_ms_per_step=grab_cpu / max(grab_n, 1) * 1e3,
        grab_rtf=grab_sim / grab_wall,
        grab_cpu_rtf=grab_sim / max(grab_cpu, 1e-9),
        grab_sim_s=grab_sim,
        grab_wall_s=grab_wall,
        grab_peak_awake_dof=peak[0],
        parts_grabbed=grabbed,
        in_bin_after=world.count_in("bin"),
        load_average_1min=os.getloadavg()[0],
    )
    world.close()
    return row


def run_bench(
    config: CellConfig, library: dict[str, PartSpec], sizes: list[int], *, part: str = "m5_nut", seed: int = 0
) -> list[BenchRow]:
    return [bench_pile(config, library, n, part=part, seed=seed) for n in sizes]
