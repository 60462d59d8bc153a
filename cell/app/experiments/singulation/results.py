"""The singulation results written out: trial rows as CSV, the summary with its targets, Fig. 7.

The summary is computed from the trial results alone, so a CSV written with `append` and a
summary of all trials agree; the plot is drawn with matplotlib's Agg backend (no display needed).
"""

from __future__ import annotations

import csv
import json
from collections.abc import Iterable, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from cell.app.environment import environment_record
from cell.app.experiments.singulation.bench import TrialResult

CSV_FIELDS = [f for f in TrialResult.__dataclass_fields__ if f != "used"]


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
    """The trial rows `write_csv` wrote (a row cut short by a kill is dropped)."""
    types = {name: f.type for name, f in TrialResult.__dataclass_fields__.items()}
    parse = {"int": int, "float": float, "bool": lambda v: v == "True", "str": str}
    results = []
    with path.open(newline="") as fh:
        for row in csv.DictReader(fh):
            if None in row.values() or set(row) != set(CSV_FIELDS):
                continue
            results.append(TrialResult(**{k: parse[str(types[k])](v) for k, v in row.items()}))
    return results


def summarise(results: Sequence[TrialResult], wall_s: float) -> dict[str, object]:
    """{method: {size: mean_actions}} plus exhausted / stuck / lost / useless-push counts, wall time
    and the environment it ran in."""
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
    return {
        "mean_actions": mean,
        "exhausted": exhausted,
        "stuck": stuck,
        "lost_parts": lost,
        "useless_pushes": useless,
        "targets": targets(mean),
        "trials": len(results),
        "wall_s": round(wall_s, 1),
        "environment": environment_record(),
    }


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
    """Grouped bars of mean singulation actions (± std) per cluster size and method (Fig. 7)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(dict.fromkeys(r.method for r in results))
    sizes = sorted({r.size for r in results})
    fig, ax = plt.subplots(figsize=(8, 4.2), dpi=120)
    width = 0.8 / max(len(methods), 1)
    x = np.arange(len(sizes))
    for i, m in enumerate(methods):
        vals = [[r.actions for r in results if r.method == m and r.size == s] for s in sizes]
        means = [float(np.mean(v)) if v else 0.0 for v in vals]
        stds = [float(np.std(v)) if v else 0.0 for v in vals]
        ax.bar(x + (i - (len(methods) - 1) / 2) * width, means, width, yerr=stds, capsize=3, label=m)
    ax.set_xticks(x, [str(s) for s in sizes])
    ax.set_xlabel("items in the cluster")
    ax.set_ylabel("singulation actions (mean ± std)")
    n = len({(r.size, r.trial) for r in results}) // max(len(sizes), 1)
    ax.set_title(f"Singulation actions until the tray is empty (sim, {n} trials per size)")
    ax.legend()
    ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def save_outputs(results: Sequence[TrialResult], out_dir: Path, wall_s: float) -> dict[str, object]:
    out_dir.mkdir(parents=True, exist_ok=True)
    write_csv(results, out_dir / "trials.csv")
    plot(results, out_dir / "singulation_fig7.png")
    summary = summarise(results, wall_s)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary
