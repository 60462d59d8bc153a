"""`cell experiment sensing`: how good the cameras' calibration and depth must be for the cell.

The sweep runs the fine-stage evaluation (`grasp_eval.run_grasp_eval`) and a short Table II (the
two-stage cycle on compare's piles, `compare.CompareBench`) at each level of two axes, one axis at
a time with the other at the config's value:

- calibration error (`sim.calibration_error`): each camera's true pose is off its configured
  extrinsics by a translation (mm) and a rotation (degrees), given as pairs, level by level; the
  directions of the error come from the config's `calibration_error.seed`;
- depth noise (`sim.camera_noise_scale`): a factor on the camera profile's depth noise.

A level is a set of `sim:` overrides (`with_sim_overrides`), applied to every cell built for it.
Every level sees the same tray scenes and the same piles (they depend on the seed, the part and
the trial only), so levels differ by their sensing alone; two levels with the same overrides run
once and share their results.

The work is a list of `SensingTask`s run on an engine (`cell.app.engines`): one fine-stage
evaluation per distinct level, then one compare trial per level, part and trial. The result
folder holds `sensing.partial.jsonl` while the sweep runs (the protocol, then one line per
finished task, so an interrupted sweep resumes with its missing tasks only), and at the end
`sensing.json` (one record per level) and `sensing.png`. A task that raises (twice, see the
engines) leaves its level recorded as failed, with the message; the other levels go on.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

from cell.app.engines import Engine, Task
from cell.app.environment import environment_differences, environment_record
from cell.app.experiments.compare import (
    TARGET_SUCCESS_RATE,
    CompareBench,
    Protocol,
    TrialRecord,
    TrialSpec,
    aggregate,
    density_model_identity,
    task_config,
    trial_specs,
)
from cell.app.experiments.compare.experiment import error_records
from cell.app.experiments.grasp_eval import run_grasp_eval
from cell.app.workers import init_sim_worker
from cell.base.config import CalibrationError, LoadedConfig, SimConfig
from cell.base.errors import ConfigError
from cell.base.parts import load_library
from cell.runtime.config_loading import with_sim_overrides

log = logging.getLogger(__name__)

KIND = "sensing"
PARTIAL_FILE = "sensing.partial.jsonl"
RESULT_FILE = "sensing.json"
PLOT_FILE = "sensing.png"
AXES = ("calibration", "noise")
STRATEGY = "two-stage"

DEFAULT_CALIBRATION_MM = (0.0, 1.0, 2.0, 3.0)
DEFAULT_CALIBRATION_DEG = (0.0, 0.3, 0.6, 1.0)
DEFAULT_NOISE_SCALES = (0.0, 1.0, 2.0, 4.0)

TARGET_FEASIBLE_PRECISION = 0.98
TARGET_FEASIBLE_RECALL = 0.95
TARGETS = {
    "two_stage_success_rate": TARGET_SUCCESS_RATE,
    "feasible_precision": TARGET_FEASIBLE_PRECISION,
    "feasible_recall": TARGET_FEASIBLE_RECALL,
}
"""What a level must reach to count as good enough: Table II's two-stage success rate, and the
fine stage's feasible precision (executed grasps that lifted exactly one part) and recall (scenes
with an isolated part where a feasible grasp was found)."""

Point = tuple[float, float, float]
"""A level's sensing: (calibration translation mm, calibration rotation deg, noise scale)."""


# --- the levels and what decides the sweep ---------------------------------------------------------


def parse_levels(text: str, option: str, unit: str) -> tuple[float, ...]:
    """The comma-separated non-negative numbers of `option` (e.g. '0,1,2,3'); a ConfigError naming
    the option for an empty list, a word or a negative level."""
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise ConfigError(f"{option}: no levels given; expected comma-separated {unit}, e.g. 0,1,2")
    values = []
    for item in items:
        try:
            value = float(item)
        except ValueError:
            raise ConfigError(
                f"{option}: '{item}' is not a number; expected comma-separated {unit}"
            ) from None
        if not math.isfinite(value):
            raise ConfigError(f"{option}: '{item}' is not a finite number of {unit}")
        if value < 0:
            raise ConfigError(f"{option}: {value:g} is negative; allowed: levels of 0 {unit} or more")
        values.append(value)
    return tuple(values)


@dataclass(frozen=True)
class Level:
    """One point of one axis: the sensing its cells are built with."""

    axis: str
    index: int
    translation_mm: float
    rotation_deg: float
    noise_scale: float

    @property
    def point(self) -> Point:
        return (self.translation_mm, self.rotation_deg, self.noise_scale)

    @property
    def label(self) -> str:
        if self.axis == "calibration":
            return f"{self.translation_mm:g} mm {self.rotation_deg:g}°"
        return f"× {self.noise_scale:g}"


def point_key(point: Point) -> str:
    t, r, n = point
    return f"{t:g}mm_{r:g}deg_x{n:g}"


@dataclass(frozen=True)
class SensingProtocol:
    """Everything that decides the sweep's tasks; stored with them, and checked on resume."""

    config: str
    scenes: int
    trials: int
    parts: tuple[str, ...]
    seed: int
    speed: float
    bin_count_range: tuple[int, int]
    rough: str
    density_model: str
    camera_profile: str
    calibration_mm: tuple[float, ...]
    calibration_deg: tuple[float, ...]
    noise_scales: tuple[float, ...]
    base_translation_mm: float
    base_rotation_deg: float
    calibration_seed: int
    base_noise_scale: float
    config_digest: str
    """sha256 (16 hex) of the validated config: a sweep is not resumed on an edited config."""

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "kind": KIND}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> SensingProtocol:
        known = {f.name for f in fields(cls)}
        values = {k: v for k, v in data.items() if k in known}
        for name in ("parts", "bin_count_range", "calibration_mm", "calibration_deg", "noise_scales"):
            values[name] = tuple(values[name])
        return cls(**values)

    def levels(self) -> list[Level]:
        """The calibration axis at the config's noise scale, then the noise axis at the config's
        calibration error."""
        out = [
            Level("calibration", i, t, r, self.base_noise_scale)
            for i, (t, r) in enumerate(zip(self.calibration_mm, self.calibration_deg, strict=True))
        ]
        out += [
            Level("noise", i, self.base_translation_mm, self.base_rotation_deg, n)
            for i, n in enumerate(self.noise_scales)
        ]
        return out

    def sim_overrides(self, point: Point) -> dict[str, Any]:
        """The `sim:` fields a level's cells are built with (`with_sim_overrides`)."""
        t, r, n = point
        return {
            "camera_profile": self.camera_profile,
            "camera_noise_scale": n,
            "calibration_error": {"translation_mm": t, "rotation_deg": r, "seed": self.calibration_seed},
        }

    def compare_protocol(self) -> Protocol:
        """The short Table II each level runs: the two-stage cycle on compare's piles."""
        return Protocol(
            parts=self.parts,
            trials=self.trials,
            speed=self.speed,
            seed=self.seed,
            bin_count_range=self.bin_count_range,
            rough=self.rough,
            config=self.config,
            strategies=(STRATEGY,),
            density_model=self.density_model,
        )

    def notes(self) -> list[str]:
        """What the operator should know about these levels (e.g. an axis that changes nothing)."""
        if self.camera_profile == "ideal":
            return ["the camera profile is 'ideal' (no depth noise): the noise axis changes nothing"]
        return []


def _bound(model: type, name: str) -> float:
    return next(m.le for m in model.model_fields[name].metadata if getattr(m, "le", None) is not None)


def _check_level(loaded: LoadedConfig, option: str, value: float, **overrides: Any) -> None:
    """A ConfigError naming `option` and the config's limit when the config refuses the level."""
    try:
        with_sim_overrides(loaded, **overrides)
    except ConfigError as exc:
        detail = "; ".join(line.strip() for line in str(exc).splitlines()[1:]) or str(exc)
        raise ConfigError(f"{option}: the level {value:g} is beyond the config's limit: {detail}") from None


def make_protocol(
    config_path: Path,
    *,
    scenes: int,
    trials: int,
    parts: Sequence[str],
    seed: int,
    speed: float,
    bin_count_range: tuple[int, int],
    calibration_mm: Sequence[float] = DEFAULT_CALIBRATION_MM,
    calibration_deg: Sequence[float] = DEFAULT_CALIBRATION_DEG,
    noise_scales: Sequence[float] = DEFAULT_NOISE_SCALES,
    camera_profile: str | None = None,
) -> SensingProtocol:
    """The sweep's protocol for a sim config, every level checked against the config's limits
    (a ConfigError naming the option and what is allowed)."""
    loaded = with_sim_overrides(task_config(config_path), camera_profile=camera_profile)
    sim = loaded.config.sim
    if len(calibration_mm) != len(calibration_deg):
        raise ConfigError(
            f"--calibration-mm and --calibration-deg pair level by level: {len(calibration_mm)} and "
            f"{len(calibration_deg)} levels given; give as many of each"
        )
    limits = {
        "--calibration-mm": (calibration_mm, _bound(CalibrationError, "translation_mm"), "mm"),
        "--calibration-deg": (calibration_deg, _bound(CalibrationError, "rotation_deg"), "°"),
        "--noise-scales": (noise_scales, _bound(SimConfig, "camera_noise_scale"), "×"),
    }
    for name, (values, top, unit) in limits.items():
        if not values:
            raise ConfigError(f"{name}: no levels given; allowed: levels from 0 to {top:g} {unit}")
        if min(values) < 0:
            raise ConfigError(
                f"{name}: {min(values):g} is negative; allowed: levels from 0 to {top:g} {unit}"
            )
    seed_cal = sim.calibration_error.seed
    for t in calibration_mm:
        cal = {"translation_mm": t, "rotation_deg": 0.0, "seed": seed_cal}
        _check_level(loaded, "--calibration-mm", t, calibration_error=cal)
    for r in calibration_deg:
        cal = {"translation_mm": 0.0, "rotation_deg": r, "seed": seed_cal}
        _check_level(loaded, "--calibration-deg", r, calibration_error=cal)
    for n in noise_scales:
        _check_level(loaded, "--noise-scales", n, camera_noise_scale=n)
    library = set(load_library(loaded.resolve(loaded.config.parts_dir)))
    unknown = [p for p in parts if p not in library]
    if unknown or not parts:
        raise ConfigError(
            f"--parts: unknown or no part(s) {unknown}; the library has: {', '.join(sorted(library))}"
        )
    rough = loaded.config.task.rough_estimator
    digest = hashlib.sha256(json.dumps(loaded.config.model_dump(mode="json"), sort_keys=True).encode())
    return SensingProtocol(
        config=str(config_path),
        scenes=scenes,
        trials=trials,
        parts=tuple(dict.fromkeys(parts)),
        seed=seed,
        speed=speed,
        bin_count_range=bin_count_range,
        rough=rough,
        density_model=density_model_identity(loaded, rough),
        camera_profile=sim.camera_profile,
        calibration_mm=tuple(float(v) for v in calibration_mm),
        calibration_deg=tuple(float(v) for v in calibration_deg),
        noise_scales=tuple(float(v) for v in noise_scales),
        base_translation_mm=sim.calibration_error.translation_mm,
        base_rotation_deg=sim.calibration_error.rotation_deg,
        calibration_seed=seed_cal,
        base_noise_scale=sim.camera_noise_scale,
        config_digest=digest.hexdigest()[:16],
    )


# --- the tasks and the workers -----------------------------------------------------------------------


@dataclass(frozen=True)
class SensingTask:
    """The fine-stage evaluation at a point (`trial` None), or one compare trial there."""

    point: Point
    trial: TrialSpec | None = None

    @property
    def key(self) -> str:
        what = "grasps" if self.trial is None else f"{STRATEGY} {self.trial.key}"
        return f"{what}@{point_key(self.point)}"


def sweep_tasks(protocol: SensingProtocol) -> list[SensingTask]:
    """The evaluations first (the long tasks), then the trials, grouped by point (a worker keeps
    the cells of the point it ran last)."""
    points = list(dict.fromkeys(level.point for level in protocol.levels()))
    specs = trial_specs(protocol.compare_protocol())
    return [SensingTask(p) for p in points] + [SensingTask(p, s) for p in points for s in specs]


class _Worker:
    """One process's state: the protocol, and the compare cells of the last point it ran."""

    def __init__(self, protocol: SensingProtocol) -> None:
        self.protocol = protocol
        self._bench: tuple[Point, CompareBench] | None = None

    def run(self, task: SensingTask) -> dict[str, Any]:
        p = self.protocol
        overrides = p.sim_overrides(task.point)
        if task.trial is None:
            summary = run_grasp_eval(Path(p.config), scenes=p.scenes, seed=p.seed, sim_overrides=overrides)
            return {"grasp_eval": summary, "environment": environment_record()}
        if self._bench is None or self._bench[0] != task.point:
            self._bench = None  # drop the previous point's cells before building these
            self._bench = (task.point, CompareBench(p.compare_protocol(), sim_overrides=overrides))
        records = self._bench[1].run_trial(task.trial)
        return {"records": [r.to_json() for r in records], "environment": environment_record()}


_WORKER: _Worker | None = None


def init_worker(protocol_json: dict[str, Any]) -> None:
    """Pool initializer (also called in-process with `--jobs 1`): this process's worker."""
    global _WORKER
    init_sim_worker()
    _WORKER = _Worker(SensingProtocol.from_json(protocol_json))


def run_task(task: SensingTask) -> dict[str, Any]:
    """One task on this process's worker (after `init_worker`)."""
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.run(task)


# --- the resumable sweep ----------------------------------------------------------------------------


def _differences(old: dict[str, Any], protocol: SensingProtocol) -> list[str]:
    """'key: stored -> now' for each field of a stored protocol unlike `protocol`'s."""
    new = json.loads(json.dumps(protocol.to_json()))  # tuples as the stored lists
    return [f"{k}: {old.get(k)!r} -> {new[k]!r}" for k in new if old.get(k) != new[k]]


def read_partial(out_dir: Path, protocol: SensingProtocol, *, resume: bool) -> dict[str, dict[str, Any]]:
    """The finished tasks of an interrupted sweep in `out_dir`, by key ({} when there is none).
    Without `resume` an interrupted sweep is an error (nothing done is lost), and so is one
    started with other options or on an edited config."""
    partial = out_dir / PARTIAL_FILE
    if not partial.exists():
        return {}
    if not resume:
        raise ConfigError(
            f"{out_dir} holds an interrupted sweep ({PARTIAL_FILE}): continue it with --resume, "
            "or choose another --out"
        )
    entries: dict[str, dict[str, Any]] = {}
    for line in partial.read_text(encoding="utf-8").splitlines():
        try:
            data = json.loads(line)
        except json.JSONDecodeError:
            continue  # the line a kill cut short
        if "protocol" in data:
            if diff := _differences(data["protocol"], protocol):
                raise ConfigError(
                    f"{partial}: the interrupted sweep was started with other options or another "
                    f"config ({'; '.join(diff)}): resume with the options it was started with, or "
                    "choose another --out"
                )
        elif "key" in data:
            entries[data["key"]] = data
    known = {t.key for t in sweep_tasks(protocol)}
    return {k: v for k, v in entries.items() if k in known}


