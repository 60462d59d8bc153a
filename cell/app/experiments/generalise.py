"""`cell experiment generalise`: parts the cell was never developed on, added as a user adds one.

For each of N random catalogue parts (`cell.app.synth.catalogue_parts`, every family, M2–M10,
lengths 0.3–4× the width, brass / steel / nylon) the experiment does what the README's *Adding a
part* says, then picks the part:

1. **The part file**: a library folder holding the config's part files and the drawn part's
   (`parts/<name>/library/`), and a cell config naming it (`parts/<name>/config.yaml`: the
   `--config` file with `parts_dir` and `models.density` replaced).
2. **The teach-in**: the README's two commands (`TEACH_IN`), run through the `cell` CLI itself in
   this process, with options that only say where: `--config` (the part's config) and
   `--workers 1` for `cell synth density`; `--model` (the config's density checkpoint) and
   `--out` (`parts/<name>/density.pt`) for `cell calibrate density`, so the committed checkpoint
   is never written.
3. **A short two-stage run**: the Table II protocol of `cell experiment compare` (a fresh pile of
   `pile` parts per cycle, one cycle of "pick one part" at `speed`, leftovers reflowed), two-stage
   only, `cycles` piles, in `parts/<name>/run/` (its protocol.json and trials.jsonl).

The parts are drawn in this process (their draws and the refusals are part of the summary);
each part is one task on a local pool (`cell.app.engines.LocalEngine`). A finished part is one
line of `parts.jsonl`, so a stopped run continues where it stopped: finished parts are not redone,
a part cut short keeps its rendered teach-in scenes, its calibrated checkpoint and its finished
cycles. `protocol.json` holds what decides the parts and the cycles and is checked on resume.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import json
import logging
import os
import time
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cell.app.engines import Engine, LocalEngine, Task
from cell.app.environment import environment_record
from cell.app.experiments.compare import (
    Protocol,
    TrialRecord,
    aggregate,
    density_model_identity,
    run_experiment,
    sensing_summary,
)
from cell.app.synth.catalogue_parts import (
    FAMILIES,
    CatalogueDraw,
    CataloguePart,
    config_with_library,
    draw_catalogue_parts,
    part_limits_check,
    write_library,
)
from cell.app.workers import init_sim_worker
from cell.base.errors import CellError, ConfigError
from cell.base.parts import PartSpec, load_library
from cell.runtime.config_loading import load_config, with_sim_overrides
from cell.runtime.ticklog import read_jsonl_records

log = logging.getLogger(__name__)

KIND = "generalise"
RESULTS_FILE = "parts.jsonl"
SUMMARY_FILE = "summary.json"
FIGURE_FILE = "success_vs_aspect.png"
DEFAULT_CYCLES = 5
DEFAULT_PILE = (100, 200)
TARGET_SUCCESS_RATE = 0.95
"""Two-stage success over all cycles of all parts."""
TARGET_PART_SUCCESS_RATE = 0.8
"""No part below this."""

TEACH_IN = (
    "synth density --out {data} --parts {part} --random-shapes 0 --scenes {scenes} --seed 200"
    " --frozen-fraction 0.5",
    "calibrate density --data {data}",
)
"""The README's *Adding a part* commands (after `cell`), with the data folder, the part and the
scene count to fill in; the experiment adds only options that say where (module docstring)."""
TEACH_IN_SCENES = 60
"""The README's scene count."""


@dataclass(frozen=True)
class GeneraliseProtocol:
    """Everything that decides the parts and their cycles; stored with the results, checked on resume."""

    parts: int
    seed: int
    config: str
    cycles: int = DEFAULT_CYCLES
    pile: tuple[int, int] = DEFAULT_PILE
    speed: float = 1.0
    teach_scenes: int = TEACH_IN_SCENES
    camera_profile: str = ""
    rough: str = "density"
    density_model: str = ""
    """The density checkpoint each part's calibration starts from (`density_model_identity`)."""

    def __post_init__(self) -> None:
        lo, hi = self.pile
        if not 1 <= lo <= hi <= 400:
            raise ConfigError(f"--pile {lo}-{hi}: need 1 <= MIN <= MAX <= 400 (e.g. 100-200)")
        if not 0.0 < self.speed <= 1.0:
            raise ConfigError(f"--speed {self.speed}: a fraction in (0, 1]")
        if self.parts < 1 or self.cycles < 1:
            raise ConfigError("--parts and --cycles: at least 1 each")
        if self.teach_scenes < 8:
            raise ConfigError(
                f"--teach-scenes {self.teach_scenes}: the count calibration needs at least 8 scenes"
                f" (the README's teach-in renders {TEACH_IN_SCENES})"
            )

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "kind": KIND, "environment": environment_record()}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> GeneraliseProtocol:
        fields = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        fields["pile"] = tuple(fields.get("pile", DEFAULT_PILE))
        return cls(**fields)


@dataclass(frozen=True)
class PartTask:
    """One part to add and pick (what a worker gets)."""

    index: int
    part: CataloguePart


@dataclass
class Cycle:
    """One cycle of a part's run: its outcome and, when it failed, why (the compare record's)."""

    trial: int
    bin_count: int
    outcome: str
    failure: str
    failed_at: str
    reason: str
    cycle_s: float
    rough_grabs: int
    landed_per_grab: list[int]


@dataclass
class PartResult:
    """One part (one line of parts.jsonl): what it is, its teach-in and its cycles."""

    index: int
    part: str
    family: str
    thread_mm: float
    material: str
    finish: str
    dimensions_mm: dict[str, Any]
    extents_mm: list[float]
    aspect_ratios: dict[str, float]
    density_kg_m3: float
    mass_g: float
    attempts: int
    teach_in: dict[str, Any] = field(default_factory=dict)
    cycles: list[Cycle] = field(default_factory=list)
    run: dict[str, Any] = field(default_factory=dict)  # `compare.aggregate` of its cycles
    error: str = ""  # the part could not be added or run (its cycles count as failed)
    wall_s: float = 0.0

    @property
    def planned_cycles(self) -> int:
        return int(self.run.get("planned_cycles", len(self.cycles)))

    @property
    def successes(self) -> int:
        return sum(c.outcome == "success" for c in self.cycles)

    @property
    def success_rate(self) -> float:
        n = max(self.planned_cycles, len(self.cycles))
        return self.successes / n if n else 0.0

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "successes": self.successes, "success_rate": self.success_rate}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> PartResult:
        fields = {k: v for k, v in data.items() if k in cls.__dataclass_fields__}
        fields["cycles"] = [Cycle(**c) for c in fields.get("cycles", [])]
        return cls(**fields)


# -- drawing the parts ---------------------------------------------------------------------------


def draw_parts(protocol: GeneraliseProtocol) -> CatalogueDraw:
    """The protocol's parts: drawn from its seed, never a part of its config's library, and each
    one the cell's limits accept."""
    loaded = load_config(protocol.config)
    library = load_library(loaded.resolve(loaded.config.parts_dir))
    check = part_limits_check(loaded.config)
    return draw_catalogue_parts(protocol.parts, protocol.seed, library=library, check=check)


def make_protocol(
    config: Path,
    *,
    parts: int,
    seed: int,
    cycles: int = DEFAULT_CYCLES,
    pile: tuple[int, int] = DEFAULT_PILE,
    speed: float = 1.0,
    teach_scenes: int = TEACH_IN_SCENES,
    camera_profile: str = "",
) -> GeneraliseProtocol:
    """The protocol for these options, with the config's rough estimator and its density
    checkpoint's identity."""
    loaded = with_sim_overrides(load_config(config), camera_profile=camera_profile or None)
    if any(
        getattr(loaded.config.devices, d).backend != "sim"
        for d in ("arm", "regulator", "bin_camera", "tray_camera")
    ):
        raise ConfigError(f"{config}: the generalise experiment needs every device on the sim backend")
    rough = loaded.config.task.rough_estimator
    return GeneraliseProtocol(
        parts=parts,
        seed=seed,
        config=str(config),
        cycles=cycles,
        pile=pile,
        speed=speed,
        teach_scenes=teach_scenes,
        camera_profile=camera_profile,
        rough=rough,
        density_model=density_model_identity(loaded, rough),
    )


# -- one part ------------------------------------------------------------------------------------


def teach_in_commands(
    data: Path, part: str, scenes: int, *, config: Path, model: Path, out: Path, camera_profile: str = ""
) -> list[list[str]]:
    """The README's teach-in for `part` (`TEACH_IN`) with the options that say where."""
    fill = {"data": str(data), "part": part, "scenes": str(scenes)}
    synth, calibrate = ([a.format(**fill) for a in command.split()] for command in TEACH_IN)
    synth += ["--config", str(config), "--workers", "1"]
    if camera_profile:
        synth += ["--camera-profile", camera_profile]
    calibrate += ["--model", str(model), "--out", str(out)]
    return [synth, calibrate]


@contextlib.contextmanager
def _quiet_cli() -> Iterator[None]:
    """The CLI's console and stdout silenced while a command runs inside the experiment."""
    from cell.app.cli import console

    was = console.quiet
    console.quiet = True
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            yield
    finally:
        console.quiet = was


def run_cli(args: Sequence[str]) -> None:
    """Run `cell ARGS` in this process, as the shell would (a CellError or a usage error raises)."""
    import click
    import typer

    import cell.app.commands.density  # noqa: F401 - registers `synth density`, `calibrate density`
    from cell.app.cli import app

    command = typer.main.get_command(app)
    try:
        with _quiet_cli():
            command.main(args=list(args), prog_name="cell", standalone_mode=False)
    except click.ClickException as exc:
        raise CellError(f"`cell {' '.join(args)}`: {exc.format_message()}") from None


class PartBench:
    """One worker: adds a part as a user would and runs its cycles (module docstring)."""

    def __init__(self, protocol: GeneraliseProtocol, out_dir: Path) -> None:
        self.protocol = protocol
        self.out_dir = out_dir
        self.config = Path(protocol.config).resolve()
        loaded = load_config(self.config)
        self.library_dir = loaded.resolve(loaded.config.parts_dir)
        self.model = (
            loaded.resolve(loaded.config.models["density"]) if "density" in loaded.config.models else None
        )

    def add_part(self, spec: PartSpec, folder: Path) -> Path:
        """Step 1: the part's library and the config that names it; returns the config."""
        library = write_library(folder / "library", [spec], base=self.library_dir)
        return config_with_library(
            self.config,
            folder / "config.yaml",
            library,
            density_model=folder / "density.pt",
            bin_part=spec.name,
        )

    def teach_in(self, spec: PartSpec, folder: Path, config: Path) -> dict[str, Any]:
        """Step 2: the README's teach-in, unless the part's checkpoint is there from a run before."""
        p = self.protocol
        target = folder / "density.pt"
        if self.model is None:
            raise ConfigError(f"{p.config}: models.density names no checkpoint to calibrate for the part")
        writing = folder / "density.partial.pt"  # renamed once written: a kill leaves no half checkpoint
        commands = teach_in_commands(
            folder / "calib",
            spec.name,
            p.teach_scenes,
            config=config,
            model=self.model,
            out=writing,
            camera_profile=p.camera_profile,
        )
        t0 = time.perf_counter()
        if not target.exists():
            for args in commands:
                run_cli(args)
            os.replace(writing, target)
        from perception.density_checkpoint import load_checkpoint

        calibration = load_checkpoint(target).meta.get("part_count_calibration", {}).get(spec.name, {})
        return {
            "commands": ["cell " + " ".join(c) for c in commands],
            "scenes": calibration.get("scenes"),
            "count_error_network": calibration.get("error_before"),
            "count_error_calibrated": calibration.get("error_after_loo"),
            "wall_s": round(time.perf_counter() - t0, 1),
        }

    def run_cycles(self, spec: PartSpec, folder: Path, config: Path) -> list[TrialRecord]:
        """Step 3: the Table II protocol on this part alone, two-stage, in `folder/run`."""
        p = self.protocol
        loaded = with_sim_overrides(load_config(config), camera_profile=p.camera_profile or None)
        trials = Protocol(
            parts=(spec.name,),
            trials=p.cycles,
            speed=p.speed,
            seed=p.seed,
            bin_count_range=p.pile,
            rough=p.rough,
            config=str(config),
            strategies=("two-stage",),
            density_model=density_model_identity(loaded, p.rough),
            camera_profile=p.camera_profile,
            sensing=sensing_summary(loaded.config.sim),
        )
        return run_experiment(trials, folder / "run", engine=LocalEngine(1))

    def run(self, task: PartTask) -> PartResult:
        t0 = time.perf_counter()
        spec = task.part.spec
        folder = self.out_dir / "parts" / spec.name
        result = PartResult(index=task.index, **_part_fields(task.part))
        config = self.add_part(spec, folder)
        result.teach_in = self.teach_in(spec, folder, config)
        records = self.run_cycles(spec, folder, config)
        result.cycles = [_cycle(r) for r in records]
        result.run = {**_run_figures(records), "planned_cycles": self.protocol.cycles}
        result.wall_s = round(time.perf_counter() - t0, 1)
        return result


