"""The singulation results written out: trial rows as CSV, the summary with its targets, Fig. 7.

A results folder keeps the trials of each sensing mode (`ground_truth`, `perception`): a run of
one mode replaces that mode's trials and keeps the other's, so the summary (`summary.json`:
`{"modes": {mode: summary}}`) and the plot (one panel per mode) show both side by side. Each
mode's summary is computed from its trial results alone, so a CSV written with `append` and a
summary of all trials agree; its wall time and options are the run's that made it. The plot is
drawn with matplotlib's Agg backend (no display needed). Folders written before the modes were
kept hold ground-truth trials only (`mode_summaries` reads them as such).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from cell.app.environment import environment_record
from cell.app.experiments.singulation.bench import GROUND_TRUTH, MODES, PERCEPTION, TrialResult

CSV_FIELDS = [f for f in TrialResult.__dataclass_fields__ if f != "used"]
_REQUIRED = ("method", "size", "trial", "seed")
MODE_TITLES = {GROUND_TRUTH: "ground truth", PERCEPTION: "perception (tray camera)"}
PERCEPTION_COUNTS = ("looks", "miscounted_looks", "false_singulations", "missed_singulations")


def write_csv(results: Iterable[TrialResult], path: Path, *, append: bool = False) -> None:
    """Write trial rows; with `append`, add to the file (header only when it is new)."""
    new = not (append and path.exists())
    with path.open("a" if append else "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=CSV_FIELDS)
        if new:
            w.writeheader()
        for r in results:
            row = asdict(r)
            row.pop("used")
            w.writerow(row)


def read_csv(path: Path) -> list[TrialResult]:
    """The trial rows `write_csv` wrote (a row cut short by a kill is dropped). A file written
    before a column existed reads that column's default (`mode`: ground truth)."""
    types = {name: f.type for name, f in TrialResult.__dataclass_fields__.items()}
    parse = {"int": int, "float": float, "bool": lambda v: v == "True", "str": str}
    results = []
    with path.open(newline="") as fh:
        for row in csv.DictReader(fh):
            if None in row.values() or not set(row) <= set(CSV_FIELDS) or not set(_REQUIRED) <= set(row):
                continue
            results.append(TrialResult(**{k: parse[str(types[k])](v) for k, v in row.items()}))
    return results


def summarise(
    results: Sequence[TrialResult], wall_s: float, options: dict[str, object] | None = None
) -> dict[str, object]:
    """One sensing mode's trials: {method: {size: mean_actions}} plus exhausted / stuck / lost /
    useless-push counts (and in `perception` mode the looks' scoring, per method), wall time, the
    run's options and the environment it ran in."""
    methods = list(dict.fromkeys(r.method for r in results))
    sizes = sorted({r.size for r in results})
    mean: dict[str, dict[str, float]] = {}
    exhausted: dict[str, dict[str, int]] = {}
    stuck: dict[str, dict[str, int]] = {}
    lost: dict[str, dict[str, int]] = {}
    useless: dict[str, dict[str, int]] = {}
    for m in methods:
        mean[m], exhausted[m], stuck[m], lost[m], useless[m] = {}, {}, {}, {}, {}
        for s in sizes:
            rs = [r for r in results if r.method == m and r.size == s]
            if not rs:
                continue
            mean[m][str(s)] = round(float(np.mean([r.actions for r in rs])), 2)
            exhausted[m][str(s)] = sum(r.exhausted for r in rs)
            stuck[m][str(s)] = sum(bool(r.stuck) for r in rs)
            lost[m][str(s)] = sum(r.lost for r in rs)
            useless[m][str(s)] = sum(r.useless_pushes for r in rs)
    modes = sorted({r.mode for r in results})
    out: dict[str, object] = {
        "mode": modes[0] if len(modes) == 1 else ",".join(modes),
        "mean_actions": mean,
        "exhausted": exhausted,
        "stuck": stuck,
        "lost_parts": lost,
        "useless_pushes": useless,
        "targets": targets(mean),
        "trials": len(results),
        "wall_s": round(wall_s, 1),
        "options": options or {},
        "environment": environment_record(),
    }
    if PERCEPTION in modes:
        out["perception_scoring"] = {
            m: {c: sum(int(getattr(r, c)) for r in results if r.method == m) for c in PERCEPTION_COUNTS}
            for m in methods
        }
    return out


def mode_summaries(summary: dict[str, object]) -> dict[str, dict[str, object]]:
    """{mode: its summary} of a folder's summary.json, in `MODES` order; a summary written before
    the modes were kept is the ground truth's."""
    modes = summary.get("modes")
    if isinstance(modes, dict):
        return {m: modes[m] for m in MODES if m in modes}
    return {GROUND_TRUTH: summary} if "mean_actions" in summary else {}


def targets(mean: dict[str, dict[str, float]]) -> dict[str, object]:
    """The targets for Algorithm 1, evaluated on the means (None where a method is missing)."""
    need = {"algorithm1", "baseline", "outsweep", "breakoff"}
    if not need <= set(mean):
        return {}
    a1, base = mean["algorithm1"], mean["baseline"]
    sizes = [s for s in a1 if s in base and s in mean["outsweep"] and s in mean["breakoff"]]
    vs_best = {s: a1[s] <= 1.1 * min(mean["outsweep"][s], mean["breakoff"][s]) + 1e-9 for s in sizes}
    vs_base = {s: a1[s] < base[s] for s in sizes}
    ratio = float(np.mean([a1[s] for s in sizes])) / max(float(np.mean([base[s] for s in sizes])), 1e-9)
    return {
        "a1_within_10pct_of_best_policy": vs_best,
        "a1_below_baseline": vs_base,
        "a1_over_baseline_mean_ratio": round(ratio, 3),
        "a1_ratio_at_most_0.7": ratio <= 0.7,
    }


def plot(results: Sequence[TrialResult], path: Path) -> None:
    """Grouped bars of mean singulation actions (± std) per cluster size and method (Fig. 7): one
    panel per sensing mode the results hold, on one scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    modes = [m for m in MODES if any(r.mode == m for r in results)]
    fig, axes = plt.subplots(
        1, len(modes), figsize=(8 * len(modes), 4.2), dpi=120, sharey=True, squeeze=False
    )
    for ax, mode in zip(axes[0], modes, strict=True):
        rows = [r for r in results if r.mode == mode]
        methods = list(dict.fromkeys(r.method for r in rows))
        sizes = sorted({r.size for r in rows})
        width = 0.8 / max(len(methods), 1)
        x = np.arange(len(sizes))
        for i, m in enumerate(methods):
            vals = [[r.actions for r in rows if r.method == m and r.size == s] for s in sizes]
            means = [float(np.mean(v)) if v else 0.0 for v in vals]
            stds = [float(np.std(v)) if v else 0.0 for v in vals]
            ax.bar(x + (i - (len(methods) - 1) / 2) * width, means, width, yerr=stds, capsize=3, label=m)
        ax.set_xticks(x, [str(s) for s in sizes])
        ax.set_xlabel("items in the cluster")
        n = len({(r.size, r.trial) for r in rows}) // max(len(sizes), 1)
        ax.set_title(f"sensing: {MODE_TITLES[mode]} (sim, {n} trials per size)")
        ax.legend()
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].set_ylabel("singulation actions (mean ± std)")
    fig.suptitle("Singulation actions until the tray is empty")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def save_outputs(
    results: Sequence[TrialResult],
    out_dir: Path,
    wall_s: float,
    options: dict[str, object] | None = None,
) -> dict[str, object]:
    """Write one run's trials (one sensing mode) into `out_dir` beside the other mode's trials the
    folder holds: trials.csv, the plot, summary.json. Returns the folder's summary."""
    out_dir.mkdir(parents=True, exist_ok=True)
    ran = {r.mode for r in results}
    csv_path, json_path = out_dir / "trials.csv", out_dir / "summary.json"
    kept = [r for r in read_csv(csv_path) if r.mode not in ran] if csv_path.exists() else []
    stored = mode_summaries(json.loads(json_path.read_text())) if json_path.exists() and kept else {}
    everything = sorted([*results, *kept], key=lambda r: MODES.index(r.mode))  # stable: spec order
    write_csv(everything, csv_path)
    plot(everything, out_dir / "singulation_fig7.png")
    modes: dict[str, object] = {}
    for mode in MODES:
        rows = [r for r in everything if r.mode == mode]
        if not rows:
            continue
        if mode in ran:
            modes[mode] = summarise(rows, wall_s, options)
        else:
            before = stored.get(mode, {})
            redone = summarise(rows, float(before.get("wall_s", 0.0)), before.get("options"))  # type: ignore[arg-type]
            redone["environment"] = before.get("environment")
            modes[mode] = redone
    summary = {"modes": modes, "environment": environment_record()}
    json_path.write_text(json.dumps(summary, indent=2))
    return summary