def run_sweep(
    protocol: SensingProtocol,
    out_dir: Path,
    *,
    engine: Engine,
    resume: bool = False,
    on_task: Callable[[SensingTask, dict[str, Any]], None] | None = None,
) -> dict[str, dict[str, Any]]:
    """Run the tasks not yet finished in `out_dir` on `engine`, each finished task appended to
    the partial file as it ends; returns every task's entry by key (`{key, ok, result | error}`)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    entries = read_partial(out_dir, protocol, resume=resume)
    tasks = sweep_tasks(protocol)
    todo = [t for t in tasks if t.key not in entries]
    partial = out_dir / PARTIAL_FILE
    with partial.open("w", encoding="utf-8") as fh:  # rewritten: drops a line a kill cut short
        fh.write(json.dumps({"protocol": protocol.to_json()}) + "\n")
        for entry in entries.values():
            fh.write(json.dumps(entry) + "\n")
        fh.flush()
        for outcome in engine.run(Task(run_task, init_worker, (protocol.to_json(),)), todo):
            task = outcome.spec
            entry: dict[str, Any] = {"key": task.key, "ok": outcome.ok}
            if outcome.ok:
                entry["result"] = outcome.result
            else:
                log.error("%s failed: %s", task.key, outcome.error)
                entry["error"] = outcome.error
            fh.write(json.dumps(entry) + "\n")
            fh.flush()
            entries[task.key] = entry
            if on_task is not None:
                on_task(task, entry)
    return entries


# --- the summary ------------------------------------------------------------------------------------

GRASP_FIGURES = (
    "feasible_precision",
    "feasible_recall",
    "executed_success",
    "instance_count_accuracy",
    "mask_iou_mean",
    "type_accuracy",
)


def _grasp_figures(summary: dict[str, Any]) -> dict[str, Any]:
    """The fine stage's figures of a level; `executed_success` is the share of executed grasps
    that lifted exactly the part they aimed at."""
    figures = {k: summary.get(k) for k in GRASP_FIGURES if k != "executed_success"}
    figures["executed_success"] = summary.get("feasible_precision_target_part")
    figures["executed"] = summary["counts"]["executed"]
    figures["scenes"] = summary["scenes"]
    return figures


def level_record(
    level: Level, protocol: SensingProtocol, entries: dict[str, dict[str, Any]]
) -> dict[str, Any]:
    """One level of sensing.json: its overrides, status, fine-stage and Table II figures, and the
    environment its tasks ran in."""
    point = level.point
    errors: list[str] = []
    envs: list[dict[str, Any]] = []
    record: dict[str, Any] = {
        "axis": level.axis,
        "index": level.index,
        "label": level.label,
        "translation_mm": level.translation_mm,
        "rotation_deg": level.rotation_deg,
        "noise_scale": level.noise_scale,
        "overrides": protocol.sim_overrides(point),
    }
    grasps = entries.get(SensingTask(point).key)
    record["grasps"] = None
    if grasps is None:
        errors.append("fine-stage evaluation: not run")
    elif not grasps["ok"]:
        errors.append(f"fine-stage evaluation: {grasps['error']}")
    else:
        summary = grasps["result"]["grasp_eval"]
        record["grasps"] = _grasp_figures(summary)
        record["camera_pose_error"] = summary.get("camera_pose_error")
        envs.append(grasps["result"]["environment"])
    compare = protocol.compare_protocol()
    records: list[TrialRecord] = []
    for spec in trial_specs(compare):
        entry = entries.get(SensingTask(point, spec).key)
        error = "not run" if entry is None else entry.get("error", "")
        if entry is not None and entry["ok"]:
            records += [TrialRecord.from_json(r) for r in entry["result"]["records"]]
            envs.append(entry["result"]["environment"])
        else:
            errors.append(f"trial {spec.key}: {error}")
            records += error_records(spec, compare, error)
    table = aggregate(records)
    record["table_ii"] = {
        k: table[k]
        for k in ("trials", "successes", "success_rate", "mean_cycle_s", "picks_per_hour", "failures")
    }
    record["meets_targets"] = _meets(record)
    record["status"] = "failed" if errors else "ok"
    record["error"] = "; ".join(errors)
    record["environment"] = envs[0] if envs else None
    record["environment_differences"] = sorted(
        {d for e in envs[1:] for d in environment_differences(envs[0], e)}
    )
    if grasps is not None and grasps["ok"]:
        record["grasp_eval"] = grasps["result"]["grasp_eval"]
    return record


def _value(record: dict[str, Any], name: str) -> float | None:
    """A level's figure for target `name` (None when its evaluation did not run or had no case)."""
    if name == "two_stage_success_rate":
        return record["table_ii"]["success_rate"]
    return (record.get("grasps") or {}).get(name)


def _meets(record: dict[str, Any]) -> dict[str, bool | None]:
    values = {name: _value(record, name) for name in TARGETS}
    return {name: None if v is None else v >= TARGETS[name] for name, v in values.items()}


def tolerance(records: Sequence[dict[str, Any]], axis: str) -> dict[str, float] | None:
    """The largest level of `axis` at which it, and every smaller level, ran and met every target
    (None when even the smallest did not): how far the sensing may go."""
    mine = sorted(
        (r for r in records if r["axis"] == axis),
        key=lambda r: (
            (r["translation_mm"], r["rotation_deg"]) if axis == "calibration" else (r["noise_scale"],)
        ),
    )
    best = None
    for r in mine:
        if r["status"] != "ok" or not all(r["meets_targets"].values()):
            break
        best = r
    if best is None:
        return None
    if axis == "calibration":
        return {"translation_mm": best["translation_mm"], "rotation_deg": best["rotation_deg"]}
    return {"noise_scale": best["noise_scale"]}