def _part_fields(part: CataloguePart) -> dict[str, Any]:
    return {k: v for k, v in part.to_json().items() if k in PartResult.__dataclass_fields__}


def _cycle(r: TrialRecord) -> Cycle:
    return Cycle(
        trial=r.trial,
        bin_count=r.bin_count,
        outcome=r.outcome,
        failure=r.failure,
        failed_at="" if r.success else r.failed_at,
        reason=r.reason,
        cycle_s=r.cycle_s,
        rough_grabs=r.rough_grabs,
        landed_per_grab=list(r.landed_per_grab),
    )


def _run_figures(records: Sequence[TrialRecord]) -> dict[str, Any]:
    """The Table II figures of a part's cycles that the summary reports."""
    a = aggregate(records)
    keys = (
        "trials",
        "successes",
        "success_rate",
        "mean_cycle_s",
        "picks_per_hour",
        "mean_singulations",
        "mean_rough_grabs",
        "parts_per_rough_grab",
        "empty_rough_grabs",
        "failures",
        "failure_reasons",
        "mean_wall_s",
    )
    return {k: a.get(k) for k in keys}


_BENCH: PartBench | None = None


def init_worker(protocol_json: dict[str, Any], out_dir: str) -> None:
    """Pool initializer (also called in-process with `--jobs 1`): this process's bench."""
    global _BENCH
    init_sim_worker()
    _BENCH = PartBench(GeneraliseProtocol.from_json(protocol_json), Path(out_dir))


def run_one(task: PartTask) -> PartResult:
    assert _BENCH is not None, "worker not initialised"
    return _BENCH.run(task)


# -- the result folder ---------------------------------------------------------------------------


def read_results(path: Path) -> list[PartResult]:
    """The parts in a parts.jsonl (a line cut short by a kill is dropped)."""
    return read_jsonl_records(path, PartResult.from_json)


