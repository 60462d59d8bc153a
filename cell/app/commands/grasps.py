"""`cell eval grasps` and `cell bench perception`: the fine stage, measured."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from cell.app.cli import bench_app, console, eval_app
from cell.app.commands.options import CameraProfileOpt
from cell.base.errors import CellError

log = logging.getLogger(__name__)
_SIM_CONFIG = Path("config/sim.yaml")


@eval_app.command("grasps")
def eval_grasps(
    scenes: int = typer.Option(20, min=1, help="number of tray scenes (kinds cycle: isolated, touching, …)"),
    seed: int = typer.Option(0, help="seed of the scene generator and the sim world"),
    json_out: bool = typer.Option(False, "--json", help="print the summary as JSON on stdout"),
    config: Annotated[Path, typer.Option(help="a cell config with every device on sim")] = _SIM_CONFIG,
    camera_profile: CameraProfileOpt = None,
    random_parts: bool = typer.Option(
        False,
        "--random-parts",
        help="lay the scenes out from random catalogue parts (one of each family, a new set every"
        " 25 scenes, added to the library) instead of the library's parts",
    ),
) -> None:
    """Render tray scenes, segment, detect grasps, execute the best one in sim, score against truth."""
    from cell.app.experiments.grasp_eval import run_grasp_eval

    if json_out:
        summary = run_grasp_eval(
            config, scenes=scenes, seed=seed, camera_profile=camera_profile, random_parts=random_parts
        )
        typer.echo(json.dumps(summary, indent=2))
        return
    progress = Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
    )
    with progress:
        task = progress.add_task("tray scenes", total=scenes)

        def on_scene(i: int, record: dict[str, Any]) -> None:
            progress.update(
                task, advance=1, description=f"scene {i} ({record['kind']}, {record['parts']} parts)"
            )

        summary = run_grasp_eval(
            config,
            scenes=scenes,
            seed=seed,
            on_scene=on_scene,
            camera_profile=camera_profile,
            random_parts=random_parts,
        )
    if (drawn := summary["random_parts"]) is not None:
        parts = [p["part"] for s in drawn["sets"] for p in s["parts"]]
        console.print(
            f"{'random parts':>26}: {len(parts)} in {len(drawn['sets'])} sets ({parts[0]} … {parts[-1]}),"
            f" {sum(drawn['refused_draws'].values())} draws refused"
        )
    for key in (
        "instance_count_accuracy",
        "mask_iou_mean",
        "type_accuracy",
        "feasible_precision",
        "feasible_recall",
    ):
        value = summary[key]
        console.print(f"{key:>26}: " + ("n/a" if value is None else f"{value:.3f}"))
    console.print(f"{'counts':>26}: {summary['counts']}")
    console.print(f"{'wall':>26}: {summary['wall_s']} s")


@bench_app.command("perception")
def bench_perception(
    json_out: bool = typer.Option(False, "--json", help="print the figures as JSON on stdout"),
    parts: int = typer.Option(20, min=1, max=60, help="parts on the tray frame"),
    repeats: int = typer.Option(30, min=1, help="timed repetitions (after one warm-up)"),
    drawn: bool = typer.Option(
        False, "--drawn", help="time a depth frame drawn from the part library instead of a sim camera's"
    ),
    config: Annotated[
        Path, typer.Option(help="cell config whose sim cameras render the frames")
    ] = _SIM_CONFIG,
    camera_profile: CameraProfileOpt = None,
) -> None:
    """Fine-stage latency (segmentation + grasp detection) on a tray frame from the sim camera
    (through its sensor model), the sensor model's own cost on the tray and bin frames, and the
    density model's latency if a checkpoint is present."""
    from cell.app.benchmarks import bench_density_ms, bench_fine_detect_ms

    if drawn:
        figures: dict[str, Any] = dict(bench_fine_detect_ms(parts, repeats))
    else:
        figures = _bench_on_sim_frame(config, parts, repeats, camera_profile)
    try:
        figures.update(bench_density_ms())
    except CellError as exc:
        figures["density_ms"] = None
        figures["density_skipped"] = str(exc)
    if json_out:
        typer.echo(json.dumps(figures, indent=2))
    else:
        for key, value in figures.items():
            text = f"{value:.2f}" if isinstance(value, float) else str(value)
            console.print(f"{key:>22}: {text}")


def _bench_on_sim_frame(config: Path, parts: int, repeats: int, camera_profile: str | None) -> dict[str, Any]:
    import numpy as np

    from cell.app.benchmarks import bench_fine_detect_ms, bench_sensor_model_ms
    from cell.app.commands.options import load_with_sensing
    from cell.app.experiments.grasp_eval import TRAY_CAMERA, SceneMaker
    from cell.runtime.factory import build_cell
    from perception.container_registration import registered
    from perception.views import view_of

    loaded = load_with_sensing(config, camera_profile)
    cfg = loaded.config
    cell = build_cell(loaded)
    if cell.sim is None:
        raise CellError(f"{config}: timing a sim frame needs the sim backend (or pass --drawn)")
    cell.connect()
    try:
        maker = SceneMaker(cell.library, cfg.geometry.manipulation_tray, cell.sim.world.pool)
        cell.sim.world.place_on_tray(maker.make(np.random.default_rng(0), "mixed", parts))
        frame = cell.cameras[TRAY_CAMERA].capture()
        cam = cfg.cameras[TRAY_CAMERA]
        view = view_of(cam.intrinsics.to_intrinsics(), cam.t_base_cam, cfg.geometry.manipulation_tray)
        view = registered(view, frame.depth_m)
        figures = dict(
            bench_fine_detect_ms(
                parts,
                repeats,
                frame=frame,
                view=view,
                library=cell.library,
                gripper=cell.gripper,
                gripper_config=cfg.gripper,
            )
        )
        figures["frame"] = (
            f"{frame.depth_m.shape[1]}x{frame.depth_m.shape[0]} rendered by the sim ({parts} parts placed),"
            f" camera profile {cfg.sim.camera_profile}"
        )
        for name in ("tray_camera", "bin_camera"):
            camera = cell.cameras[name]
            figures.update(bench_sensor_model_ms(getattr(camera, "inner", camera), repeats))
        figures["bin_parts"] = cfg.sim.bin_count
        return figures
    finally:
        cell.close()