def summarise(
    protocol: SensingProtocol, entries: dict[str, dict[str, Any]], *, wall_s: float, command: str = ""
) -> dict[str, Any]:
    """sensing.json: the protocol, one record per level (axis order), the targets, how far each
    axis may go within them, and this process's environment."""
    levels = [level_record(level, protocol, entries) for level in protocol.levels()]
    return {
        "kind": KIND,
        "protocol": protocol.to_json(),
        "command": command,
        "levels": levels,
        "targets": TARGETS,
        "within_targets_up_to": {axis: tolerance(levels, axis) for axis in AXES},
        "failed_levels": sum(r["status"] != "ok" for r in levels),
        "notes": protocol.notes(),
        "environment": environment_record(),
        "wall_s": round(wall_s, 1),
    }


def plot(summary: dict[str, Any], path: Path) -> None:
    """Two panels: two-stage success, feasible precision and recall against the calibration error
    and against the noise scale, with the targets as dashed lines (a failed level is a gap)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = (
        ("two_stage_success_rate", "two-stage success", "tab:blue", "o", 9),
        ("feasible_precision", "feasible precision", "tab:orange", "s", 7),
        ("feasible_recall", "feasible recall", "tab:green", "^", 5),
    )
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2), dpi=120, sharey=True)
    for ax, axis in zip(axes, AXES, strict=True):
        mine = [r for r in summary["levels"] if r["axis"] == axis]
        if axis == "calibration":
            mine.sort(key=lambda r: (r["translation_mm"], r["rotation_deg"]))
            xs = [r["translation_mm"] for r in mine]
            ax.set_xticks(xs, [f"{r['translation_mm']:g} mm\n{r['rotation_deg']:g}°" for r in mine])
            ax.set_xlabel("calibration error (translation / rotation)")
        else:
            mine.sort(key=lambda r: r["noise_scale"])
            xs = [r["noise_scale"] for r in mine]
            ax.set_xticks(xs, [f"×{x:g}" for x in xs])
            ax.set_xlabel("depth noise scale (camera_noise_scale)")
        for name, label, colour, marker, size in series:
            ys = [_value(r, name) for r in mine]
            ys_or_gap = [math.nan if y is None else y for y in ys]
            ax.plot(xs, ys_or_gap, marker=marker, markersize=size, color=colour, alpha=0.85, label=label)
            target = TARGETS[name]
            ax.axhline(target, color=colour, linestyle="--", linewidth=1, alpha=0.7, label=f"≥ {target:g}")
        for x, r in zip(xs, mine, strict=True):
            if r["status"] != "ok":
                ax.annotate("failed", (x, 0.02), color="tab:red", ha="center", fontsize=8)
        ax.set_ylim(0.0, 1.05)
        ax.grid(alpha=0.3)
    p = summary["protocol"]
    axes[0].set_ylabel("rate (dashed: target)")
    axes[0].set_title(f"calibration error (noise × {p['base_noise_scale']:g})")
    axes[1].set_title(
        f"depth noise, {p['camera_profile']} "
        f"({p['base_translation_mm']:g} mm / {p['base_rotation_deg']:g}° calibration error)"
    )
    handles, labels = axes[1].get_legend_handles_labels()
    order = [*range(0, len(handles), 2), *range(1, len(handles), 2)]  # the series, then their targets
    axes[1].legend(
        [handles[i] for i in order], [labels[i] for i in order], loc="lower left", fontsize=8, ncols=2
    )
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def save_outputs(
    protocol: SensingProtocol,
    entries: dict[str, dict[str, Any]],
    out_dir: Path,
    *,
    wall_s: float,
    command: str = "",
) -> dict[str, Any]:
    """Write sensing.json and sensing.png, then drop the partial file; returns the summary."""
    summary = summarise(protocol, entries, wall_s=wall_s, command=command)
    (out_dir / RESULT_FILE).write_text(json.dumps(summary, indent=2), encoding="utf-8")
    plot(summary, out_dir / PLOT_FILE)
    (out_dir / PARTIAL_FILE).unlink(missing_ok=True)
    return summary