def prepare_out(out_dir: Path, protocol: GeneraliseProtocol) -> list[PartResult]:
    """Create `out_dir` (protocol.json) or, if it holds the same protocol, return the parts it has
    finished, so the run continues where it stopped. Only the number of parts may differ: part `i`
    depends on the seed and `i` alone, so a folder of 8 parts goes on to 30 (protocol.json then
    names the new count).

    Raises:
        CellError: the folder holds another experiment's results or another protocol's.
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    meta = out_dir / "protocol.json"
    old = _stored_protocol(meta) if meta.exists() else None
    if old is not None and dataclasses.replace(old, parts=protocol.parts) != protocol:
        differ = ", ".join(
            f"{k} {getattr(old, k)!r} (now {getattr(protocol, k)!r})"
            for k in GeneraliseProtocol.__dataclass_fields__
            if k != "parts" and getattr(old, k) != getattr(protocol, k)
        )
        raise CellError(f"{out_dir} holds results of another protocol: {differ}; choose another --out")
    if old != protocol:
        meta.write_text(json.dumps(protocol.to_json(), indent=2), encoding="utf-8")
    return read_results(out_dir / RESULTS_FILE)


def _stored_protocol(meta: Path) -> GeneraliseProtocol:
    try:
        data = json.loads(meta.read_text(encoding="utf-8"))
    except json.JSONDecodeError as exc:
        raise CellError(f"{meta}: not a protocol file ({exc}); choose another --out") from None
    if data.get("kind") != KIND:
        raise CellError(
            f"{meta.parent} holds results of another experiment ({data.get('kind', 'unknown')});"
            " choose another --out"
        )
    return GeneraliseProtocol.from_json(data)


def error_result(task: PartTask, protocol: GeneraliseProtocol, error: str) -> PartResult:
    """What a part that failed on its worker leaves: its cycles count as failed."""
    result = PartResult(index=task.index, **_part_fields(task.part))
    result.error = error
    result.run = {"planned_cycles": protocol.cycles}
    return result


def run_generalise(
    protocol: GeneraliseProtocol,
    out_dir: Path,
    *,
    draw: CatalogueDraw | None = None,
    engine: Engine | None = None,
    on_part: Callable[[PartResult], None] | None = None,
) -> list[PartResult]:
    """Add and run the parts not yet in `out_dir/parts.jsonl` on `engine` (default: this
    process), appending each as it finishes; every part of the protocol, in draw order."""
    engine = engine or LocalEngine(1)
    results = prepare_out(out_dir, protocol)
    draw = draw or draw_parts(protocol)
    drawn = {p.spec.name: p for p in draw.parts}
    for r in results:
        if r.part in drawn and r.dimensions_mm != _part_fields(drawn[r.part])["dimensions_mm"]:
            raise CellError(
                f"{out_dir}: {r.part} was {r.dimensions_mm} and is now drawn as"
                f" {_part_fields(drawn[r.part])['dimensions_mm']} (the part limits changed?);"
                " choose another --out"
            )
    results = [r for r in results if r.part in drawn]
    done = {r.part for r in results}
    todo = [PartTask(i, p) for i, p in enumerate(draw.parts) if p.spec.name not in done]
    with (out_dir / RESULTS_FILE).open("a", encoding="utf-8") as fh:
        task = Task(run_one, init_worker, (protocol.to_json(), str(out_dir.resolve())))
        for outcome in engine.run(task, todo):
            if outcome.ok:
                result: PartResult = outcome.result
            else:
                log.error("part %s failed: %s", outcome.spec.part.spec.name, outcome.error)
                result = error_result(outcome.spec, protocol, outcome.error)
            fh.write(json.dumps(result.to_json()) + "\n")
            fh.flush()
            results.append(result)
            if on_part is not None:
                on_part(result)
    order = {p.spec.name: i for i, p in enumerate(draw.parts)}
    return sorted(results, key=lambda r: order.get(r.part, len(order)))


# -- the summary and the plot ---------------------------------------------------------------------


def summarise(
    results: Sequence[PartResult],
    protocol: GeneraliseProtocol,
    draw: CatalogueDraw,
    wall_s: float,
    *,
    command: str = "",
) -> dict[str, Any]:
    """Success over all cycles (a part that failed to run counts its planned cycles as failed),
    the worst part, per family, the refused draws, the targets, and each part's record."""
    planned = sum(max(r.planned_cycles, len(r.cycles)) for r in results)
    successes = sum(r.successes for r in results)
    worst = min(results, key=lambda r: r.success_rate, default=None)
    per_family = {}
    for family in FAMILIES:
        mine = [r for r in results if r.family == family]
        if mine:
            n = sum(max(r.planned_cycles, len(r.cycles)) for r in mine)
            per_family[family] = {
                "parts": len(mine),
                "cycles": n,
                "success_rate": sum(r.successes for r in mine) / n if n else 0.0,
            }
    reasons: dict[str, int] = {}
    for r in results:
        for text, k in (r.run.get("failure_reasons") or {}).items():
            reasons[text] = reasons.get(text, 0) + k
        if r.error:
            reasons[f"error: {r.error}"] = reasons.get(f"error: {r.error}", 0) + 1
    overall = successes / planned if planned else 0.0
    sim_s = sum(c.cycle_s for r in results for c in r.cycles)
    below = [r.part for r in results if r.success_rate < TARGET_PART_SUCCESS_RATE]
    return {
        "protocol": protocol.to_json(),
        "command": command,
        "wall_s": round(wall_s, 1),
        "parts_done": len(results),
        "cycles": planned,
        "successes": successes,
        "success_rate": overall,
        "picks_per_hour": 3600.0 * successes / sim_s if sim_s > 0 else 0.0,
        "outcomes": dict(Counter(c.outcome for r in results for c in r.cycles).most_common()),
        "empty_rough_grabs": sum(int(r.run.get("empty_rough_grabs") or 0) for r in results),
        "rough_grabs": sum(c.rough_grabs for r in results for c in r.cycles),
        "worst_part": None if worst is None else {"part": worst.part, "success_rate": worst.success_rate},
        "parts_below_target": below,
        "per_family": per_family,
        "failure_reasons": dict(sorted(reasons.items(), key=lambda kv: -kv[1])),
        "refused_draws": len(draw.refusals),
        "refusals": draw.refusal_counts(),
        "mean_part_wall_s": float(np.mean([r.wall_s for r in results])) if results else 0.0,
        "targets": {
            "success_rate": {
                "target": TARGET_SUCCESS_RATE,
                "value": overall,
                "met": overall >= TARGET_SUCCESS_RATE,
            },
            "part_success_rate": {
                "target": TARGET_PART_SUCCESS_RATE,
                "value": None if worst is None else worst.success_rate,
                "met": bool(results) and not below,
            },
        },
        "parts": [r.to_json() for r in results],
    }


