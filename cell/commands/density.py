"""`cell synth density`, `cell train density`, `cell eval density`: the rough stage's density model."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from cell.cli import console, eval_app, synth_app, train_app
from cell.config import LoadedConfig, load_config
from cell.errors import ConfigError
from cell.parts import PartSpec, load_library

log = logging.getLogger(__name__)

HELD_OUT_PARTS = ("m4x12_bolt", "m6_washer")
"""Library types never rendered into training data: the unseen-type evaluation."""
DEFAULT_MODEL = Path("models/density.pt")
DEFAULT_EVAL_DATA = Path("data/density_eval")
DEFAULT_FIGURE = Path("results/density_eval.png")


def _library(config_path: Path) -> tuple[LoadedConfig, dict[str, PartSpec]]:
    loaded = load_config(config_path)
    return loaded, load_library(loaded.resolve(loaded.config.parts_dir))


def _progress() -> Progress:
    return Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
    )


@synth_app.command("density")
def synth_density(
    out: Annotated[Path, typer.Option(help="output folder (resumable: scenes already there are skipped)")],
    scenes: Annotated[int, typer.Option(min=1, help="number of scenes")],
    seed: Annotated[int, typer.Option(help="base seed; scene i uses a seed derived from (seed, i)")] = 0,
    parts: Annotated[
        str, typer.Option(help="comma-separated library parts; default: the library less the held-out types")
    ] = "",
    random_shapes: Annotated[
        float,
        typer.Option(
            min=0.0,
            max=1.0,
            help="fraction of scenes with procedurally generated shapes; 0 = a balanced set over --parts",
        ),
    ] = 0.4,
    workers: Annotated[int, typer.Option(min=1, max=2, help="worker processes (at most 2)")] = 2,
    config: Annotated[Path, typer.Option(help="cell config (bin, bin camera, part library)")] = Path(
        "config/sim.yaml"
    ),
) -> None:
    """Render randomised bin scenes (RGB, depth, dots, GT density, manifest) for density training."""
    from sim_backend.synth_density import NominalCell, SynthSettings, generate

    loaded, library = _library(config)
    names = tuple(p.strip() for p in parts.split(",") if p.strip()) or tuple(
        n for n in sorted(library) if n not in HELD_OUT_PARTS
    )
    unknown = [n for n in names if n not in library]
    if unknown:
        known = ", ".join(sorted(library))
        raise ConfigError(f"--parts: unknown part(s) {unknown}; the library has: {known}")
    cfg = loaded.config
    cam = cfg.cameras["bin_camera"]
    intr = cam.intrinsics
    nominal = NominalCell(
        bin_inner_size_m=tuple(cfg.geometry.bin.inner_size_m),
        bin_wall_height_m=cfg.geometry.bin.wall_height_m,
        camera_height_m=float(cam.pose_in_base[2] - cfg.geometry.bin.floor_center_m[2]),
        width=intr.width,
        height=intr.height,
        fx=intr.fx,
        fy=intr.fy,
        cx=intr.cx,
        cy=intr.cy,
    )
    settings = SynthSettings(parts=names, random_fraction=random_shapes, nominal=nominal)
    with _progress() as bar:
        task = bar.add_task("rendering scenes", total=scenes)
        records = generate(
            out, scenes, seed, settings, library, workers=workers, progress=lambda n: bar.advance(task, n)
        )
    by_part: dict[str, int] = {}
    for r in records:
        by_part[r["part"]] = by_part.get(r["part"], 0) + 1
    console.print(f"{len(records)} scenes in {out} ({json.dumps(by_part)})")


@train_app.command("density")
def train_density(
    data: Annotated[Path, typer.Option(help="folder written by `cell synth density`")],
    out: Annotated[Path, typer.Option(help="checkpoint to write")] = DEFAULT_MODEL,
    epochs: Annotated[int, typer.Option(min=1, help="passes over the training scenes")] = 10,
    crops_per_scene: Annotated[int, typer.Option(min=1, help="augmented crops per scene and epoch")] = 2,
    device: Annotated[str, typer.Option(help="cpu or cuda")] = "cpu",
    threads: Annotated[int, typer.Option(min=1, help="torch CPU threads (1: fastest when busy)")] = 1,
    max_minutes: Annotated[float, typer.Option(help="stop (and save) after this wall time")] = 24.0,
    seed: Annotated[int, typer.Option()] = 0,
) -> None:
    """Train the density U-Net; prints validation figures per epoch and saves a checkpoint with metadata."""
    import sys

    import torch

    from perception.train_density import TrainSettings, train

    if device not in ("cpu", "cuda"):
        raise ConfigError(f"--device: '{device}'; allowed: cpu, cuda")
    if device == "cuda" and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is available to this torch; use --device cpu")
    settings = TrainSettings(
        epochs=epochs, crops_per_scene=crops_per_scene, seed=seed, max_minutes=max_minutes, threads=threads
    )
    with _progress() as bar:
        task = bar.add_task("training", total=None)

        def on_step(step: int, total: int, loss: float) -> None:
            bar.update(task, completed=step, total=total, description=f"training (loss {loss:.3f})")

        def on_epoch(epoch: int, s: dict) -> None:
            bar.console.print(
                f"epoch {epoch}: val count MAE {s['count_mae']:.1f},"
                f" relative {100 * s['relative_count_error']:.1f} %, bias {s['count_bias']:+.1f},"
                f" density MSE {s['density_mse']:.4f}, train loss {s['train_loss']:.4f}"
            )

        extra = {"held_out": list(HELD_OUT_PARTS), "command": " ".join(["cell", *sys.argv[1:]])}
        meta = train(data, out, settings, device=device, on_step=on_step, on_epoch=on_epoch, extra_meta=extra)
    console.print(f"saved {out} after {meta['steps']} steps in {meta['train_wall_s'] / 60:.1f} min")


@eval_app.command("density")
def eval_density(
    model: Annotated[Path, typer.Option(help="checkpoint from `cell train density`")] = DEFAULT_MODEL,
    data: Annotated[Path, typer.Option(help="held-out scenes from `cell synth density`")] = DEFAULT_EVAL_DATA,
    figure: Annotated[Path, typer.Option(help="PNG: image | GT | prediction")] = DEFAULT_FIGURE,
    as_json: Annotated[bool, typer.Option("--json", help="print the figures as JSON on stdout")] = False,
    threads: Annotated[int, typer.Option(min=1)] = 2,
) -> None:
    """Table I: per part type density MSE, count MAE and relative count error on held-out scenes."""
    import torch

    from perception.density import bench_density_ms, load_checkpoint
    from perception.train_density import evaluate

    torch.set_num_threads(threads)
    dm = load_checkpoint(model)
    result = evaluate(dm, data, held_out=tuple(dm.meta.get("held_out", HELD_OUT_PARTS)), figure_path=figure)
    result["model"] = str(model)
    result["bench"] = bench_density_ms(dm, threads=threads)
    if as_json:
        typer.echo(json.dumps(result, indent=1))
        return
    for part, s in result["per_part"].items():
        tag = "seen" if s["seen_in_training"] else "UNSEEN"
        console.print(
            f"{part:14s} {tag:6s} n={s['scenes']:2d}  MSE {s['density_mse']:.4f}  MAE {s['count_mae']:6.1f}"
            f"  rel {100 * s['relative_count_error']:5.1f} %  bias {s['count_bias']:+6.1f}"
        )
    console.print(f"figure: {figure}; density_ms {result['bench']['density_ms']:.1f}")