def success_figure(results: Sequence[PartResult]) -> bytes:
    """Success per part against its aspect ratios (axial length over width, and the bounding
    box's shortest over longest extent), one marker per family, as PNG bytes."""
    import matplotlib

    from cell.app.report.figures import FIGURE_DPI

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    markers = dict(zip(FAMILIES, ("h", "o", "s", "D", "^", "v"), strict=True))
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharey=True)
    panels = (
        ("axial", "axial length / width (log)", True),
        ("short_over_long", "shortest / longest extent", False),
    )
    for ax, (key, label, log_x) in zip(axes, panels, strict=True):
        for family in FAMILIES:
            mine = [r for r in results if r.family == family]
            if not mine:
                continue
            xs = [r.aspect_ratios[key] for r in mine]
            ys = [100 * r.success_rate for r in mine]
            ax.scatter(xs, ys, marker=markers[family], s=36, alpha=0.8, label=family)
            for x, y, r in zip(xs, ys, mine, strict=True):
                if r.success_rate < 1.0:
                    ax.annotate(
                        r.part.removeprefix("gen_"),
                        (x, y),
                        fontsize=6,
                        xytext=(3, -8),
                        textcoords="offset points",
                    )
        if log_x:
            ax.set_xscale("log")
        ax.axhline(100 * TARGET_PART_SUCCESS_RATE, ls="--", lw=0.8, color="tab:red")
        ax.set_xlabel(label)
        ax.set_ylim(-5, 110)
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("two-stage success (%)")
    axes[0].legend(fontsize=7, loc="lower left")
    n = sum(max(r.planned_cycles, len(r.cycles)) for r in results)
    ok = sum(r.successes for r in results)
    fig.suptitle(f"random catalogue parts: {ok}/{n} cycles succeeded over {len(results)} parts", fontsize=10)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=FIGURE_DPI)
    plt.close(fig)
    return buf.getvalue()


def save_outputs(out_dir: Path, summary: dict[str, Any], results: Sequence[PartResult]) -> None:
    (out_dir / SUMMARY_FILE).write_text(json.dumps(summary, indent=2), encoding="utf-8")
    if results:
        (out_dir / FIGURE_FILE).write_bytes(success_figure(results))
